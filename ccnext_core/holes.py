"""Hole filling of a left-view disparity along rows, background side first.

An invalid run of at most `max_px` pixels in a row, with a valid pixel on both sides, takes the
disparity of the farther side (the smaller disparity). At an occlusion the hidden pixels belong to
the background, so the farther side is the safe guess (RealSense's "farest from around" hole
filling makes the same choice); copying the nearer side would fatten foreground objects.

Pure numpy, no state: `fill_holes(disparity, max_px, first_column)` -> `FilledDisparity`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FILLED_CONFIDENCE_MAX = 0.5   # a filled pixel's confidence is at most this (min_confidence > 0.5 drops it)


@dataclass(frozen=True)
class FilledDisparity:
    """Result of `fill_holes`, all (H, W).

    disparity: float32 px, NaN invalid, the input with the holes filled. filled: bool, pixels that
    were filled. source_column: int64, for a filled pixel the column whose value it took (-1
    elsewhere). jump: float32 px, for a filled pixel |d_left_side - d_right_side| of its run (the
    step the hole hides; NaN elsewhere).
    """

    disparity: np.ndarray
    filled: np.ndarray
    source_column: np.ndarray
    jump: np.ndarray


def fill_holes(disparity: np.ndarray, max_px: int, first_column: int = 0) -> FilledDisparity:
    """Fill invalid runs of <= `max_px` pixels between two valid pixels of one row (farther side wins).

    disparity: (H, W) px, left view, NaN invalid. max_px: longest run filled, px (0: nothing).
    first_column: pixels left of it are outside the searched area (SGBM's unsearched margin): they
    are never filled and never serve as a side. A tie (equal sides) takes the left side.
    """
    values = np.asarray(disparity, dtype=np.float32)
    if values.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {values.shape}")
    if max_px < 0:
        raise ValueError(f"max_px must be >= 0, got {max_px}")
    height, width = values.shape
    columns = np.broadcast_to(np.arange(width), (height, width))
    valid = np.isfinite(values) & (columns >= first_column)
    # Nearest valid column at or left of each pixel (-1: none), at or right of it (width: none).
    left = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    right = np.minimum.accumulate(np.where(valid, columns, width)[:, ::-1], axis=1)[:, ::-1]
    run = right - left - 1
    fill = (~valid & (left >= 0) & (right < width) & (run <= max_px) & (columns >= first_column)
            & (max_px > 0))
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))
    left_value = values[rows, np.clip(left, 0, width - 1)]
    right_value = values[rows, np.clip(right, 0, width - 1)]
    take_left = left_value <= right_value
    source = np.where(fill, np.where(take_left, left, right), -1)
    out = values.copy()
    out[fill] = np.where(take_left, left_value, right_value)[fill]
    jump = np.where(fill, np.abs(left_value - right_value), np.float32(np.nan)).astype(np.float32)
    return FilledDisparity(out, fill, source.astype(np.int64), jump)


def filled_confidence(confidence: np.ndarray, filled: FilledDisparity) -> np.ndarray:
    """(H, W) float32 confidence with each filled pixel set to min(FILLED_CONFIDENCE_MAX, its source's)."""
    conf = np.asarray(confidence, dtype=np.float32).copy()
    rows, cols = np.nonzero(filled.filled)
    sources = conf[rows, filled.source_column[rows, cols]]
    conf[rows, cols] = np.minimum(np.float32(FILLED_CONFIDENCE_MAX), sources)
    return conf
