"""Why stereo images do not become pairs: lost in transport, or left/right stamps that differ.

The live node feeds `InputMonitor` every image stamp it receives (and the middleware's
message-lost counts where the RMW reports them) and asks `diagnose` now and then. Evidence, over
the last `window` stamps per camera:

- the publishers' period, estimated as the median spacing of consecutive stamps (the shorter of
  the two cameras); a camera that received fewer images than its stamp span implies lost some;
- for each image inside the other camera's stamp span: a partner within the pairing tolerance
  (equal stamps, or `sync_slop` with approximate sync), a partner at an *offset* (nearest other
  stamp closer than half a period but beyond the tolerance: the stamps differ), or no partner
  (it was lost on the other side);
- message-lost events counted by the RMW since the previous diagnosis.

`diagnose` returns at most one Diagnosis per kind ("transport", "stamps", "one_camera") with the
fix in its message; "one_camera": one camera sends images and the other none (a dead or not yet
started driver, or an incompatible QoS), its `side` is the silent camera.
Pure Python on integer nanosecond stamps; no ROS imports.
"""

from __future__ import annotations

import bisect
import collections
import math
import statistics
from dataclasses import dataclass

SIDES = ("left", "right")
FASTDDS_DEFAULT_SHM_SEGMENT = 512 * 1024   # bytes, Fast DDS's default shared-memory segment
_MIN_EVIDENCE = 3                         # images before a diagnosis is made
_MIN_FRACTION = 0.1                       # share of images that must be affected
_SILENT_EVIDENCE = 5                      # images of one camera while the other sent none
_OUTAGE_PERIODS = 10                      # a gap this long in both cameras: they stopped (restart)


@dataclass(frozen=True)
class SideEvidence:
    """What one camera's recent stamps say; counts are images, period in ns (None: unknown yet)."""

    received: int
    expected: int
    period_ns: int | None
    partnered: int
    offset_partner: int
    no_partner: int
    lost_events: int

    @property
    def missing(self) -> int:
        """Images the stamp gaps say never arrived."""
        return max(0, self.expected - self.received)


@dataclass(frozen=True)
class Diagnosis:
    """kind: "transport" (images lost on the way), "stamps" (partners at an offset) or "one_camera"
    (`side` sent no image); message: the fix."""

    kind: str
    message: str
    offset_ms: float | None = None
    side: str | None = None


@dataclass(frozen=True)
class InputContext:
    """What the node knows about the subscriptions when it asks for a diagnosis."""

    subscription_reliability: str = "best_effort"   # of the image subscriptions now
    publishers_offer: str | None = None             # "reliable" / "best_effort" / None (unknown)
    image_bytes: int = 0                            # size of the last image message
    # width * height of the last camera_info: a lower bound on an image's size (1 byte per pixel)
    # while no image has arrived yet (the middleware's lost-sample events can come first)
    info_pixels: int = 0
    approximate_sync: bool = False
    sync_slop_s: float = 0.02


