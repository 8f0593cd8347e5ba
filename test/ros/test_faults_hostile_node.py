"""Fault catalogue, hostile pass over issue 23's node side: what still broke after the issue's own
tests, each case failing on the code before its fix.

- test_a_child_sigkill_cannot_end_is_given_up_within_seconds: a child that SIGKILL does not end at
  once (frozen by a cgroup freezer, in uninterruptible sleep: the signal waits until it leaves the
  kernel). The stall watch waited for it without a bound (`process.wait()` after the kill), so the
  worker hung for good: no warning, depth never back, SIGINT and configure never answered. Now the
  stall is raised within seconds, saying the SIGKILL is pending, and the next pair starts a new child.
  Portable: the child's kill is made a no-op.
- test_a_frozen_child_is_replaced_and_close_returns (cgroup v1 freezer, skipped where it cannot be
  used): the same with a really frozen child (state D), mid-pair and in close().
- test_a_stopped_child_restarted_from_a_thread_dies_with_its_parent: a child restarted from a worker
  thread had no PR_SET_PDEATHSIG (it follows the starting thread); stopped (SIGSTOP), its pipe watch
  cannot run, so a SIGKILLed node left it stopped for good, holding the backend's memory. Children
  are now started from one thread that lives as long as the process.
- test_a_path_from_a_parameter_is_escaped_and_bounded_in_errors: mask_image / weights set (live, over
  ROS, by anyone) to a path with terminal escapes or 100 000 characters long: the warning line carried
  the escapes raw and the whole path (a 100 kB log line).
- test_a_huge_mask_file_is_refused_from_its_first_bytes: with max_image_pixels raised (up to 2^31 is
  allowed) the mask file's size limit is gigabytes, and the whole file was read before its header was
  looked at: a 1 GiB file (a 100x100 PNG and zeros after it, or no image at all) took the node to twice
  its size in memory (measured 6.4 GB peak for 3 GB, 24 s of a blocked executor) and the padded PNG was
  even accepted. Now the first MiB decides: not an image, too many pixels, or more bytes than its size
  can need, before the rest is read.
- test_an_unknown_ros_argument_is_one_error_line: `--ros-args --params-file=PATH` (rcl wants the path
  as the next word) or any unknown word after --ros-args ended in an UnknownROSArgsError traceback; a
  `-p` value rcl cannot parse (a control character) reached the terminal raw in rcl's error.
- test_ctrl_c_while_the_node_imports_ends_quietly: a Ctrl-C in the node's first second (the imports of
  rclpy and torch) printed a KeyboardInterrupt traceback; it ends with status 0 and nothing said now,
  for `python -m` and the console scripts of both nodes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")

from test_faults_backend import SGBM, _alive, _pair, _SlowChild, _wait_for  # noqa: E402

from ccnext_core.runtime.isolated import BackendStalledError, ChildProcessBackend, ComputeDeadline  # noqa: E402
from ccnext_ros.params import ParameterError, build_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FREEZER = Path("/sys/fs/cgroup/freezer")


# a child that SIGKILL does not end ---------------------------------------------------------------
class _Unkillable(_SlowChild):
    """A slow child whose kill() is a no-op: what a frozen child or one in uninterruptible sleep is."""

    def _start(self) -> None:
        super()._start()
        self._process.kill = lambda: None


@pytest.mark.timeout(90)
def test_a_child_sigkill_cannot_end_is_given_up_within_seconds():
    child = _Unkillable(SGBM, deadline=ComputeDeadline(floor_s=1.0, factor=1.0, startup_s=60.0))
    stuck = child.pid
    try:
        fast, right = _pair(0)
        expected = child.compute(fast, right)
        slow, _ = _pair(250)   # 25 s in the child; the deadline is 1 s
        start = time.monotonic()
        with pytest.raises(BackendStalledError) as caught:
            child.compute(slow, right)
        took = time.monotonic() - start
        print(f"unkillable child: BackendStalledError after {took:.2f} s")
        assert took < 10.0, took   # the code before waited for the pair to end (25 s)
        assert "has not ended" in str(caught.value) and "next pair" in str(caught.value), caught.value
        np.testing.assert_array_equal(child.compute(fast, right), expected)   # a new child
        assert child.starts == 2 and child.pid != stuck
        start = time.monotonic()
        child.close()
        assert time.monotonic() - start < 5.0
    finally:
        child.close()
        if _alive(stuck):
            os.kill(stuck, signal.SIGKILL)


def _freezer_group(tmp_name: str) -> Path | None:
    group = FREEZER / tmp_name
    try:
        group.mkdir(exist_ok=True)
        (group / "freezer.state").write_text("THAWED")
    except OSError:
        return None
    return group


@pytest.mark.timeout(120)
def test_a_frozen_child_is_replaced_and_close_returns():
    group = _freezer_group(f"ccnext_hostile_{os.getpid()}")
    if group is None:
        pytest.skip("no writable cgroup v1 freezer here")
    child = ChildProcessBackend(SGBM, deadline=ComputeDeadline(floor_s=2.0, factor=10.0, startup_s=60.0))
    frozen = child.pid
    try:
        left, right = _pair()
        expected = child.compute(left, right)
        (group / "cgroup.procs").write_text(str(frozen))
        (group / "freezer.state").write_text("FROZEN")
        start = time.monotonic()
        with pytest.raises(BackendStalledError, match="has not ended"):
            child.compute(left, right)
        assert time.monotonic() - start < 15.0
        np.testing.assert_array_equal(child.compute(left, right), expected)
        second = child.pid
        (group / "cgroup.procs").write_text(str(second))   # now close() meets a frozen child
        start = time.monotonic()
        child.close()
        took = time.monotonic() - start
        print(f"close() of a frozen child: {took:.2f} s")
        assert took < 10.0
    finally:
        child.close()
        (group / "freezer.state").write_text("THAWED")
        for pid in (frozen, locals().get("second")):
            if pid is not None:
                assert _wait_for(lambda p=pid: _reaped(p), 10.0), f"child {pid} outlived its thaw"
        try:
            group.rmdir()
        except OSError:
            pass


def _reaped(pid: int) -> bool:
    """True once `pid` (a child close() gave up on: nobody waits for it) has ended and been reaped."""
    try:
        return os.waitpid(pid, os.WNOHANG)[0] == pid
    except ChildProcessError:   # reaped already (by subprocess)
        return True


# a stopped child of a killed parent -------------------------------------------------------------
_PARENT = """
import os, signal, sys, threading, time
import numpy as np
from ccnext_core.runtime.backend import BackendConfig
from ccnext_core.runtime.isolated import BackendProcessError, ChildProcessBackend
from ccnext_core.stereo.sgbm import SgbmConfig
child = ChildProcessBackend(BackendConfig(name="sgbm", sgbm=SgbmConfig(disparity_range=32,
                                                                       correlation_window_size=5)))
