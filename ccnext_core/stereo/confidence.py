"""Per-pixel confidence of a left-view disparity map, and flip post-processing. Pure numpy.

Conventions (rectified pair, disparity d >= 0 px): the left pixel (u, v) sees the right image at
(u - d_L, v); the right pixel (x, v) sees the left image at (x + d_R, v).

* Left-right consistency: the right view's disparity, sampled where the left pixel lands,
  ``d_R(u - d_L(u))``, should equal ``d_L(u)``. Occluded pixels (their surface is hidden from the
  right camera) and mismatches break that; confidence falls linearly with the difference.
* The right view's disparity from any left-view matcher: mirror both images and swap them. The
  mirrored right image is then a "left" image whose partner lies at u' - d, as the matcher
  expects; its output, mirrored back, is the right view's disparity (`right_view_disparity`).
  Cost: a second matcher pass.
* Flip post-processing (monodepth2's ``batch_post_process_disparity``): average the prediction
  with the one on the mirrored, *unswapped* pair (what CCNeXt's flip augmentation trains for:
  both views mirrored, baseline negated), taking the mirrored prediction alone near the left
  border, where the plain one must guess (no match in the right image), and the plain one alone
  near the right border. Cost: a second network pass.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

Matcher = Callable[[np.ndarray, np.ndarray], np.ndarray]   # (left, right) images -> (H, W) left disparity px

DEFAULT_TOLERANCE_PX = 1.0
_EDGE_START, _EDGE_SLOPE = 0.05, 20.0   # monodepth2: ramp from 5 % to 10 % of the width


def mirror(image: np.ndarray) -> np.ndarray:
    """Horizontally mirrored copy of an (H, W) or (H, W, C) array."""
    return np.ascontiguousarray(np.asarray(image)[:, ::-1])


def _pad_left(image: np.ndarray, pad_px: int) -> np.ndarray:
    widths = [(0, 0), (pad_px, 0)] + [(0, 0)] * (image.ndim - 2)
    return np.pad(image, widths, mode="edge")


def right_view_disparity(matcher: Matcher, left: np.ndarray, right: np.ndarray,
                         pad_px: int = 0) -> np.ndarray:
    """(H, W) float32 right-view disparity px from a left-view `matcher`, run on the mirrored, swapped pair.

    pad_px: columns of edge padding put left of the mirrored pair (and cut off the result), for a
    matcher that leaves its first columns unsearched (SGBM: min_disparity + disparity_range);
    without it the right view's last columns would get no disparity.
    """
    first, second = _pad_left(mirror(right), pad_px), _pad_left(mirror(left), pad_px)
    disparity = np.asarray(matcher(first, second), dtype=np.float32)[:, pad_px:]
    return mirror(disparity)


def mirrored_prediction(matcher: Matcher, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(H, W) float32 left-view disparity from the mirrored, unswapped pair, mirrored back.

    Only meaningful for a matcher trained with flip augmentation (CCNeXt); a block matcher such as
    SGBM searches the wrong direction on a mirrored pair.
    """
    return mirror(np.asarray(matcher(mirror(left), mirror(right)), dtype=np.float32))


def warp_right_to_left(right_disparity: np.ndarray, left_disparity: np.ndarray) -> np.ndarray:
    """The right view's disparity seen from each left pixel: d_R(u - d_L(u), v), linearly interpolated.

    Both (H, W) px. Returns (H, W) float32, NaN where d_L is not finite, where u - d_L falls outside
    the right image, or where a neighbour of the sample point is NaN.
    """
    right = np.asarray(right_disparity, dtype=np.float64)
    left = np.asarray(left_disparity, dtype=np.float64)
    if right.shape != left.shape or right.ndim != 2:
        raise ValueError(f"disparities must be (H, W) of one size, got {right.shape} and {left.shape}")
    h, w = left.shape
    x = np.arange(w)[None, :] - left
    inside = np.isfinite(x) & (x >= 0) & (x <= w - 1)
    x = np.where(inside, x, 0.0)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(w - 2, 0))
    frac = x - x0
    rows = np.arange(h)[:, None]
    x1 = np.minimum(x0 + 1, w - 1)
    sample = (1.0 - frac) * right[rows, x0] + frac * right[rows, x1]
    return np.where(inside, sample, np.nan).astype(np.float32)


