#!/usr/bin/env python3
"""Where SGBM's disparity sits against the ground truth, and whether the matcher is the cause.

For each set (KITTI 2015 000005: gt_disparity.png / 256 px; KITTI odometry 07 frames 168-170:
annotated lidar depth turned into disparity with fx * B from calib.txt; Middlebury 2014 Motorcycle
from scikit-image, structured-light ground truth, where installed; the generated frames of
bags/synthetic_stereo, odd ones, as they are and through depth_filter_data.real_camera, as a control
with exact depth) it prints, on pixels with ground truth, in the original pixel grid:
  - d_SGBM - d_gt (median, and the median per fifth of the image width), with config/kitti.yaml's
    SGBM settings (bags/synthetic_stereo.params.yaml's on the generated frames) and with other
    OpenCV modes and windows (HH, 3WAY, window 3 and 9);
  - the matcher-free offset: per textured pixel with ground truth (|Sobel x| > 20), the shift delta px
    that minimises the 5x5 mean of |L(u, v) - R(u - d_gt - delta, v)| (bicubic, parabola-refined),
    its median per frame. It says where the images themselves agree, with no matcher and no
    smoothness term: on the generated frames it is 0 (the control); what it shows on a real pair is
    between the images and the ground truth, and SGBM's median minus it is SGBM's own bias.

    python scripts/diagnose_disparity_offset.py
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from depth_filter_data import (  # noqa: E402
    KITTI_2015_000005,
    KITTI_ODOMETRY_07,
    KITTI_PARAMS,
    SAMPLE_PARAMS,
    GroundTruthFrame,
    cpu_and_load,
    generated_frames,
    kitti_frame,
    kitti_odometry_frames,
    middlebury_motorcycle,
    real_camera,
)

from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher  # noqa: E402

SHIFTS = np.arange(-2.0, 2.0001, 0.125)


def gt_disparity(frame: GroundTruthFrame) -> np.ndarray:
    """(H, W) float32 px, NaN unknown: fx * B / z_gt - doffs (for KITTI 2015 exactly gt_disparity.png / 256;
    doffs = cx_right - cx_left, 0 but on Middlebury)."""
    fb = frame.infos[0].p[0, 3] - frame.infos[1].p[0, 3]
    doffs = frame.infos[1].p[0, 2] - frame.infos[0].p[0, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (fb / frame.depth_gt - doffs).astype(np.float32)


def matcher_free_offset(frame: GroundTruthFrame, truth: np.ndarray) -> float:
    """Median over textured pixels with ground truth of the shift delta px (in [-2, 2], bicubic,
    parabola-refined) that minimises the 5x5 box mean of |L(u, v) - R(u - d_gt - delta, v)|; pixels
    whose best shift is at either end of the range (no correspondence near d_gt) are left out."""
    left = cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    right = cv2.cvtColor(frame.right, cv2.COLOR_RGB2GRAY).astype(np.float32)
    rows, cols = np.mgrid[0:left.shape[0], 0:left.shape[1]].astype(np.float32)
    known = np.isfinite(truth)
    base = np.where(known, cols - truth, -1e6).astype(np.float32)
    costs = []
    for shift in SHIFTS:
        warped = cv2.remap(right, base - np.float32(shift), rows, cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=-1e6)
        residual = np.where(warped > -1, np.abs(left - warped), 255).astype(np.float32)
        costs.append(cv2.boxFilter(residual, -1, (5, 5)))
    cost = np.stack(costs)
    best = np.argmin(cost, axis=0)
    i = np.clip(best, 1, len(SHIFTS) - 2)[None]
    a, b, c = (np.take_along_axis(cost, i + k, 0)[0] for k in (-1, 0, 1))
    curvature = a - 2 * b + c
    step = SHIFTS[1] - SHIFTS[0]
    vertex = np.where(curvature > 0, (a - c) / np.where(curvature > 0, curvature, 1), 0)
    refined = SHIFTS[i[0]] + step * 0.5 * vertex
    used = (known & (np.abs(cv2.Sobel(left, cv2.CV_32F, 1, 0)) > 20) & (best > 0) & (best < len(SHIFTS) - 1))
    return float(np.median(refined[used]))


def sgbm_difference(frames: list[GroundTruthFrame], config: SgbmConfig, mode: int | None = None,
                    **overrides) -> tuple[float, list[float], int]:
    """(median d_SGBM - d_gt, medians per fifth of the width, pixel count) over all frames, through
    SgbmMatcher with `overrides` of its config; `mode` (a cv2.STEREO_SGBM_MODE_*) instead matches with
    cv2.StereoSGBM directly at that mode, the same settings otherwise."""
    matcher = SgbmMatcher(replace(config, **overrides))
    if mode is not None:
        c = matcher.config
        opencv = cv2.StereoSGBM_create(
            minDisparity=c.min_disparity, numDisparities=c.disparity_range,
            blockSize=c.correlation_window_size,
            P1=round(c.p1), P2=round(c.p2), disp12MaxDiff=c.disp12_max_diff, preFilterCap=c.prefilter_cap,
            uniquenessRatio=round(c.uniqueness_ratio), speckleWindowSize=c.speckle_size,
            speckleRange=c.speckle_range, mode=mode)

        def compute(left: np.ndarray, right: np.ndarray) -> np.ndarray:
            grey = [cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) for image in (left, right)]
            raw = opencv.compute(*grey)
            return np.where(raw > max(c.min_disparity * 16, 0), raw / 16.0, np.nan)
    else:
        compute = matcher.compute
    diffs, columns = [], []
    for frame in frames:
        truth = gt_disparity(frame)
        d = compute(frame.left, frame.right)
        valid = np.isfinite(d) & np.isfinite(truth)
        diffs.append((d - truth)[valid])
        columns.append(np.nonzero(valid)[1] * 5 // d.shape[1])
    diff, column = np.concatenate(diffs), np.concatenate(columns)
    return float(np.median(diff)), [float(np.median(diff[column == k])) for k in range(5)], len(diff)


def report(name: str, frames: list[GroundTruthFrame], params_file: Path) -> None:
    from ccnext_ros.params import load_params_file

    config = load_params_file(params_file).backend.sgbm
    median, fifths, count = sgbm_difference(frames, config)
    offsets = [matcher_free_offset(f, gt_disparity(f)) for f in frames]
    print(f"{name} ({params_file.name}): d_SGBM - d_gt median {median:+.3f} px over {count} pixels; "
          f"per fifth of the width {' '.join(f'{v:+.2f}' for v in fifths)}; matcher-free offset "
          f"{' '.join(f'{v:+.3f}' for v in offsets)} px")
    variants = {"HH": {"full_dp": True}, "3WAY": {"mode": cv2.STEREO_SGBM_MODE_SGBM_3WAY},
                "window 3": {"correlation_window_size": 3}, "window 9": {"correlation_window_size": 9}}
    line = ", ".join(f"{label} {sgbm_difference(frames, config, **overrides)[0]:+.3f}"
                     for label, overrides in variants.items())
    print(f"    other SGBM settings, median d_SGBM - d_gt px: {line}")


def main() -> int:
    generated = generated_frames()[1::2]
    report("generated, odd frames", generated, SAMPLE_PARAMS)
    report("generated, odd frames through real_camera",
           [real_camera(f, seed=250 + i) for i, f in enumerate(generated)], SAMPLE_PARAMS)
    try:
        report("Middlebury 2014 Motorcycle (scikit-image)", [middlebury_motorcycle()], KITTI_PARAMS)
    except ImportError:
        print("Middlebury skipped: scikit-image is not installed")
    if (KITTI_ODOMETRY_07 / "image_depth_annotated").is_dir():
        report("KITTI odometry 07, frames 168-170", kitti_odometry_frames(KITTI_ODOMETRY_07), KITTI_PARAMS)
    if (KITTI_2015_000005 / "Calib.txt").is_file():
        report("KITTI 2015 000005", [kitti_frame(KITTI_2015_000005)], KITTI_PARAMS)
    print(cpu_and_load())
    return 0


if __name__ == "__main__":
    sys.exit(main())
