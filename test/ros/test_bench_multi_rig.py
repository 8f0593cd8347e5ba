"""scripts/bench_multi_rig.py: a user's bad option is one error line before anything starts; the
peak RSS it reports counts a backend_process child.

Faults (each test failed on the code before its fix): --separate-env without '=', --max-batch one,
--backend-process elsewhere (issue 25); hostile pass of issue 29: --size 640 / 0x0 / 100000x100000,
--rate 0 / nan (tracebacks), --rigs 0, --seconds -1 (nodes started that never ended), --warmup inf,
--max-batch 17, --separate-env =VALUE, --disparity-range 20 (a started node's parameter error or a
Popen error): test_bad_options_are_one_error_line. The same pass: a benchmark killed mid-run left its
depth_node processes running for good: test_nodes_end_when_the_benchmark_is_killed."""

import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_multi_rig.py"


def _script():
    saved = dict(os.environ)   # the script fills in DDS variables for its own run: not for this process
    spec = importlib.util.spec_from_file_location("bench_multi_rig", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return module


@pytest.mark.parametrize("args, said", [
    (["--separate-env", "OMP_WAIT_POLICY"], "--separate-env takes NAME=VALUE"),
    (["--max-batch", "one"], "--max-batch takes integers"),
    (["--backend-process", "inline,elsewhere"], "--backend-process takes auto, inline or child"),
    # hostile pass of issue 29: tracebacks (ValueError, ZeroDivisionError, numpy's MemoryError), nodes
    # started that never ended (--rigs 0, --seconds -1), or a node's parameter error after the start
    (["--size", "640"], "--size takes WIDTHxHEIGHT"),
    (["--size", "0x0"], "--size takes WIDTHxHEIGHT"),
    (["--size", "100000x100000"], "--size takes WIDTHxHEIGHT"),
    (["--rigs", "0"], "--rigs takes 1 to"),
    (["--rate", "0"], "--rate takes a finite number > 0"),
    (["--rate", "nan"], "--rate takes a finite number > 0"),
    (["--seconds", "-1"], "--seconds takes a finite number > 0"),
    (["--warmup", "inf"], "--warmup takes a finite number >= 0"),
    (["--max-batch", "1,17"], "--max-batch takes integers from 0 to 16"),
    (["--separate-env", "=PASSIVE"], "--separate-env takes NAME=VALUE"),
    (["--disparity-range", "20"], "--disparity-range takes a multiple of 16"),
])
def test_bad_options_are_one_error_line(args, said):
    done = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and said in done.stderr and "Traceback" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and done.stdout == "", (done.stdout, done.stderr)   # nothing started


def test_peak_rss_counts_the_children():
    bench = _script()
    # A child that touches 64 MiB and waits: its parent (this test process) must be counted with it.
    code = "import time; b = bytearray(64 << 20); print('ready', flush=True); time.sleep(30)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        alone = bench.peak_rss_mib(child.pid)
        with_child = bench.peak_rss_mib(os.getpid())
        assert alone >= 64
        mine = next(int(line.split()[1]) / 1024 for line in Path("/proc/self/status").read_text().splitlines()
                    if line.startswith("VmHWM:"))
        assert with_child >= mine + alone - 1   # allow for rounding; ours may have grown meanwhile
    finally:
        child.kill()
        child.wait()


def _node_children(pid: int) -> list[int]:
    children = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children += [int(c) for c in (task / "children").read_text().split()]
    return [c for c in children
            if b"ccnext_ros.depth_node" in Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ")]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_nodes_end_when_the_benchmark_is_killed():
    pytest.importorskip("rclpy")
    command = [sys.executable, str(SCRIPT), "--backend", "sgbm", "--size", "160x64", "--seconds", "60",
               "--warmup", "1"]
    bench = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        nodes: list[int] = []
        while time.monotonic() < deadline and not nodes:   # the one process with three rigs, started
            assert bench.poll() is None, "the benchmark ended early"
            try:
                nodes = _node_children(bench.pid)
            except OSError:   # a child that ended between the listing and its cmdline
                nodes = []
            time.sleep(0.2)
        assert nodes, "no depth_node started within 60 s"
        time.sleep(1.0)   # past the kernel request at the node's start
    finally:
        bench.kill()
        bench.wait(30)
    deadline = time.monotonic() + 20
    while any(_alive(n) for n in nodes) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [n for n in nodes if _alive(n)]
    for n in left:
        os.kill(n, 9)
    assert not left, f"depth_node {left} still running 20 s after the benchmark was killed"