class InputMonitor:
    """Recent image stamps per camera and the RMW's message-lost counts; see the module docstring."""

    def __init__(self, approximate: bool = False, slop_s: float = 0.02, window: int = 50) -> None:
        self.tolerance_ns = round(slop_s * 1e9) if approximate else 0
        self._stamps: dict[str, collections.deque[int]] = {s: collections.deque(maxlen=window) for s in SIDES}
        self._lost: dict[str, int] = dict.fromkeys(SIDES, 0)
        self._news = 0   # images and lost events since the last diagnose()
        self._images_new: dict[str, int] = dict.fromkeys(SIDES, 0)   # images per camera since then

    def image(self, side: str, stamp_ns: int) -> None:
        """Record one received image; a stamp that goes back (bag loop) starts the history afresh,
        and so does a gap of both cameras (the publishers stopped and restarted: nothing was lost
        on the way, nothing was sent)."""
        stamps = self._stamps[side]
        if stamps and (stamp_ns <= stamps[-1] or self._both_stopped(side, stamp_ns)):
            self.reset()
        stamps.append(int(stamp_ns))
        self._news += 1
        self._images_new[side] += 1

    def lost(self, side: str, count: int) -> None:
        """Messages the RMW reported lost on `side`'s image subscription (counted until the next diagnose)."""
        self._lost[side] += int(count)
        self._news += int(count)

    def _both_stopped(self, side: str, stamp_ns: int) -> bool:
        period = self.period_ns()
        last = self._stamps[side][-1]
        if period is None or stamp_ns - last <= _OUTAGE_PERIODS * period:
            return False
        other = self._stamps["right" if side == "left" else "left"]
        return not other or other[-1] <= last + period

    def reset(self) -> None:
        for side in SIDES:
            self._stamps[side].clear()
            self._lost[side] = 0
            self._images_new[side] = 0

    def period_ns(self) -> int | None:
        """The publishers' period (ns): the shorter median stamp spacing of the two cameras."""
        periods = [p for p in (_period_ns(list(self._stamps[side])) for side in SIDES) if p is not None]
        return min(periods) if periods else None

    def evidence(self, side: str) -> SideEvidence:
        """The evidence of camera `side` over its recent stamps."""
        own = list(self._stamps[side])
        other = sorted(self._stamps["right" if side == "left" else "left"])
        period = self.period_ns()
        expected = len(own)
        if period is not None and own:
            expected = max(expected, round((own[-1] - own[0]) / period) + 1)
        partnered = offset = none = 0
        if other:
            margin = (period or 0) // 2 + self.tolerance_ns
            for stamp in own:
                if not other[0] - margin <= stamp <= other[-1] + margin:
                    continue  # the partner may still be on its way
                distance = _nearest_distance(other, stamp)
                if distance <= self.tolerance_ns:
                    partnered += 1
                elif period is not None and distance < period / 2:
                    offset += 1
                else:
                    none += 1
        return SideEvidence(len(own), expected, period, partnered, offset, none, self._lost[side])

    def offset_ms(self) -> float | None:
        """Median offset right - left (ms) of the left images' nearest right stamps; None without both."""
        left, right = list(self._stamps["left"]), sorted(self._stamps["right"])
        if not left or not right:
            return None
        offsets = []
        for stamp in left:
            i = bisect.bisect_left(right, stamp)
            nearest = min((right[j] for j in (i - 1, i) if 0 <= j < len(right)), key=lambda s: abs(s - stamp))
            offsets.append(nearest - stamp)
        return statistics.median(offsets) / 1e6

    def diagnose(self, context: InputContext | None = None) -> list[Diagnosis]:
        """Diagnoses of the recent input, "stamps" before "transport".

        Empty when nothing is wrong (yet), and when nothing arrived since the last call: a camera
        that stopped does not repeat its last diagnosis forever.
        """
        if not self._news:
            return []
        self._news = 0
        context = context or InputContext()
        images_new, self._images_new = self._images_new, dict.fromkeys(SIDES, 0)
        silent = [side for side in SIDES if not images_new[side]]
        if len(silent) == 1:  # a camera not started yet, dead, or behind an incompatible QoS
            heard = "right" if silent[0] == "left" else "left"
            if images_new[heard] >= _SILENT_EVIDENCE:
                self._lost = dict.fromkeys(SIDES, 0)
                return [Diagnosis("one_camera", f"no images from the {silent[0]} camera while the {heard} "
                                  f"one sent {images_new[heard]}: no pairs, no depth. Is its driver "
                                  "running, and does its QoS match the subscription?", side=silent[0])]
        sides = {side: self.evidence(side) for side in SIDES}
        self._lost = dict.fromkeys(SIDES, 0)
        found = []
        offset_images = sum(e.offset_partner for e in sides.values())
        considered = sum(e.partnered + e.offset_partner + e.no_partner for e in sides.values())
        if offset_images >= _MIN_EVIDENCE and offset_images > 0.5 * considered:
            found.append(self._stamps_diagnosis(offset_images, considered, context))
        lost_events = sum(e.lost_events for e in sides.values())
        no_partner = sum(e.no_partner for e in sides.values())
        missing = sum(e.missing for e in sides.values())
        expected = sum(e.expected for e in sides.values())
        if (lost_events >= _MIN_EVIDENCE
                or no_partner >= _MIN_EVIDENCE and no_partner >= _MIN_FRACTION * max(considered, 1)
                or missing >= _MIN_EVIDENCE and missing >= _MIN_FRACTION * max(expected, 1)):
            found.append(Diagnosis("transport", _transport_message(sides, context)))
        return found

    def _stamps_diagnosis(self, offset_images: int, considered: int, context: InputContext) -> Diagnosis:
        offset = self.offset_ms() or 0.0
        slop_ms = math.ceil(1.5 * abs(offset))
        if context.approximate_sync:
            fix = (f"sync_slop {context.sync_slop_s} s is smaller than that; set sync_slop >= "
                   f"{slop_ms / 1e3:.3f}")
        else:
            fix = ("exact sync pairs none of them; set approximate_sync true and sync_slop >= "
                   f"{slop_ms / 1e3:.3f}")
        message = (f"left and right stamps differ: {offset_images} of {considered} recent images have a "
                   f"partner {offset:+.1f} ms away (right - left, median), not within the pairing "
                   f"tolerance; {fix}")
        return Diagnosis("stamps", message, offset)


