"""scripts/bench_depth_node.py: the py-spy breakdown (stages, ms per output) and the bare runs' pacing."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_depth_node.py"


def _script():
    spec = importlib.util.spec_from_file_location("bench_depth_node", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_py_spy_breakdown_names_stages_per_thread(tmp_path):
    bench = _script()
    worker = "thread (7): depth_node_worker;_bootstrap (threading.py:1);DepthNode._work (depth_node.py:430)"
    main = "thread (1): MainThread;main (depth_node.py:500)"
    raw = tmp_path / "spy.txt"
    raw.write_text("\n".join([
        f"{worker};DepthProcessor.process (processor.py:1);CCNeXtBackend.compute (inference.py:2) 100",
        f"{worker};DepthProcessor.process (processor.py:1);points_to_cloud (conversions.py:3) 10",
        f"{worker};LatestMailbox.get (depth_node.py:9) 40",
        f"{main};Executor._wait_for_ready_callbacks (executors.py:697) 140",
        f"{main};DepthNode._on_image (depth_node.py:376);image_message_to_rgb8 (x.py:1) 10",
    ]) + "\n")
    lines = bench._py_spy_breakdown(str(raw), outputs=2)
    rate = bench._SPY_RATE
    compute_ms = 1e3 * 100 / rate / 2
    assert f"worker: backend compute {100 * 100 / 150:.1f} % ({compute_ms:.0f} ms per depth output)" in lines
    assert any(line.startswith("worker: points2 message 6.7 %") for line in lines)
    assert any(line.startswith("worker: mailbox wait 26.7 %") for line in lines)
    assert any(line.startswith("executor: image callback (decode, pairing) 6.7 %") for line in lines)
    assert lines.index(next(x for x in lines if "backend compute" in x)) < lines.index(
        next(x for x in lines if "points2 message" in x))  # largest first within a thread


class _Clock:
    """A backend that records when each compute starts and takes ``seconds``."""

    def __init__(self, seconds):
        import time

        self.seconds, self.starts, self._time = seconds, [], time

    def compute(self, left, right):
        self.starts.append(self._time.perf_counter())
        self._time.sleep(self.seconds)


def test_bare_runs_are_paced_at_the_input_rate_as_the_node_pairs_come():
    # A forward after idle is slower on these VMs; back-to-back bare runs charged that to the node at 1 Hz.
    bench = _script()
    backend = _Clock(0.02)
    times = bench._time_backend(backend, 4, None, None, warmups=0, period=0.1)
    gaps = [b - a for a, b in zip(backend.starts, backend.starts[1:], strict=False)]
    assert len(times) == 4 and all(0.095 <= g < 0.2 for g in gaps), gaps
    slow = _Clock(0.05)   # a forward longer than the period: runs back to back, no sleep
    bench._time_backend(slow, 3, None, None, warmups=0, period=0.02)
    assert all(b - a < 0.09 for a, b in zip(slow.starts, slow.starts[1:], strict=False)), slow.starts
