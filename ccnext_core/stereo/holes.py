"""Hole filling of a left-view disparity along rows: occlusions take the farther side, flat runs interpolate.

An invalid run of at most `max_px` pixels in a row, with a valid pixel on both sides (disparity
d_left on its left, d_right on its right, run length n px, jump J = d_right - d_left), is one of:

    sides agree:      |J| <= max(AGREE_PX, AGREE_RELATIVE * min(d_left, d_right))
                      -> linear interpolation between the two sides (one surface across the hole)
    occlusion-shaped: J > that tolerance (the farther side is on the left) and |n - J| <= OCCLUSION_SLACK_PX
                      -> the farther (left, smaller) side's disparity
    anything else:    stays invalid

In the left view the pixels hidden from the right camera lie just left of a nearer object's left
edge, in a band as wide as the disparity jump: a background pixel u is occluded when u - d_far
falls behind the object, i.e. for e - (d_near - d_far) <= u < e (e: the edge). Those pixels
belong to the background, so the farther side is the safe guess there (RealSense's "farest from
around" mode makes the same choice; copying the nearer side would fatten the foreground). A run
between two disagreeing sides that is not shaped like that (the nearer side on the left, or a run
much longer or shorter than the jump) hides an unmatched surface of unknown depth, often a thin
object or part of the nearer one: neither side is safe, so it is left invalid.

Pure numpy, no state: `fill_holes(disparity, max_px, first_column)` -> `FilledDisparity`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FILLED_CONFIDENCE_MAX = 0.5   # a filled pixel's confidence is at most this (min_confidence > 0.5 drops it)
AGREE_PX = 1.0                # sides this close (px) ...
AGREE_RELATIVE = 0.3          # ... or within this share of the farther side's disparity are one surface
OCCLUSION_SLACK_PX = 4        # an occlusion band may be this much longer or shorter than the jump (px)


@dataclass(frozen=True)
class FilledDisparity:
    """Result of `fill_holes`, all (H, W).

    disparity: float32 px, NaN invalid, the input with the holes filled. filled: bool, pixels that
    were filled. source_column: int64, for a filled pixel the farther side's column (the value it
    took at an occlusion; the side whose confidence it gets when interpolated; -1 elsewhere).
    jump: float32 px, for a filled pixel |d_left_side - d_right_side| of its run (NaN elsewhere).
    interpolated: bool, filled pixels whose sides agreed (the rest are occlusion fills).
    """

    disparity: np.ndarray
    filled: np.ndarray
    source_column: np.ndarray
    jump: np.ndarray
    interpolated: np.ndarray


def fill_holes(disparity: np.ndarray, max_px: int, first_column: int = 0) -> FilledDisparity:
    """Fill invalid runs of <= `max_px` pixels between two valid pixels of one row (rules: module docstring).

    disparity: (H, W) px, left view, NaN invalid. max_px: longest run filled, px (0: nothing).
    first_column: pixels left of it are outside the searched area (SGBM's unsearched margin): they
    are never filled and never serve as a side. Equal sides take the left side's column as source.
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
    candidate = (~valid & (left >= 0) & (right < width) & (run <= max_px) & (columns >= first_column)
                 & (max_px > 0))
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))
    left_value = values[rows, np.clip(left, 0, width - 1)]
    right_value = values[rows, np.clip(right, 0, width - 1)]
    step = right_value - left_value          # > 0: the left side is the farther one
    farther = np.minimum(left_value, right_value)
    agree = np.abs(step) <= np.maximum(np.float32(AGREE_PX), np.float32(AGREE_RELATIVE) * farther)
    occlusion = ~agree & (step > 0) & (np.abs(run - step) <= OCCLUSION_SLACK_PX)
    interpolated = candidate & agree
    fill = interpolated | (candidate & occlusion)
    t = ((columns - left) / np.maximum(run + 1, 1)).astype(np.float32)
    linear = left_value + t * step
    take_left = left_value <= right_value
    source = np.where(fill, np.where(take_left, left, right), -1)
    out = values.copy()
    out[fill] = np.where(agree, linear, left_value)[fill]
    jump = np.where(fill, np.abs(step), np.float32(np.nan)).astype(np.float32)
    return FilledDisparity(out, fill, source.astype(np.int64), jump, interpolated)


def filled_confidence(confidence: np.ndarray, filled: FilledDisparity) -> np.ndarray:
    """(H, W) float32 confidence with each filled pixel set to min(FILLED_CONFIDENCE_MAX, its source's)."""
    conf = np.asarray(confidence, dtype=np.float32).copy()
    rows, cols = np.nonzero(filled.filled)
    sources = conf[rows, filled.source_column[rows, cols]]
    conf[rows, cols] = np.minimum(np.float32(FILLED_CONFIDENCE_MAX), sources)
    return conf
