"""A backend built and run in one long-lived thread of its own (``ThreadBoundBackend``).

Why: libgomp (torch's OpenMP) keeps a team of worker threads per thread that ever ran a parallel
region, and once the process holds more OpenMP threads than CPUs it stops spin-waiting between
regions: every one of a forward's ~200 regions then waits for a sleeping helper to be woken. A node
that builds the network in its main thread (folding weights runs parallel regions) and computes in a
worker thread has two teams, and lost 9-15 ms per forward of 65 ms that way on a 2-core AMD EPYC
(issue 24, docs/BENCHMARKS.md). Building and computing in the same thread keeps one team.

Only ``compute`` and ``compute_batch`` go through the thread (the caller waits for the answer, so
the semantics are a direct call's); every other attribute (``name``, ``describe``, ``cancel``,
``close`` ...) is the wrapped backend's, called in the caller's thread, so a stuck forward never holds
up a cancel or a close.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from .memory import release_this_threads_arena


class _Call:
    """One call for the thread: fn(*args) in, its result or exception out."""

    def __init__(self, fn: Callable[..., Any], args: tuple) -> None:
        self.fn, self.args = fn, args
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None


class ThreadBoundBackend:
    """The backend ``build()`` returns, built in a thread of its own that then runs its forwards.

    Raises what ``build`` raised (in the caller's thread). ``thread`` is that thread (a daemon: a
    forward stuck in it cannot keep the process alive)."""

    def __init__(self, build: Callable[[], Any], name: str = "ccnext-compute") -> None:
        self._calls: queue.SimpleQueue[_Call | None] = queue.SimpleQueue()
        self.thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self.thread.start()
        try:
            self.backend = self._run(build)
        except BaseException:
            self._calls.put(None)
            self.thread.join(5)   # idle: it ends at once
            raise
        if not hasattr(self.backend, "compute_batch"):   # callers look for it (BatchingBackend)
            self.compute_batch = None

    def __getattr__(self, name: str) -> Any:
        if name == "backend":   # not set yet (construction failed, copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.backend, name)

    def compute(self, left: Any, right: Any) -> Any:
        """The wrapped backend's compute, run in the backend's thread."""
        return self._run(self.backend.compute, left, right)

    def compute_batch(self, lefts: list, rights: list) -> list:
        """The wrapped backend's compute_batch, run in the backend's thread (AttributeError without one)."""
        return self._run(self.backend.compute_batch, lefts, rights)

    def close(self) -> None:
        """Close the wrapped backend (in this thread: a stuck forward must not hold it up) and end
        the backend's thread once it is idle."""
        try:
            close = getattr(self.backend, "close", None)
            if close is not None:
                close()
        finally:
            self._calls.put(None)

    def _run(self, fn: Callable[..., Any], *args: Any) -> Any:
        call = _Call(fn, args)
        self._calls.put(call)
        call.done.wait()
        if call.error is not None:
            raise call.error
        return call.result

    def _serve(self) -> None:
        while True:
            call = self._calls.get()
            if call is None:
                # this thread's arena holds the network's freed buffers; a cleanup's release running
                # meanwhile cannot reach it (memory.py)
                release_this_threads_arena()
                return
            try:
                call.result = call.fn(*call.args)
            except BaseException as err:  # raised again in the caller's thread, whatever it is
                call.error = err
            finally:
                call.done.set()
