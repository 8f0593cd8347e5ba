"""One backend shared by the worker threads of several stereo rigs: passes waiting together go
through one batched forward.

The scheduling rule (docs/DEPTH_NODE.md, "Several cameras"): a `compute` call that finds the backend
free runs at once; calls that come while a forward runs wait for it to end, and every call waiting
then goes into the next forward together (`compute_batch`: batch = the number of waiting calls, one
per rig at most since each rig's worker waits for its own). So no call waits for more than the one
forward in progress, and none is passed over. A backend without `compute_batch` (sgbm, an exported
runtime fixed at batch 1, a child process) runs the gathered calls one after another, in arrival order.

Errors: a call whose own pair fails gets its own exception; a batched forward that fails as a whole
is tried again one call at a time, so one rig's bad pair cannot fail the others'.
"""

from __future__ import annotations

import collections
import contextlib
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
    done: bool = False
    result: Any = None
    error: BaseException | None = None


class BatchingBackend:
    """`backend` (a disparity backend: `name`, `compute(left, right)`) for several threads at once.

    Every other attribute (`name`, `delta_d`, `describe`, `cancel`, `deadline`, `close`, ...) is the
    wrapped backend's. Counters: `forwards` (calls of the wrapped backend's compute / compute_batch),
    `batch_sizes` (the size of each forward, the newest last; bounded).
    """

    def __init__(self, backend: Any) -> None:
        self.backend = backend
        self._condition = threading.Condition()
        self._queue: list[_Call] = []
        self._busy = False
        self._taking_part = 0   # threads of a round (gathering): a forward waits for all of them
        self.forwards = 0
        self.batch_sizes: collections.deque[int] = collections.deque(maxlen=1000)

    def __getattr__(self, name: str) -> Any:
        if name == "backend":   # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.backend, name)

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W) float32 disparity px of one (H, W, 3) uint8 RGB pair, computed with the others' calls
        that wait at the same time; raises what the backend raised for this pair."""
        call = _Call(left, right)
        with self._condition:
            self._queue.append(call)
            self._condition.wait_for(
                lambda: call.done or (not self._busy and len(self._queue) >= self._taking_part))
            lead = not call.done
            if lead:
                self._busy = True
        if lead:
            try:
                with self._condition:   # the queue holds `call` and all that came during the last forward
                    batch, self._queue = self._queue, []
                self._run(batch)
            finally:
                with self._condition:
                    for waiting in batch:
                        waiting.done = True
                    self._busy = False
                    self._condition.notify_all()
        if call.error is not None:
            raise call.error
        return call.result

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
