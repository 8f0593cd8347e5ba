"""Pairing left and right images by time stamp (exact, or approximate within a slop).

Stamps are integer nanoseconds. Pure Python, deterministic, O(queue_size) per item.

Policy:
- exact: a left and a right item pair when their stamps are equal.
- approximate: when an item arrives, it pairs with the unmatched item of the other side whose
  stamp is closest (ties: the older one), provided ``|difference| <= slop``; otherwise it waits.
- When a pair is emitted, every queued item not newer than the pair's stamp on its own side can
  no longer be emitted in order and is discarded (counted in ``dropped``).
- Each side's queue holds at most ``queue_size`` unmatched items; the oldest is discarded beyond.
- An item whose stamp is not newer than the last emitted pair's stamp on its side is rejected
  (``add`` returns None, ``rejected_out_of_order`` counts it), so output stamps strictly increase
  on each side. ``reset()`` forgets that history, e.g. after a clock jump back or a bag loop.
"""

from __future__ import annotations

import argparse
import bisect
import math
import numbers
from dataclasses import dataclass
from typing import Any

SIDES = ("left", "right")


@dataclass(frozen=True)
class StereoPair:
    """One left and one right item that belong together; stamps in int nanoseconds."""

    left: Any
    right: Any
    left_stamp: int
    right_stamp: int


class StereoSynchronizer:
    """Pairs left/right items by stamp; see the module docstring for the policy.

    Counters: ``dropped`` (unmatched items discarded), ``rejected_out_of_order`` (items older than
    the last emitted pair), ``pairs`` (pairs emitted). They survive ``reset()``.
    """

    def __init__(self, approximate: bool = False, slop_s: float = 0.02, queue_size: int = 5) -> None:
        if not isinstance(queue_size, numbers.Integral) or queue_size < 1:
            raise ValueError(f"queue_size must be an integer >= 1, got {queue_size!r}")
        slop_s = float(slop_s)
        if not math.isfinite(slop_s) or slop_s < 0:
            raise ValueError(f"slop_s must be finite and >= 0 seconds, got {slop_s}")
        self.approximate = bool(approximate)
        self.slop_ns = round(slop_s * 1e9)
        self.queue_size = int(queue_size)
        self.dropped = 0
        self.rejected_out_of_order = 0
        self.pairs = 0
        # per side: stamps sorted ascending, items in the same order
        self._stamps: dict[str, list[int]] = {side: [] for side in SIDES}
        self._items: dict[str, list[Any]] = {side: [] for side in SIDES}
        self._last_emitted: dict[str, int | None] = {side: None for side in SIDES}

    @property
    def pending(self) -> tuple[int, int]:
        """Unmatched (left, right) items waiting."""
        return len(self._stamps["left"]), len(self._stamps["right"])

    def reset(self) -> None:
        """Discard queued items (counted as dropped) and forget the last emitted stamps."""
        for side in SIDES:
            self.dropped += len(self._stamps[side])
            self._stamps[side].clear()
            self._items[side].clear()
            self._last_emitted[side] = None

    def add(self, side: str, stamp_ns: int, item: Any) -> StereoPair | None:
        """Offer one item; returns the pair it completes, or None (queued or rejected)."""
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        if not isinstance(stamp_ns, numbers.Integral) or isinstance(stamp_ns, bool):
            raise TypeError(f"stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}")
        stamp_ns = int(stamp_ns)
        last = self._last_emitted[side]
        if last is not None and stamp_ns <= last:
            self.rejected_out_of_order += 1
            return None
        other = "right" if side == "left" else "left"
        index = self._match(self._stamps[other], stamp_ns)
        if index is None:
            self._enqueue(side, stamp_ns, item)
            return None
        other_stamp = self._stamps[other].pop(index)
        other_item = self._items[other].pop(index)
        stamps = {side: stamp_ns, other: other_stamp}
        items = {side: item, other: other_item}
        for s in SIDES:
            self._discard_older(s, stamps[s])
            self._last_emitted[s] = stamps[s]
        self.pairs += 1
        return StereoPair(left=items["left"], right=items["right"],
                          left_stamp=stamps["left"], right_stamp=stamps["right"])

    def _match(self, stamps: list[int], stamp_ns: int) -> int | None:
        """Index of the other side's stamp to pair with, or None."""
        if not self.approximate:
            i = bisect.bisect_left(stamps, stamp_ns)
            return i if i < len(stamps) and stamps[i] == stamp_ns else None
        best = None
        for i, s in enumerate(stamps):  # ascending, so the first of equal distances is the older
            distance = abs(s - stamp_ns)
            if distance <= self.slop_ns and (best is None or distance < abs(stamps[best] - stamp_ns)):
                best = i
        return best

    def _enqueue(self, side: str, stamp_ns: int, item: Any) -> None:
        stamps, items = self._stamps[side], self._items[side]
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            items[i] = item  # a repeated stamp replaces the queued item
            self.dropped += 1
            return
        stamps.insert(i, stamp_ns)
        items.insert(i, item)
        if len(stamps) > self.queue_size:
            del stamps[0], items[0]
            self.dropped += 1

    def _discard_older(self, side: str, stamp_ns: int) -> None:
        stamps = self._stamps[side]
        n = bisect.bisect_right(stamps, stamp_ns)
        if n:
            del stamps[:n], self._items[side][:n]
            self.dropped += n


def add_bag_sync_arguments(parser: argparse.ArgumentParser) -> None:
    """Bag pairing options shared by ccnext-train and ccnext-eval (the node's sync parameters)."""
    parser.add_argument("--approximate-sync", action="store_true",
                        help="bag: pair by nearest stamp within --sync-slop (per-camera stamps, e.g. KITTI)")
    parser.add_argument("--sync-slop", type=float, default=0.02, metavar="S",
                        help="bag: approximate sync tolerance, seconds (default 0.02)")
