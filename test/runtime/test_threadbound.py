"""ThreadBoundBackend: a backend built and run in one thread of its own (issue 24: two OpenMP teams,
one from building in the node's main thread and one from computing in its worker, cost 9-15 ms per
forward; one thread keeps one team)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from ccnext_core.runtime.threadbound import ThreadBoundBackend


class _Recorder:
    """A backend that notes the thread of every call."""

    name = "recorder"

    def __init__(self) -> None:
        self.threads = {"build": threading.get_ident()}
        self.closed_in = None

    def compute(self, left, right):
        self.threads["compute"] = threading.get_ident()
        if left is None:
            raise ValueError("no left image")
        return np.zeros(left.shape[:2], np.float32)

    def close(self):
        self.closed_in = threading.get_ident()


def test_the_backend_is_built_and_computes_in_one_thread_that_is_not_the_callers():
    bound = ThreadBoundBackend(_Recorder)
    out = bound.compute(np.zeros((4, 6, 3), np.uint8), None)
    recorder = bound.backend
    assert out.shape == (4, 6)
    assert recorder.threads["build"] == recorder.threads["compute"] == bound.thread.ident
    assert bound.thread.ident != threading.get_ident()
    assert bound.name == "recorder" and bound.compute_batch is None   # no batch form: callers see none
    with pytest.raises(ValueError, match="no left image"):   # raised in the caller, the thread lives on
        bound.compute(None, None)
    assert bound.compute(np.zeros((2, 2, 3), np.uint8), None).shape == (2, 2)
    bound.close()
    assert recorder.closed_in == threading.get_ident()   # never queued behind a stuck forward
    bound.thread.join(5)
    assert not bound.thread.is_alive()


def test_a_build_that_fails_raises_in_the_caller_and_leaves_no_thread():
    def broken():
        raise OSError("weights unreadable")

    before = set(threading.enumerate())
    with pytest.raises(OSError, match="weights unreadable"):
        ThreadBoundBackend(broken)
    assert not [t for t in set(threading.enumerate()) - before if t.name == "ccnext-compute"]


def test_a_batching_backend_around_it_still_batches():
    from ccnext_core.runtime.batching import BatchingBackend

    class Batched(_Recorder):
        def compute_batch(self, lefts, rights):
            self.threads["batch"] = threading.get_ident()
            return [np.full(left.shape[:2], i, np.float32) for i, left in enumerate(lefts)]

    bound = ThreadBoundBackend(Batched)
    results = bound.compute_batch([np.zeros((2, 3, 3), np.uint8)] * 2, [None, None])
    assert [r[0, 0] for r in results] == [0, 1] and bound.backend.threads["batch"] == bound.thread.ident
    batching = BatchingBackend(bound)
    assert batching.compute(np.zeros((2, 3, 3), np.uint8), None).shape == (2, 3)
    batching.close()
