"""Time ranges of one long bag, processed apart and merged back (`ccnext-bag process --split-seconds`).

A bag's log-time span is cut into consecutive half-open windows ``[start_ns, end_ns)``. A window's
run writes the outputs of exactly the pairs whose completing image was logged inside it, so the
windows' outputs, concatenated in order, are the serial run's. To get there each run

- starts reading ``lead_ns`` before its window (camera_infos, the synchroniser's queue and the
  last stamps are then as in the serial run by the first pair of the window), and skips the pairs
  completed before the window without computing them;
- with a stateful processor (``DepthProcessor.warmup_frames`` > 0, the temporal filter) computes the
  last ``warmup_frames`` of those pairs too, in order, and drops their outputs;
- reads on past its window only while a pair of the window still waits for a camera_info written
  later in the file.

State carried from pair to pair cannot be rebuilt exactly by a finite lead-in: the temporal filter
is an exponential average behind a change gate (a pixel whose change straddles ``temporal_delta`` in
one run and not in the other stays apart for good), and ``points_period_s`` picks the clouds by the
stamp of the last one. ``split_refusal`` names such settings and ``--split-seconds`` refuses them, so
the merged bag is the serial run's bit for bit or not made at all. (The warm-up above stays for a
processor whose state reaches back a fixed number of frames, which it then rebuilds exactly.)
``check_split_seconds`` bounds the range length from below (``MIN_SPLIT_S``), ``split_windows`` the
number of ranges (``MAX_RANGES``) and ``check_lead`` the lead-in of each (``MAX_LEAD_PER_RANGE``
times its length), so that the ranges together read the bag a bounded number of times.

Pure: no ROS import; the processor and pairs are what ``bag_process`` hands in.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ccnext_core.bags.io import BagReader, BagWriter
from ccnext_core.errors import CCNeXtError

_NS = 1_000_000_000
LEAD_MARGIN_NS = _NS   # read at least 1 s before a window, whatever the frame rate
# Every range reads LEAD_MARGIN_NS (or more) before it: shorter ranges would read more lead-in than
# range, so the whole run would grow with the number of ranges instead of with the bag.
MIN_SPLIT_S = LEAD_MARGIN_NS / _NS
MAX_RANGES = 10_000   # per bag: each range is a task, a partial bag and a file merged at the end
MAX_LEAD_PER_RANGE = 4   # a range reads at most this many times its own length before it


class SplitError(CCNeXtError, ValueError):
    """--split-seconds cannot be honoured (a bad length, too many ranges, state carried across pairs)."""


def check_split_seconds(seconds: float) -> float:
    """``seconds`` if it is a finite range length of at least MIN_SPLIT_S; else SplitError."""
    if not math.isfinite(seconds) or seconds < MIN_SPLIT_S:
        raise SplitError(f"--split-seconds must be a finite number of seconds >= {MIN_SPLIT_S:g} (each "
                         f"range reads {MIN_SPLIT_S:g} s before it), got {seconds:g}")
    return seconds


def split_refusal(values: Mapping[str, Any], points: bool) -> str | None:
    """Why ranges of a run with these parameter values could differ from the serial run, or None.

    values: the node parameters (missing ones at their defaults, which carry no state). points:
    points2 is among the outputs (only then does ``points_period_s`` matter).
    """
    reasons = []
    if float(values.get("temporal_alpha", 0.0)) > 0 or int(values.get("temporal_hold_frames", 0)) > 0:
        reasons.append("the temporal filter (temporal_alpha / temporal_hold_frames) carries each "
                       "pixel's state from pair to pair and a range cannot start from the serial run's "
                       "state")
    if points and float(values.get("points_period_s", 0.0)) > 0:
        reasons.append("points_period_s picks the clouds by the stamp of the previous one")
    if not reasons:
        return None
    return ("--split-seconds would not equal the serial run: " + "; ".join(reasons)
            + "; process whole bags (--jobs over several inputs) or turn it off")


@dataclass(frozen=True)
class TimeWindow:
    """Log times ``[start_ns, end_ns)`` of one range; None: open (the bag's first / last range)."""

    start_ns: int | None
    end_ns: int | None
    index: int = 0

    def contains(self, log_time_ns: int) -> bool:
        return ((self.start_ns is None or log_time_ns >= self.start_ns)
                and (self.end_ns is None or log_time_ns < self.end_ns))

    def before(self, log_time_ns: int) -> bool:
        return self.start_ns is not None and log_time_ns < self.start_ns

    def after(self, log_time_ns: int) -> bool:
        return self.end_ns is not None and log_time_ns >= self.end_ns


def split_windows(start_ns: int, end_ns: int, seconds: float) -> list[TimeWindow]:
    """Consecutive windows of ``seconds`` covering ``[start_ns, end_ns]`` (first open below, last
    open above, so no message falls outside); one window when the span is no longer than that.
    SplitError for a length below MIN_SPLIT_S (or not finite) and for more than MAX_RANGES windows."""
    check_split_seconds(seconds)
    step = round(seconds * _NS)
    count = max(1, -(-(end_ns - start_ns + 1) // step))   # integer ceil: no float for ns spans
    if count > MAX_RANGES:
        raise SplitError(f"--split-seconds {seconds:g} cuts {(end_ns - start_ns) / _NS:.0f} s into {count} "
                         f"ranges, more than {MAX_RANGES}: give at least "
                         f"{math.ceil((end_ns - start_ns + 1) / MAX_RANGES / _NS)} s")
    cuts = [start_ns + i * step for i in range(1, count)]
    bounds = [None, *cuts, None]
    return [TimeWindow(bounds[i], bounds[i + 1], i) for i in range(count)]


def lead_ns(frame_period_ns: int, warmup_frames: int, queue_size: int) -> int:
    """How long before its window a range starts reading: the warm-up frames, the synchroniser's
    queue and a few frames of slack, and never less than LEAD_MARGIN_NS."""
    return max(LEAD_MARGIN_NS, (warmup_frames + queue_size + 3) * max(frame_period_ns, 0))


def check_lead(window: TimeWindow, lead: int) -> None:
    """SplitError when a range inside the bag (both ends set) would read more than
    MAX_LEAD_PER_RANGE times its length before it: the ranges together would then read the bag that
    many times over (a long synchroniser queue at a low frame rate), growing with their number."""
    if window.start_ns is None or window.end_ns is None:
        return
    length = window.end_ns - window.start_ns
    if lead > MAX_LEAD_PER_RANGE * length:
        raise SplitError(f"--split-seconds {length / _NS:g}: each range would read {lead / _NS:g} s before "
                         f"it (queue_size and the frame rate decide), more than {MAX_LEAD_PER_RANGE} times "
                         f"its length; give --split-seconds {math.ceil(lead / MAX_LEAD_PER_RANGE / _NS)} "
                         "or more")


class WindowGate:
    """Decides, for one window's run, what happens to each pair and when reading may stop.

    ``read_from_ns``: where reading starts. ``keep(log)``: whether a pair completed at ``log`` is
    held for processing at all. ``route(pair, log)``: "process" (in the window; warm-up pairs
    buffered before it have been run through ``warm`` first), "warm-up" (buffered, see below) or
    "skip". ``finished(log, held)``: the reader is past the window and no held pair of it waits.
    """

    def __init__(self, window: TimeWindow, lead: int, warmup_frames: int,
                 warm: Callable[[Any], None]) -> None:
        self.window = window
        self.read_from_ns = None if window.start_ns is None else window.start_ns - lead
        self._warmup: collections.deque[Any] = collections.deque(maxlen=max(warmup_frames, 0) or None)
        self._warmup_frames = max(warmup_frames, 0)
        self._warm = warm

    def keep(self, log_time_ns: int) -> bool:
        return not self.window.after(log_time_ns)

    def route(self, pair: Any, log_time_ns: int) -> str:
        if self.window.before(log_time_ns):
            if self._warmup_frames:
                self._warmup.append(pair)
                return "warm-up"
            return "skip"
        while self._warmup:
            self._warm(self._warmup.popleft())
        return "process"

    def finished(self, log_time_ns: int, held: collections.deque) -> bool:
        return self.window.after(log_time_ns) and not held


def merge_ranges(parts: Iterable[str | Path], out_path: str | Path,
                 declared: Iterable[tuple[str, str]] = ()) -> int:
    """Write the messages of the range outputs ``parts`` (in window order) into the new bag
    ``out_path``, each part in log-time order; returns the number of messages.

    declared: (topic, msgtype) declared first, in this order (what a serial run declares before
    its first message), so that the merged file is the serial run's byte for byte; other topics
    are declared at their first message.
    """
    count = 0
    with BagWriter(out_path) as writer:
        for topic, msgtype in declared:
            writer.add_topic(topic, msgtype)
        for part in parts:
            with BagReader(part, strict=True) as reader:
                for raw in reader.messages():
                    writer.write(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
                    count += 1
    return count


__all__ = ["LEAD_MARGIN_NS", "MAX_LEAD_PER_RANGE", "MAX_RANGES", "MIN_SPLIT_S", "SplitError", "TimeWindow",
           "WindowGate", "check_lead", "check_split_seconds", "lead_ns", "merge_ranges", "split_refusal",
           "split_windows"]