def _period_ns(stamps: list[int]) -> int | None:
    steps = [b - a for a, b in zip(stamps, stamps[1:], strict=False) if b > a]
    return round(statistics.median(steps)) if len(steps) >= 2 else None


def _nearest_distance(sorted_stamps: list[int], stamp: int) -> int:
    i = bisect.bisect_left(sorted_stamps, stamp)
    return min(abs(sorted_stamps[j] - stamp) for j in (i - 1, i) if 0 <= j < len(sorted_stamps))


def _transport_message(sides: dict[str, SideEvidence], context: InputContext) -> str:
    parts = []
    for side, e in sides.items():
        rate = f", stamps {e.period_ns / 1e6:.0f} ms apart" if e.period_ns else ""
        lost = f", {e.lost_events} reported lost by the middleware" if e.lost_events else ""
        parts.append(f"{side} received {e.received} of ~{e.expected}{rate}, "
                     f"{e.no_partner} without a partner{lost}")
    fixes = []
    if context.subscription_reliability != "reliable" and context.publishers_offer == "reliable":
        fixes.append("the publishers offer reliable but the subscription is best effort: set "
                     "image_qos_reliability auto (default) or reliable")
    elif context.publishers_offer == "best_effort":
        fixes.append("a publisher is best effort, so nothing repairs a loss: make the camera driver "
                     "publish reliable if it can")
    # A stereo driver writes both images of a pair into its one segment, back to back.
    if context.image_bytes:
        pair = f"a stereo pair of {2 * context.image_bytes / 2**20:.1f} MiB"
        pair_bytes = 2 * context.image_bytes
    else:
        pair = (f"a stereo pair of at least {2 * context.info_pixels / 2**20:.1f} MiB (camera_info's size "
                "at 1 byte per pixel; no image arrived yet)")
        pair_bytes = 2 * context.info_pixels
    if pair_bytes > FASTDDS_DEFAULT_SHM_SEGMENT:
        fixes.append(f"{pair} exceeds Fast DDS's default "
                     "512 KiB shared-memory segment: start the camera driver and this node with "
                     "FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA, or give both a Fast DDS profile with a "
                     "larger SHM <segment_size>")
    fixes.append("see docs/DEPTH_NODE.md, section 'Large images and DDS'")
    return f"images lost in transport ({'; '.join(parts)}): " + "; ".join(fixes)