left = np.zeros((32, 64, 3), np.uint8)
child.compute(left, left)
os.kill(child.pid, signal.SIGKILL)
try:
    child.compute(left, left)
except BackendProcessError:
    pass
worker = threading.Thread(target=child.compute, args=(left, left))   # restarts it on this thread
worker.start()
worker.join()
os.kill(child.pid, signal.SIGSTOP)
print(child.pid, flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(120)
def test_a_stopped_child_restarted_from_a_thread_dies_with_its_parent():
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(_PARENT)], stdout=subprocess.PIPE,
                              text=True, cwd=ROOT)
    child = None
    try:
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.kill()   # the node is SIGKILLed (out of memory, kill -9)
        parent.wait()
        assert _wait_for(lambda: not _alive(child), 10.0), "a stopped backend process outlived its node"
    finally:
        if parent.poll() is None:
            parent.kill()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)


# paths from parameters in error lines ----------------------------------------------------------
@pytest.mark.parametrize("name", ["mask_image", "weights"])
def test_a_path_from_a_parameter_is_escaped_and_bounded_in_errors(name):
    extra = {"backend": "ccnext"} if name == "weights" else {}
    for path, absent in (("/tmp/\x1b[31mred\x07.png", "\x1b"), ("/tmp/" + "a" * 100_000, None)):
        with pytest.raises(ParameterError) as caught:
            build_config({name: path, **extra})
        text = str(caught.value)
        assert text.isprintable(), repr(text)
        assert len(text) < 1000, len(text)
        if absent is None:
            assert "100005 characters" in text, text[-200:]
        else:
            assert absent not in text and "\\x1b[31mred\\x07" in text, repr(text)


