"""Fault catalogue: what the hostile pass over issue 24's retained freed memory (runtime/memory.py,
scripts/bench_freed_memory.py, the paced bare backend of scripts/bench_depth_node.py) found.

* A release after retention left a thread's arena resident (also while the compute thread of a
  ``ThreadBoundBackend`` still lived, as at a node cleanup): glibc's ``malloc_trim`` does not return the
  free top of a thread's arena, and the retention's 128 MiB top pad kept ``free`` from doing it (48 of
  160 MiB a thread freed stayed resident; the node computes in a thread of its own).
* ``retain_freed_memory(block_bytes)``: 0 or a negative set glibc's mmap threshold to 1 byte (every block
  mapped afresh, the opposite of retaining); a float was truncated, a string raised a bare ValueError.
* A C library lookup that raises (``find_library`` with no ldconfig and no usable temporary folder)
  escaped a CPU backend's construction.
* ``bench_freed_memory.py``: a size the network refuses (0x0, not a multiple of 32) and a worker that dies
  each gave a traceback, then hung for ever joining the other worker; Ctrl-C hung the same way.
* ``bench_depth_node.py --rate 0.01 --model-runs N`` slept 100 s before every bare forward.

Each case that changes the process-wide malloc settings runs in a fresh interpreter.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ccnext_core.runtime import memory

ROOT = Path(__file__).resolve().parents[2]

needs_glibc = pytest.mark.skipif(memory._glibc_function("mallopt") is None, reason="glibc's malloc only")


@pytest.fixture(autouse=True)
def _fresh_lookup():
    clear = getattr(getattr(memory, "_c_library", None), "cache_clear", lambda: None)   # looked up once
    clear()
    yield
    clear()


# Both probes: retention on; ``work()`` fills and frees 160 MiB in 8 MiB blocks in the thread that calls it.
_PRELUDE = """
import ctypes, json, sys, threading, time
sys.path.insert(0, {root!r})
from ccnext_core.runtime import memory
retained = memory.retain_freed_memory()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
def rss_mib():
    with open("/proc/self/status") as status:
        return next(int(l.split()[1]) for l in status if l.startswith("VmRSS")) / 1024
def work():
    blocks = []
    for _ in range(20):
        blocks.append(libc.malloc(8 << 20))
        ctypes.memset(blocks[-1], 1, 8 << 20)
    for block in blocks:
        libc.free(block)
"""


# A thread fills and frees 160 MiB in 8 MiB blocks (its arena grows to three 64 MiB heaps), then ends, as
# a backend's compute thread does at a cleanup; the main thread then releases.
_THREAD_ARENA = _PRELUDE + textwrap.dedent("""
    base = rss_mib()
    worker = threading.Thread(target=work)
    worker.start()
    worker.join()
    kept = rss_mib()
    released = memory.release_freed_memory()
    print(json.dumps(dict(retained=retained, base=base, kept=kept, after=rss_mib(), released=released)))
""")


@needs_glibc
def test_a_release_gives_back_the_free_top_of_an_ended_threads_arena():
    run = subprocess.run([sys.executable, "-c", _THREAD_ARENA.format(root=str(ROOT))], capture_output=True,
                         text=True, timeout=120, check=True)
    result = json.loads(run.stdout)
    assert result["retained"] is True and result["released"] is True
    assert result["kept"] - result["base"] > 150, result   # retained while the thread ran
    assert result["after"] - result["base"] < 16, result   # 48 MiB stayed before the fix


# A ThreadBoundBackend (the node's compute thread) whose forward fills and frees 160 MiB in its thread, then
# is still busy for a second when a cleanup closes it and releases (close never waits for a forward).
_THREAD_BOUND = _PRELUDE + textwrap.dedent("""
    from ccnext_core.runtime.threadbound import ThreadBoundBackend
    class Backend:
        def compute(self, left, right):
            work()
            freed.set()
            time.sleep(1)
    freed = threading.Event()
    base = rss_mib()
    backend = ThreadBoundBackend(Backend)
    caller = threading.Thread(target=backend.compute, args=(None, None))
    caller.start()
    freed.wait()
    kept = rss_mib()
    backend.close()
    memory.release_freed_memory()
    backend.thread.join(10)
    caller.join(10)
    print(json.dumps(dict(retained=retained, base=base, kept=kept, after=rss_mib())))
