"""One backend shared by the worker threads of several stereo rigs: passes waiting together go
through one batched forward, at most `max_batch` pairs in one.

The scheduling rule (docs/DEPTH_NODE.md, "Several cameras"): calls queue in the order they come; a
call at the head of the queue that finds the backend free starts the next forward, and that forward
takes the first `max_batch` calls of the queue (all of them when max_batch is 0; `compute_batch`:
batch = the number taken). Each rig's worker waits for its own call, so a rig has at most one call in
the queue, and no call overtakes one that came before it: a rig's pair waits for at most one forward
per other rig (with max_batch 1: the rigs take turns, round robin in the order their pairs came; with
max_batch >= the number of rigs: at most the forward in progress). A backend without `compute_batch`
(sgbm, an exported runtime fixed at batch 1, a child process) runs the calls of a forward one after
another, in arrival order.

Errors: a call whose own pair fails gets its own exception; a batched forward that fails as a whole
is tried again one call at a time, so one rig's bad pair cannot fail the others'.

Memory: every forward runs in one long-lived thread of the BatchingBackend (the leading call waits for
it). Run by whichever rig's worker led, the forwards' activations came from up to one glibc malloc
arena (and one OpenMP team) per worker thread, each keeping its freed blocks: measured with CCNeXt fp32
at 640x192 on a 2-core AMD EPYC, batch-1 forwards from three threads in turn peaked at 759 MiB against
617 MiB from one thread; three DepthProcessors around one BatchingBackend with max_batch 1 (the node's
path without DDS), 936 MiB with the leading worker running the forward, 764 MiB with this thread (one
rig alone: 729 MiB).
"""

from __future__ import annotations

import collections
import contextlib
import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class _Call:
    """One compute call: (H, W, 3) uint8 RGB left/right in; disparity or the error out."""

    left: np.ndarray
    right: np.ndarray
    ticket: int = 0   # arrival number
    done: bool = False
    result: Any = None
    error: BaseException | None = None


class BatchingBackend:
    """`backend` (a disparity backend: `name`, `compute(left, right)`) for several threads at once.

    max_batch: the most pairs in one forward (1: one pair at a time, the rigs take turns; 0: every
    call waiting). A batch-B forward holds B pairs' activations at once (memory), so the node caps it.
    Every other attribute (`name`, `delta_d`, `describe`, `cancel`, `deadline`, ...) is the wrapped
    backend's; `close()` ends the forward thread and closes the wrapped backend. Counters: `forwards`
    (calls of the wrapped backend's compute / compute_batch), `batch_sizes` (the size of each forward,
    the newest last; bounded), `batch_tickets` (the arrival numbers of each forward's calls, 0 for the
    first call; bounded).
    """

    def __init__(self, backend: Any, max_batch: int = 0) -> None:
        if max_batch < 0:
            raise ValueError(f"max_batch must be >= 0 (0: no cap), got {max_batch}")
        self.backend = backend
        self.max_batch = max_batch
        self._condition = threading.Condition()
        self._queue: list[_Call] = []
        self._busy = False
        self._taking_part = 0   # threads of a round (gathering): a forward waits for all of them
        self.forwards = 0
        self.batch_sizes: collections.deque[int] = collections.deque(maxlen=1000)
        self.batch_tickets: collections.deque[tuple[int, ...]] = collections.deque(maxlen=1000)
        self._arrivals = 0
        self._jobs: queue.SimpleQueue[tuple[list[_Call], threading.Event] | None] = queue.SimpleQueue()
        self._forwarder: threading.Thread | None = None

    def __getattr__(self, name: str) -> Any:
        if name == "backend":   # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.backend, name)

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W) float32 disparity px of one (H, W, 3) uint8 RGB pair, computed with the others' calls
        that wait at the same time; raises what the backend raised for this pair."""
        with self._condition:
            call = _Call(left, right, self._arrivals)
            self._arrivals += 1
            self._queue.append(call)
            self._condition.notify_all()   # the head may wait for this one (gather mode)
            self._condition.wait_for(lambda: call.done or self._may_lead(call))
            lead = not call.done
            if lead:   # `call` heads the queue: the next forward takes it and up to max_batch - 1 behind it
                self._busy = True
                cap = self.max_batch or len(self._queue)
                batch, self._queue = self._queue[:cap], self._queue[cap:]
                self.batch_tickets.append(tuple(c.ticket for c in batch))
        if lead:
            try:
                self._forward(batch)
            finally:
                with self._condition:
                    for waiting in batch:
                        waiting.done = True
                    self._busy = False
                    self._condition.notify_all()
        if call.error is not None:
            raise call.error
        return call.result

    def _may_lead(self, call: _Call) -> bool:
        """(Condition held.) `call` starts the next forward: the backend is free, `call` came first of
        those waiting (no overtaking: the fairness rule), and in gather mode every thread of the round
        waits already, or a full batch does."""
        if self._busy or not self._queue or self._queue[0] is not call:
            return False
        wanted = self._taking_part if not self.max_batch else min(self._taking_part, self.max_batch)
        return len(self._queue) >= wanted

    @contextlib.contextmanager
    def gathering(self, threads: int) -> Iterator[Any]:
        """Gather mode for a caller that starts `threads` threads' pairs together (`ccnext-bag process
        --rigs`): until each of them has called the `leave` this yields (when its pair is done), a
        forward starts only once every one still in the round waits in `compute`, so the passes of
        one round go through one forward. Without it (the node) a pass that finds the backend free
        runs at once."""
        left = [0]

        def leave() -> None:
            with self._condition:
                left[0] += 1
                self._taking_part -= 1
                self._condition.notify_all()

        with self._condition:
            self._taking_part += threads
        try:
            yield leave
        finally:
            with self._condition:   # threads that never left (an error before their start)
                self._taking_part -= threads - left[0]
                self._condition.notify_all()

    def close(self) -> None:
        """End the forward thread (after the forward in progress) and close the wrapped backend."""
        with self._condition:
            if self._forwarder is not None:
                self._jobs.put(None)
                self._forwarder = None
        close = getattr(self.backend, "close", None)
        if close is not None:
            close()

    def _forward(self, batch: list[_Call]) -> None:
        """Run `batch` in the forward thread (started at the first forward, again if it ever ended)."""
        done = threading.Event()
        with self._condition:
            if self._forwarder is None or not self._forwarder.is_alive():
                self._forwarder = threading.Thread(target=self._serve, name="batching_forward", daemon=True)
                self._forwarder.start()
            self._jobs.put((batch, done))
        done.wait()

    def _serve(self) -> None:
        """The forward thread: the batches handed to it, one after another, until close()."""
        while True:
            job = self._jobs.get()
            if job is None:
                return
            batch, done = job
            try:
                self._run(batch)
            finally:
                done.set()

    def _run(self, batch: list[_Call]) -> None:
        """One forward for `batch` (compute_batch), or one call after another; results into the calls."""
        compute_batch = getattr(self.backend, "compute_batch", None)
        self.batch_sizes.append(len(batch))
        if compute_batch is not None and len(batch) > 1:
            try:
                self.forwards += 1
                results = compute_batch([c.left for c in batch], [c.right for c in batch])
            except Exception:  # one pair's problem (a size the network refuses): each alone below
                pass
            else:
                for call, result in zip(batch, results, strict=True):
                    call.result = result
                return
        for call in batch:
            try:
                self.forwards += 1
                call.result = self.backend.compute(call.left, call.right)
            except Exception as err:  # raised again in the thread whose pair it was
                call.error = err
