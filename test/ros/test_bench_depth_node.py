"""scripts/bench_depth_node.py's py-spy breakdown: stages found in collapsed stacks, ms per output."""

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