""")


@needs_glibc
def test_a_cleanup_gives_back_a_compute_thread_arena_while_the_thread_still_lives():
    run = subprocess.run([sys.executable, "-c", _THREAD_BOUND.format(root=str(ROOT))], capture_output=True,
                         text=True, timeout=120, check=True)
    result = json.loads(run.stdout)
    assert result["retained"] is True
    assert result["kept"] - result["base"] > 150, result
    assert result["after"] - result["base"] < 16, result   # 48 MiB stayed before the fix


class _Recording:
    """A C function that records its calls (mallopt, malloc_trim) and succeeds."""

    argtypes = restype = None

    def __init__(self, calls: list) -> None:
        self.calls = calls

    def __call__(self, *args):
        self.calls.append(args)
        return 1


def _record_mallopt(monkeypatch) -> list[tuple]:
    calls: list[tuple] = []
    monkeypatch.setattr(memory, "_glibc_function",
                        lambda name: _Recording(calls if name == "mallopt" else []))
    return calls


def test_a_release_ends_the_retention_until_a_backend_retains_again(monkeypatch):
    calls = _record_mallopt(monkeypatch)
    monkeypatch.setattr(memory, "_trim_thread_arenas", lambda: None, raising=False)
    memory.retain_freed_memory()
    memory.release_freed_memory()
    # glibc's defaults for the pad and the trim threshold: a later free in any arena gives its top back
    assert calls[-2:] == [(memory._M_TOP_PAD, 128 << 10), (memory._M_TRIM_THRESHOLD, 128 << 10)]


@pytest.mark.parametrize("value", [0, -1, -(2**40), 1, 4096])
def test_retaining_blocks_below_glibcs_own_threshold_is_refused(monkeypatch, value):
    calls = _record_mallopt(monkeypatch)
    with pytest.raises(ValueError, match="at least"):
        memory.retain_freed_memory(value)
    assert calls == []   # before the fix: mmap threshold 1 byte, every block mapped afresh


@pytest.mark.parametrize("value", [2.5, "1073741824", None, True])
def test_retaining_a_non_integer_size_is_a_type_error(monkeypatch, value):
    calls = _record_mallopt(monkeypatch)
    with pytest.raises(TypeError, match="block_bytes must be an int"):
        memory.retain_freed_memory(value)
    assert calls == []


def _raises(*args, **kwargs):
    raise FileNotFoundError("No usable temporary directory found")


def test_a_c_library_lookup_that_raises_means_no_glibc(monkeypatch):
    monkeypatch.setattr(ctypes.util, "find_library", _raises)
    assert memory.retain_freed_memory() is False
    assert memory.release_freed_memory() is False


def test_a_cpu_backend_is_built_where_the_c_library_lookup_raises(monkeypatch, random_checkpoint):
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend

    monkeypatch.setattr(ctypes.util, "find_library", _raises)
    backend = CCNeXtBackend(load_model(random_checkpoint), 64, 64, "cpu", "fp32")
    assert backend.device == "cpu"


BENCH = ROOT / "scripts" / "bench_freed_memory.py"


def _children(pid: int) -> list[int]:
    """Live processes whose parent is `pid` (from /proc)."""
    found = []
    for status in Path("/proc").glob("[0-9]*/status"):
        try:
            fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
        except OSError:   # ended meanwhile
            continue
        if fields.get("PPid", "").strip() == str(pid) and not fields.get("State", "").startswith("Z"):
            found.append(int(status.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        return not Path(f"/proc/{pid}/status").read_text().split("State:\t")[1].startswith("Z")
    except (OSError, IndexError):
        return False


class _Bench:
    """bench_freed_memory.py in a session of its own (a hang is ended with its whole group)."""

    def __init__(self, *args: str) -> None:
        self.process = subprocess.Popen([sys.executable, str(BENCH), *args], stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True, start_new_session=True)

    def wait_for_row(self) -> list[int]:
        """Wait for the table's first row (both workers built and answering), then return their pids."""
        lines = []
        while (line := self.process.stdout.readline()) and not line.startswith("| fp32 |"):
            lines.append(line)
        assert line.startswith("| fp32 |"), lines
        return [pid for pid in _children(self.process.pid)
                if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")
                and "pipe_handle" in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")]

    def finish(self, seconds: float = 60) -> tuple[int, str]:
        try:
            _, err = self.process.communicate(timeout=seconds)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.communicate()
            pytest.fail(f"bench_freed_memory.py still running {seconds:.0f} s on (it hung)")
        return self.process.returncode, err

    def __del__(self) -> None:
        if self.process.returncode is None:
            os.killpg(self.process.pid, signal.SIGKILL)


def _one_error_line(err: str, text: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert lines[-1].startswith(("error:", "bench_freed_memory.py: error:")) and text in lines[-1], err


@pytest.mark.parametrize("size", ["0x0", "100x64", "32x32"])
def test_bench_a_size_the_network_refuses_is_one_error_at_once(size):
    bench = _Bench("--sizes", size, "--threads", "1", "--runs", "1", "--warmup", "0")
    code, err = bench.finish(120)   # before the fix: a worker's traceback, then a hang
    assert code == 2
    _one_error_line(err, "multiples of 32")


@needs_glibc
@pytest.mark.slow
def test_bench_a_worker_killed_mid_run_is_one_error_and_ends_the_other():
    bench = _Bench("--sizes", ",".join(["64x64"] * 500), "--threads", "1", "--runs", "2", "--warmup", "0")
    workers = bench.wait_for_row()
    assert len(workers) == 2, workers
    os.kill(workers[0], signal.SIGKILL)
    code, err = bench.finish()
    assert code == 1
    _one_error_line(err, "ended (exit code -9)")
    assert not any(_alive(pid) for pid in workers), workers


@needs_glibc
@pytest.mark.slow
def test_bench_ctrl_c_is_one_error_and_ends_the_workers():
    bench = _Bench("--sizes", ",".join(["64x64"] * 500), "--threads", "1", "--runs", "2", "--warmup", "0")
    workers = bench.wait_for_row()
    os.killpg(bench.process.pid, signal.SIGINT)   # as a terminal sends it: to the whole group
    code, err = bench.finish()
    assert code == 130
    _one_error_line(err, "interrupted")
    assert not any(_alive(pid) for pid in workers), workers


def _bench_depth_node(monkeypatch):
    import importlib.util

    for name in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTDDS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION",
                 "ROS_DOMAIN_ID", "AMENT_PREFIX_PATH"):   # the script sets these at import: kept to this test
        monkeypatch.setenv(name, os.environ.get(name, ""))
    script = ROOT / "scripts" / "bench_depth_node.py"
    spec = importlib.util.spec_from_file_location("bench_depth_node", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_depth_node_paces_bare_runs_at_most_2_s_apart(monkeypatch):
    bench = _bench_depth_node(monkeypatch)

    class Backend:
        def compute(self, left, right):
            return None

    for rate in (0.01, 0.5, 1000.0):
        slept: list[float] = []
        monkeypatch.setattr(bench.time, "sleep", slept.append)
        times = bench._time_backend(Backend(), 3, None, None, warmups=0, period=1.0 / rate)
        assert len(times) == 3 and len(slept) == 3
        assert max(slept) <= 2.0, (rate, slept)   # --rate 0.01: 100 s before every bare run
        assert min(slept) >= min(1.0 / rate, 2.0) - 0.01, (rate, slept)   # still paced
