"""Temporal filter of a disparity stream: per-pixel exponential moving average with a change gate and hold.

For each pixel, with state s (last output) and new disparity d (px, NaN invalid):
    d valid, s valid, |d - s| <= delta_px   ->  alpha * d + (1 - alpha) * s   (alpha: new frame's weight)
    d valid otherwise                       ->  d                             (a real change is taken at once)
    d invalid, s valid, held < hold_frames  ->  s                             (keeps its last value)
    d invalid otherwise                     ->  invalid
alpha 0 turns the average off (d is taken as it is); hold_frames 0 turns the hold off. The state is
dropped (`reset_reason` says why) on a new calibration, a new image size, a stamp going backwards
and a gap between stamps longer than `max_gap_s`; the frame after a reset is passed through.

`warmup_frames(config)`: how many frames before a split point a run must start so that its outputs
from that point on equal those of a run over the whole stream within `tolerance_px`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

WARMUP_TOLERANCE_PX = 1e-3


@dataclass(frozen=True)
class TemporalConfig:
    """alpha: weight of the new frame in [0, 1] (0: no averaging). delta_px: largest change averaged,
    px (>= 0). hold_frames: frames an invalid pixel keeps its last valid value (0: none).
    max_gap_s: a longer gap between stamps starts afresh."""

    alpha: float = 0.0
    delta_px: float = 0.25
    hold_frames: int = 0
    max_gap_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
        if not self.delta_px >= 0.0:
            raise ValueError(f"delta_px must be >= 0, got {self.delta_px}")
        if self.hold_frames < 0:
            raise ValueError(f"hold_frames must be >= 0, got {self.hold_frames}")

    @property
    def enabled(self) -> bool:
        return self.alpha > 0.0 or self.hold_frames > 0


def warmup_frames(config: TemporalConfig, tolerance_px: float = WARMUP_TOLERANCE_PX) -> int:
    """Leading frames a run needs to match a whole-stream run within `tolerance_px` (0 when off).

    warmup = hold_frames + ceil(log(tolerance_px / delta_px) / log(1 - alpha)): a pixel invalid at
    the split shows a held value in the whole-stream run for up to hold_frames frames; after that
    the two runs' states differ by at most (1 - alpha) * delta_px (a larger difference is not
    averaged), shrinking by (1 - alpha) per frame. The bound holds while a pixel's changes do not
    straddle delta_px in one run and not in the other (noise far below delta_px).
    """
    if not config.enabled:
        return 0
    ema = 0
    if 0.0 < config.alpha < 1.0 and config.delta_px > tolerance_px:
        ema = math.ceil(math.log(tolerance_px / config.delta_px) / math.log(1.0 - config.alpha))
    return config.hold_frames + ema


class TemporalFilter:
    """The per-pixel state of one disparity stream; `update` once per frame, in stamp order."""

    def __init__(self, config: TemporalConfig) -> None:
        self.config = config
        self.reset_reason = ""         # why the last reset happened ("" before the first frame)
        self.resets = 0
        self._value: np.ndarray | None = None   # (H, W) float32 last output, NaN invalid
        self._held: np.ndarray | None = None    # (H, W) int32 frames the value has been held
        self._stamp_ns: int | None = None
        self._calibration: Any = None

    def reconfigure(self, config: TemporalConfig) -> None:
        """New settings from the next frame on; the state is kept."""
        self.config = config

    def reset(self, reason: str = "reset") -> None:
        self._value = self._held = None
        self.reset_reason, self.resets = reason, self.resets + 1

    def _reset_reason(self, shape: tuple[int, ...], stamp_ns: int, calibration: Any) -> str:
        if self._value is None:
            return "first frame"
        if shape != self._value.shape:
            return "image size changed"
        if calibration != self._calibration:
            return "new calibration"
        if stamp_ns < self._stamp_ns:
            return "stamp went backwards"
        if stamp_ns - self._stamp_ns > self.config.max_gap_s * 1e9:
            return "gap between frames"
        return ""

    def update(self, disparity: np.ndarray, stamp_ns: int,
               calibration: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Filter one frame -> ((H, W) float32 disparity px NaN invalid, (H, W) bool held pixels).

        disparity: (H, W) px, NaN invalid. stamp_ns: the frame's stamp. calibration: any value that
        compares equal for the same calibration (a change resets).
        """
        d = np.asarray(disparity, dtype=np.float32)
        reason = self._reset_reason(d.shape, int(stamp_ns), calibration)
        if reason:
            self.reset(reason)
        self._stamp_ns, self._calibration = int(stamp_ns), calibration
        if self._value is None:
            self._value, self._held = d.copy(), np.zeros(d.shape, dtype=np.int32)
            return d.copy(), np.zeros(d.shape, dtype=bool)
        c, s = self.config, self._value
        new_valid, old_valid = np.isfinite(d), np.isfinite(s)
        alpha = np.float32(c.alpha if c.alpha > 0.0 else 1.0)
        with np.errstate(invalid="ignore"):
            averaged = new_valid & old_valid & (np.abs(d - s) <= np.float32(c.delta_px))
        out = np.where(averaged, alpha * d + (np.float32(1.0) - alpha) * s, d)
        held = ~new_valid & old_valid & (self._held < c.hold_frames)
        out = np.where(held, s, out).astype(np.float32)
        self._held = np.where(held, self._held + 1, 0).astype(np.int32)
        self._value = out
        return out.copy(), held
