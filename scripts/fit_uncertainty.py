#!/usr/bin/env python3
"""Fit the SGBM disparity noise model of ccnext_core.stereo.uncertainty (SGBM_MODEL).

Default (--fit-on kitti-odometry, what SGBM_MODEL holds): the three annotated frames 168-170 of the
shared KITTI odometry sequence 07 (real camera; lidar depth of KITTI depth completion's
image_depth_annotated), matched with config/kitti.yaml's SGBM settings. --fit-on generated: the
earlier fit, every other frame of bags/synthetic_stereo (exact depth), clean, with sensor noise of
sigma 2 grey levels, through depth_filter_data.degraded and through depth_filter_data.real_camera,
with the SGBM settings of bags/synthetic_stereo.params.yaml and config/kitti.yaml.
Why real data: on real KITTI pairs SGBM's disparity sits 0.3-0.4 px below the lidar ground truth
(median; 0.07 px or less on the generated scenes), and so do the images themselves, matched without
any matcher (scripts/diagnose_disparity_offset.py); a model fit on generated scenes covers 62 % on
real pairs. Either way KITTI 2015 000005 is never read: it is the held-out check of
scripts/bench_depth_filters.py.

Every pair is hole-filled at fill_holes_max_px 64 (for the filled-pixel constants). For each pixel
the error that sigma_d must cover is e = |z - z_gt| * f * B / z^2 px (so |z - z_gt| <= 2 sigma_z
<=> e <= 2 sigma_d). Each constant is the `--quantile` (0.92) of e over its pixels, halved; the two
lines (left-right difference, hole jump) are least-squares fits of the halved quantile per bin,
then scaled so that their pixels are covered at the quantile. Prints the constants as they go into
SGBM_MODEL.

    python scripts/fit_uncertainty.py [--fit-on kitti-odometry|generated] [--odometry DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from depth_filter_data import (  # noqa: E402
    KITTI_ODOMETRY_07,
    KITTI_PARAMS,
    SAMPLE_PARAMS,
    cpu_and_load,
    degraded,
    generated_frames,
    kitti_odometry_frames,
    real_camera,
    with_noise,
)

FILL_PX = 64


def _scalar(errors: np.ndarray, quantile: float) -> float:
    return float(np.quantile(errors, quantile) / 2.0)


def _line(x: np.ndarray, errors: np.ndarray, quantile: float, bins: int = 12) -> tuple[float, float]:
    """(a, b) with 2 (a + b x) covering `quantile` of the errors, from per-bin quantiles."""
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, bins + 1)))
    centres, targets, weights = [], [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (x >= lo) & (x <= hi)
        if inside.sum() >= 20:
            centres.append(np.median(x[inside]))
            targets.append(np.quantile(errors[inside], quantile) / 2.0)
            weights.append(np.sqrt(inside.sum()))
    a_matrix = np.stack([np.ones(len(centres)), centres], axis=1) * np.array(weights)[:, None]
    a, b = np.linalg.lstsq(a_matrix, np.array(targets) * np.array(weights), rcond=None)[0]
    a, b = max(float(a), 0.01), max(float(b), 0.0)
    # One factor so that the category as a whole is covered at the quantile.
    low, high = 0.1, 10.0
    for _ in range(50):
        mid = 0.5 * (low + high)
        covered = np.mean(errors <= 2.0 * mid * (a + b * x))
        low, high = (mid, high) if covered < quantile else (low, mid)
    return a * high, b * high


def collect(runs: list) -> dict[str, list]:
    """Per category, the errors e px (and the left-right difference / hole jump of the two lines) of
    every (config, frame) run, matched with that config's SGBM settings."""
    from ccnext_core.stereo.confidence import lr_difference, right_view_disparity
    from ccnext_core.stereo.holes import fill_holes
    from ccnext_core.stereo.sgbm import SgbmMatcher

    cats: dict[str, list] = {"checked": [], "missing": [], "matched": [], "filled": []}
    for config, frame in runs:
        fb = frame.infos[0].p[0, 3] - frame.infos[1].p[0, 3]   # fx * baseline, px m
        matcher = SgbmMatcher(config.backend.sgbm)
        first = max(matcher.config.min_disparity + matcher.config.disparity_range, 0)
        disparity = matcher.compute(frame.left, frame.right)
        diff = lr_difference(disparity, right_view_disparity(matcher.compute, frame.left, frame.right, first))
        filled = fill_holes(disparity, FILL_PX, first)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = fb / filled.disparity
        valid = (np.isfinite(z) & (z >= config.min_depth) & (z <= config.max_depth)
                 & np.isfinite(frame.depth_gt))
        error = np.abs(z - frame.depth_gt) * fb / np.square(z)
        matched = valid & ~filled.filled
        cats["matched"].append(error[matched])
        checked = matched & np.isfinite(diff)
        cats["checked"].append(np.stack([diff[checked], error[checked]]))
        cats["missing"].append(error[matched & ~np.isfinite(diff)])
        fill = valid & filled.filled
        cats["filled"].append(np.stack([filled.jump[fill], error[fill]]))
    return cats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quantile", type=float, default=0.92)
    parser.add_argument("--fit-on", choices=("kitti-odometry", "generated"), default="kitti-odometry")
    parser.add_argument("--odometry", type=Path, default=KITTI_ODOMETRY_07,
                        help="KITTI odometry folder with image_2, image_3, image_depth_annotated, calib.txt")
    args = parser.parse_args(argv)

    from ccnext_ros.params import load_params_file

    if args.fit_on == "generated":
        clean = generated_frames()[::2]
        frames = (clean + [with_noise(f, 2.0, seed=i) for i, f in enumerate(clean)]
                  + [degraded(f, seed=100 + i) for i, f in enumerate(clean)]
                  + [real_camera(f, seed=200 + i) for i, f in enumerate(clean)])
        # Both shipped SGBM settings (config/kitti.yaml's range fits the generated frames too).
        runs = [(load_params_file(path), frame) for path in (SAMPLE_PARAMS, KITTI_PARAMS) for frame in frames]
        source = (f"{len(frames)} generated frames ({len(clean)} clean, as many with noise sigma 2, as many "
                  f"degraded, as many through real_camera), each with the SGBM settings of "
                  f"{SAMPLE_PARAMS.name} and {KITTI_PARAMS.name}")
    else:
        if not (args.odometry / "image_depth_annotated").is_dir():
            print(f"error: {args.odometry} has no image_depth_annotated folder", file=sys.stderr)
            return 2
        frames = kitti_odometry_frames(args.odometry)
        runs = [(load_params_file(KITTI_PARAMS), frame) for frame in frames]
        source = (f"{len(frames)} KITTI odometry frames of {args.odometry} with the SGBM settings of "
                  f"{KITTI_PARAMS.name}")
    cats = collect(runs)
    q = args.quantile
    checked = np.concatenate(cats["checked"], axis=1)
    cap = float(np.quantile(checked[0], 0.999))
    floor, gain = _line(np.minimum(checked[0], cap), checked[1], q)
    missing = _scalar(np.concatenate(cats["missing"]), q)
    unchecked = _scalar(np.concatenate(cats["matched"]), q)
    fill = np.concatenate(cats["filled"], axis=1)
    fill_floor, fill_gain = _line(fill[0], fill[1], q)
    print(f"{source}; quantile {q}; pixels: checked {checked.shape[1]}, no right-view value "
          f"{sum(len(m) for m in cats['missing'])}, filled {fill.shape[1]}")
    print(f"SGBM_MODEL = DisparityNoiseModel(floor_px={floor:.3f}, lr_gain={gain:.3f}, lr_cap_px={cap:.2f}, "
          f"lr_missing_px={missing:.3f}, unchecked_px={unchecked:.3f}, filled_px={fill_floor:.3f}, "
          f"filled_jump_gain={fill_gain:.3f})")
    print(cpu_and_load())
    return 0


if __name__ == "__main__":
    sys.exit(main())