# a mask file far larger than its header ----------------------------------------------------------
_MASK_READER = """
import sys
from ccnext_core.errors import MaskError
from ccnext_core.stereo.mask import load_mask
for path in sys.argv[1:]:
    try:
        load_mask(path, 2**31 - 1)
        print("accepted", path)
    except MaskError as err:
        print("refused", err)
# VmHWM, not ru_maxrss: ru_maxrss keeps the RSS from before exec, i.e. that of the forking pytest
with open("/proc/self/status") as status:
    print("peak_kb", next(line.split()[1] for line in status if line.startswith("VmHWM:")))
"""


@pytest.mark.timeout(120)
def test_a_huge_mask_file_is_refused_from_its_first_bytes(tmp_path):
    from test_faults_params import _one_bit_png

    padded, zeros = tmp_path / "padded.png", tmp_path / "zeros.png"
    with padded.open("wb") as file:   # sparse: no disk used
        file.write(_one_bit_png(100, 100))
        file.truncate(1 << 30)
    with zeros.open("wb") as file:
        file.truncate(1 << 30)
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-c", _MASK_READER, str(padded), str(zeros)],
                            capture_output=True, text=True, timeout=100, cwd=ROOT)
    took = time.monotonic() - start
    lines = result.stdout.splitlines()
    peak_mb = int(lines[-1].split()[1]) / 1024
    print(f"1 GiB mask files: {took:.1f} s, peak RSS {peak_mb:.0f} MB")
    assert result.returncode == 0, result.stderr[-3000:]
    assert lines[0].startswith("refused") and "its header allows" in lines[0], lines
    assert lines[1].startswith("refused") and "not an image" in lines[1], lines
    assert peak_mb < 400, peak_mb   # the code before: over 2 GB (the file read whole, then joined)


# the node's command line ---------------------------------------------------------------------------
@pytest.mark.timeout(120)
@pytest.mark.parametrize("module", ["ccnext_ros.depth_node", "ccnext_ros.depth_lifecycle_node"])
def test_an_unknown_ros_argument_is_one_error_line(module, tmp_path):
    pytest.importorskip("rclpy")
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    status_period_s: 0.0\n")
    for wrong in ([f"--params-file={params}"], ["--bogus", "\x1b[31m"], ["-p", "mask_image:=\x1b[31m"]):
        result = subprocess.run([sys.executable, "-m", module, "--ros-args", *wrong], capture_output=True,
                                text=True, timeout=90, cwd=ROOT)
        assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-3000:]
        errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "\x1b" not in result.stderr, result.stderr[-3000:]
        if wrong[0] != "-p":   # rcl cannot parse the value: its own message, escaped
            assert "unknown ROS arguments" in errors[0] and "--params-file PATH" in errors[0], errors[0]


@pytest.mark.parametrize("command", [
    [sys.executable, "-m", "ccnext_ros.depth_node"],
    [sys.executable, "-m", "ccnext_ros.depth_lifecycle_node"],
    [str(Path(sys.executable).parent / "ccnext-depth-node")],
    [str(Path(sys.executable).parent / "ccnext-depth-lifecycle-node")],
], ids=["depth_node -m", "lifecycle -m", "ccnext-depth-node", "ccnext-depth-lifecycle-node"])
@pytest.mark.parametrize("library", ["_rclpy_pybind11", "_multiarray_umath"])
def test_ctrl_c_while_the_node_imports_ends_quietly(command, library):
    process = subprocess.Popen([*command, "--ros-args", "-p", "backend:=sgbm"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True,   # SIGINT as a terminal gives it
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # SIGINT once the imports have reached `library` (its shared object is mapped), whatever the load.
    maps, deadline = Path(f"/proc/{process.pid}/maps"), time.monotonic() + 30
    while library not in maps.read_text() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.005)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr[-2000:]
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-2000:]