def lr_confidence(left_disparity: np.ndarray, right_disparity: np.ndarray,
                  tolerance_px: float = DEFAULT_TOLERANCE_PX) -> np.ndarray:
    """(H, W) float32 confidence in [0, 1] of the left disparity from the left-right difference.

    confidence = 2 ** -(|d_L - d_R(u - d_L)| / tolerance_px) ** 2: 1 when both views agree, 0.5 at a
    difference of `tolerance_px`, 1/16 at twice that, and 0 where either value is missing or the
    match falls outside the right image.
    """
    if not tolerance_px > 0:
        raise ValueError(f"tolerance_px must be > 0, got {tolerance_px}")
    return confidence_of_difference(lr_difference(left_disparity, right_disparity), tolerance_px)


def lr_difference(left_disparity: np.ndarray, right_disparity: np.ndarray) -> np.ndarray:
    """(H, W) float32 |d_L - d_R(u - d_L)| px; NaN where either is missing or the match leaves the image."""
    warped = warp_right_to_left(right_disparity, left_disparity)
    return np.abs(np.asarray(left_disparity, dtype=np.float32) - warped)


def confidence_of_difference(difference: np.ndarray,
                             tolerance_px: float = DEFAULT_TOLERANCE_PX) -> np.ndarray:
    """(H, W) float32 `lr_confidence` of an `lr_difference` (NaN -> 0)."""
    confidence = np.exp2(-np.square(difference / tolerance_px))
    return np.nan_to_num(confidence, nan=0.0).astype(np.float32)


def validity_confidence(disparity: np.ndarray) -> np.ndarray:
    """(H, W) float32: 1 where the disparity is finite (the matcher kept it), 0 where it is NaN."""
    return np.isfinite(disparity).astype(np.float32)


def matcher_lr_confidence(matcher: Matcher, left: np.ndarray, right: np.ndarray, left_disparity: np.ndarray,
                          tolerance_px: float = DEFAULT_TOLERANCE_PX, pad_px: int = 0) -> np.ndarray:
    """Confidence of `left_disparity` (computed by `matcher` on the pair) from one mirrored pass.

    For SGBM this grades the pixels its own uniqueness / left-right filters kept (those it dropped
    are NaN, hence 0) by the difference to an independent right-view match; pad_px as in
    `right_view_disparity`.
    """
    return lr_confidence(left_disparity, right_view_disparity(matcher, left, right, pad_px), tolerance_px)


def post_process_disparity(disparity: np.ndarray, mirrored_disparity: np.ndarray) -> np.ndarray:
    """monodepth2's flip post-processing of two (H, W) left-view predictions -> (H, W) float32.

    `mirrored_disparity` is `mirrored_prediction`'s output. Weights: the mirrored one alone over the
    left 5 % of the width, the plain one alone over the right 5 %, linear ramps to the mean by 10 %.
    Where one input is NaN the other is used.
    """
    plain = np.asarray(disparity, dtype=np.float32)
    flipped = np.asarray(mirrored_disparity, dtype=np.float32)
    if plain.shape != flipped.shape or plain.ndim != 2:
        raise ValueError(f"predictions must be (H, W) of one size, got {plain.shape} and {flipped.shape}")
    w = plain.shape[1]
    column = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :]
    left_weight = 1.0 - np.clip(_EDGE_SLOPE * (column - _EDGE_START), 0.0, 1.0)   # 1 at the left edge
    right_weight = left_weight[:, ::-1]
    mean = 0.5 * (plain + flipped)
    blended = right_weight * plain + left_weight * flipped + (1.0 - left_weight - right_weight) * mean
    blended = np.where(np.isnan(plain), flipped, np.where(np.isnan(flipped), plain, blended))
    return np.broadcast_to(blended, plain.shape).astype(np.float32)


def occlusion_mask(left_disparity: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """(H, W) bool: left pixels with no visible match in the right view, from an exact dense disparity.

    A left pixel u lands on x = u - d(u) in the right image; it is hidden when a pixel further right
    in its row lands at least `margin_px` left of x (a nearer surface covers it), or out of view when
    x < 0. margin_px > 0 leaves out the pixels at occlusion edges that are only partly covered.
    """
    disparity = np.asarray(left_disparity, dtype=np.float64)
    if disparity.ndim != 2 or not np.all(np.isfinite(disparity)):
        raise ValueError("occlusion_mask needs a finite (H, W) disparity (ground truth)")
    x = np.arange(disparity.shape[1])[None, :] - disparity
    # Smallest landing position of the pixels to the right of each pixel (inf for the last column).
    right_min = np.minimum.accumulate(x[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([right_min[:, 1:], np.full((x.shape[0], 1), np.inf)], axis=1)
    return (x >= right_min + margin_px) | (x < 0)
