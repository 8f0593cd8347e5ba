"""Per-pixel depth uncertainty in metres from the matcher's own evidence.

Depth z = f * B / d, so a disparity error sigma_d (px) becomes

    sigma_z = z^2 * sigma_d / (f * B)          (metres; f px, B metres)

to first order. sigma_d per pixel (`disparity_sigma`), one of:
    matched, left-right checked:   floor_px + lr_gain * min(|d_L - d_R(u - d_L)|, lr_cap_px)
    matched, no right-view value:  lr_missing_px   (the match lands where the right view has none)
    matched, not checked:          unchecked_px    (no left-right pass was run)
    hole-filled:                   filled_px + filled_jump_gain * jump  (jump: the step across the hole)
    held by the temporal filter:   unchecked_px
all times `scale` (the backend's px per matched px: 1 for SGBM, image width / network input width
for CCNeXt, whose disparity is predicted at the input size).

The SGBM constants (`SGBM_MODEL`) were fit by scripts/fit_uncertainty.py on real data: the three
annotated frames 168-170 of KITTI odometry sequence 07 (lidar depth of KITTI depth completion), with
config/kitti.yaml's SGBM settings; each constant (or line) is the 92nd percentile of the disparity
error of its pixels, halved, so that |z - z_gt| <= 2 sigma_z holds for about 92 % of them.
Held out (scripts/bench_depth_filters.py, docs/DEPTH_NODE.md): KITTI 2015 000005 84.8 % within
2 sigma_z (86.0 % at fill_holes_max_px 64), Middlebury 2014 Motorcycle 94.6 %, the generated odd
frames 99.1 % (96.5 % through a real-camera model): loose on ideal synthetic images.
Why real data: on KITTI, SGBM's disparity sits 0.33 px (2015 000005) and 0.42 px (odometry 07)
below the lidar ground truth at the median, and the images themselves, aligned with no matcher,
agree best 0.22-0.28 px below it (scripts/diagnose_disparity_offset.py; 0.000 px on the generated
frames, the control). So most of the offset lies between KITTI's images and its ground truth (most
likely its lidar-camera or rectification calibration: a residual a real rig has too), not in the
matcher, which reads -0.007 px on Middlebury; SGBM adds 0.08-0.14 px on KITTI's images. The earlier fit on
the generated scenes only (`--fit-on generated`: floor 0.189 px, 92 % there) covered 61.6 % on
KITTI 2015 000005. `CCNEXT_MODEL` is the same model; it is not validated: no trained CCNeXt weights
exist to fit or check it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class DisparityNoiseModel:
    """Constants of `disparity_sigma`, all px (gains px per px)."""

    floor_px: float
    lr_gain: float
    lr_cap_px: float
    lr_missing_px: float
    unchecked_px: float
    filled_px: float
    filled_jump_gain: float
    scale: float = 1.0

    def scaled(self, scale: float) -> DisparityNoiseModel:
        return replace(self, scale=float(scale))


# Fit by scripts/fit_uncertainty.py on KITTI odometry 07 frames 168-170 (real; see the module docstring).
SGBM_MODEL = DisparityNoiseModel(floor_px=0.514, lr_gain=1.423, lr_cap_px=4.63, lr_missing_px=1.515,
                                 unchecked_px=0.677, filled_px=0.802, filled_jump_gain=0.486)
CCNEXT_MODEL = SGBM_MODEL   # unvalidated (no trained weights); scaled by width / input_width


def disparity_sigma(model: DisparityNoiseModel, shape: tuple[int, int],
                    lr_difference: np.ndarray | None = None,
                    filled: np.ndarray | None = None, jump: np.ndarray | None = None,
                    held: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 sigma_d px of each pixel (see the module docstring for the cases).

    lr_difference: (H, W) px |d_L - d_R(u - d_L)|, NaN where the right view has no value; None when
    no left-right pass ran. filled: (H, W) bool hole-filled pixels, jump: their (H, W) px step
    (`holes.FilledDisparity`). held: (H, W) bool pixels the temporal filter held. Pixels without a
    disparity get a value too; the caller masks them.
    """
    m = model
    if lr_difference is None:
        sigma = np.full(shape, m.unchecked_px, dtype=np.float32)
    else:
        diff = np.asarray(lr_difference, dtype=np.float32)
        checked = np.float32(m.floor_px) + np.float32(m.lr_gain) * np.minimum(diff, np.float32(m.lr_cap_px))
        sigma = np.where(np.isfinite(diff), checked, np.float32(m.lr_missing_px)).astype(np.float32)
    if filled is not None:
        step = np.nan_to_num(np.asarray(jump, dtype=np.float32), nan=0.0) if jump is not None else 0.0
        sigma = np.where(filled, np.float32(m.filled_px) + np.float32(m.filled_jump_gain) * step, sigma)
    if held is not None:
        sigma = np.where(held, np.float32(m.unchecked_px), sigma)
    return (sigma * np.float32(m.scale)).astype(np.float32)


def depth_sigma(depth: np.ndarray, sigma_d: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """(H, W) float32 sigma_z = z^2 * sigma_d / (fx * baseline), metres; NaN where depth is not finite.

    depth: (H, W) metres, NaN invalid. sigma_d: (H, W) px. fx: px. baseline: metres, > 0.
    """
    if not (fx > 0 and baseline > 0):
        raise ValueError(f"fx and baseline must be > 0, got {fx} and {baseline}")
    z = np.asarray(depth, dtype=np.float64)
    sigma = np.square(z) * np.asarray(sigma_d, dtype=np.float64) / (fx * baseline)
    return np.where(np.isfinite(z), sigma, np.nan).astype(np.float32)


def coverage(depth: np.ndarray, sigma_z: np.ndarray, depth_gt: np.ndarray,
             k: float = 2.0) -> tuple[float, int]:
    """(share of pixels with |z - z_gt| <= k * sigma_z, their count) over pixels where depth,
    sigma_z and depth_gt (> 0) are all finite."""
    z, s, g = (np.asarray(a, dtype=np.float64) for a in (depth, sigma_z, depth_gt))
    valid = np.isfinite(z) & np.isfinite(s) & np.isfinite(g) & (g > 0)
    count = int(valid.sum())
    if count == 0:
        return float("nan"), 0
    return float(np.mean(np.abs(z[valid] - g[valid]) <= k * s[valid])), count
