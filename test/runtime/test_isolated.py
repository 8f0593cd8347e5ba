"""ChildProcessBackend: the backend in a child process gives the in-process backend's disparity
bit for bit, raises the backend's own errors, survives a killed child and leaves no process behind.

The ccnext checkpoint is written by the test from an untrained network (shapes and equality only).
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ccnext_core.errors import CheckpointError, ModelInputError  # noqa: E402
from ccnext_core.runtime.backend import BackendConfig, BackendError, make_backend  # noqa: E402
from ccnext_core.runtime.isolated import BackendProcessError, ChildProcessBackend  # noqa: E402
from ccnext_core.stereo.sgbm import SgbmConfig  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SGBM = BackendConfig(name="sgbm", sgbm=SgbmConfig(disparity_range=32, correlation_window_size=5))


def _pair(height=64, width=160, shift=6, seed=1):
    left = np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    return left, np.roll(left, -shift, axis=1)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:   # a zombie is not alive
        return stat.read().rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.timeout(120)
def test_ccnext_in_a_child_equals_the_backend_in_process(random_checkpoint):
    config = BackendConfig(name="ccnext", weights=str(random_checkpoint), device="cpu", precision="fp32",
                           input_width=128, input_height=64, num_threads=1)
    inline = make_backend(config)
    child = ChildProcessBackend(config)
    try:
        left, right = _pair(72, 150)
        np.testing.assert_array_equal(child.compute(left, right), inline.compute(left, right))
        assert child.disparity_search_range(150) == pytest.approx(inline.disparity_search_range(150))
        assert child.name == "ccnext" and child.delta_d == inline.delta_d
        assert f"in child process {child.pid}" in child.describe()
        assert inline.describe() in child.describe()
    finally:
        child.close()


@pytest.mark.timeout(60)
def test_sgbm_in_a_child_and_a_non_contiguous_pair():
    child = ChildProcessBackend(SGBM)
    try:
        left, right = _pair(80, 200)
        view_left, view_right = left[::2, ::2], right[::2, ::2]   # strided views travel as their pixels
        expected = make_backend(SGBM).compute(*map(np.ascontiguousarray, (view_left, view_right)))
        got = child.compute(view_left, view_right)
        assert got.dtype == np.float32 and got.shape == (40, 100)
        np.testing.assert_array_equal(got, expected)
    finally:
        child.close()


@pytest.mark.timeout(60)
def test_pairs_of_changing_size_grow_the_shared_buffer_and_stay_exact():
    inline, child = make_backend(SGBM), ChildProcessBackend(SGBM)
    try:
        for height, width in ((48, 120), (96, 240), (40, 100), (120, 300)):
            left, right = _pair(height, width, seed=height)
            got = child.compute(left, right)
            np.testing.assert_array_equal(got, inline.compute(left, right))
            assert child.last_compute_s > 0
        got[:] = -1.0   # the caller's copy: the next pair must not write into it
        left, right = _pair(120, 300, seed=120)
        np.testing.assert_array_equal(child.compute(left, right), inline.compute(left, right))
        assert (got == -1.0).all() and child.starts == 1
    finally:
        child.close()


@pytest.mark.timeout(60)
def test_build_errors_of_the_child_are_raised_with_their_class(tmp_path):
    bad = tmp_path / "not_weights.pt"
    bad.write_text("these are not weights\n")
    with pytest.raises(CheckpointError, match="not_weights"):
        ChildProcessBackend(BackendConfig(name="ccnext", weights=str(bad), device="cpu"))
    with pytest.raises(BackendError, match="backend must be one of"):
        ChildProcessBackend(BackendConfig(name="nonsense"))


@pytest.mark.timeout(60)
def test_a_bad_pair_raises_in_the_caller_and_the_child_serves_on():
    child = ChildProcessBackend(SGBM)
    try:
        pid = child.pid
        left, right = _pair()
        with pytest.raises(ModelInputError, match="differ in size"):
            child.compute(left, right[:, :-8])
        assert child.compute(left, right).shape == left.shape[:2]
        assert child.pid == pid and child.starts == 1
    finally:
        child.close()


@pytest.mark.timeout(60)
def test_a_killed_child_fails_its_pair_and_the_next_pair_starts_a_new_one():
    child = ChildProcessBackend(SGBM)
    try:
        left, right = _pair()
        expected = child.compute(left, right)
        first = child.pid
        os.kill(first, signal.SIGKILL)
        with pytest.raises(BackendProcessError, match="signal 9"):
            child.compute(left, right)
        np.testing.assert_array_equal(child.compute(left, right), expected)
        assert child.starts == 2 and child.pid != first and not _alive(first)
    finally:
        child.close()


@pytest.mark.timeout(60)
def test_close_ends_the_child_and_can_be_repeated():
    child = ChildProcessBackend(SGBM)
    pid = child.pid
    assert _alive(pid)
    child.close()
    child.close()
    assert child.pid is None and not _alive(pid)


_PARENT = """
import sys, time
from ccnext_core.runtime.backend import BackendConfig
from ccnext_core.runtime.isolated import ChildProcessBackend
child = ChildProcessBackend(BackendConfig(name="ccnext", weights=sys.argv[1], device="cpu",
                                          input_width=128, input_height=64))
print(child.pid, "torch" in sys.modules, flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(120)
def test_the_caller_never_imports_torch_and_the_child_dies_with_it(random_checkpoint):
    """What a lifecycle cleanup relies on: torch lives in the child only. And a parent killed
    outright (no close) takes the child with it."""
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, str(random_checkpoint)], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    try:
        child_pid, torch_in_parent = parent.stdout.readline().split()
        assert torch_in_parent == "False"
        assert _alive(int(child_pid))
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 10
        while _alive(int(child_pid)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(int(child_pid))
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
