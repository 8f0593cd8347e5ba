#!/usr/bin/env python3
"""Figures of the depth filters (issue 19, items 1-3), each frame through ccnext_ros DepthProcessor.

1. Hole filling at fill_holes_max_px 0 vs --fill (64): density inside the searched area (columns
   from min_disparity + disparity_range on), the share of today's holes there that get filled, and
   AbsRel on filled vs matched pixels (pixels with ground truth).
2. Temporal filter at temporal_alpha 0 vs --alpha (0.4): static scene (one generated pair, 8 copies
   with independent sensor noise of sigma 2 grey levels, 0.1 s apart): per-pixel std of depth over
   8 frames (frames 1-8 from the reset, and 9-16 once the filter has settled); moving sequence
   (the 20 generated drive frames): per-frame AbsRel filtered / unfiltered.
3. Uncertainty: the share of valid pixels with |z - z_gt| <= 2 sigma_z (depth/uncertainty), on
   the generated frames (odd ones: scripts/fit_uncertainty.py --fit-on generated used the even ones;
   the shipped fit uses none), all 20, KITTI odometry 07 frames 168-170 (the shipped fit's data, so
   not a held-out figure), KITTI 2015 000005 (never seen by either fit) and Middlebury 2014
   Motorcycle (scikit-image's copy, where installed; never seen by either fit).

Generated: bags/synthetic_stereo with bags/synthetic_stereo.params.yaml. KITTI: --kitti folder
(default: the shared one) with config/kitti.yaml's SGBM settings; skipped when absent.

    python scripts/bench_depth_filters.py [--kitti DIR] [--fill 64] [--alpha 0.4]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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
    run_processor,
    with_noise,
)


def _config(params_file: Path, **values):
    from ccnext_core.bags.params_file import read_params_file
    from ccnext_ros.params import build_config

    return build_config({**read_params_file(params_file, "depth_node"), "backend": "sgbm", "weights": "",
                         **values})


def _abs_rel(depth: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    m = mask & np.isfinite(depth) & np.isfinite(truth)
    return float(np.mean(np.abs(depth[m] - truth[m]) / truth[m])) if m.any() else float("nan")


def hole_filling(name: str, frames: list[GroundTruthFrame], params_file: Path, fill: int) -> None:
    from ccnext_ros.processor import OutputSelection

    outputs = OutputSelection(disparity=False, points=False)
    config = _config(params_file)
    first = max(config.backend.sgbm.min_disparity + config.backend.sgbm.disparity_range, 0)
    plain = [r["depth"] for r in run_processor(frames, config, outputs)]
    config_filled = _config(params_file, fill_holes_max_px=fill)
    filled = [r["depth"] for r in run_processor(frames, config_filled, outputs)]
    holes = total = filled_count = 0
    density_before = density_after = 0.0
    matched_rel, filled_rel = [], []
    for before, after, frame in zip(plain, filled, frames, strict=True):
        searched = np.zeros(before.shape, dtype=bool)
        searched[:, first:] = True
        hole = searched & ~np.isfinite(before)
        new = hole & np.isfinite(after)
        holes, filled_count, total = holes + hole.sum(), filled_count + new.sum(), total + searched.sum()
        density_before += np.isfinite(before[searched]).sum()
        density_after += np.isfinite(after[searched]).sum()
        matched_rel.append((_abs_rel(after, frame.depth_gt, searched & ~hole), (searched & ~hole).sum()))
        filled_rel.append((_abs_rel(after, frame.depth_gt, new), new.sum()))

    def weighted(items: list[tuple[float, int]]) -> float:
        items = [(v, n) for v, n in items if np.isfinite(v)]
        return sum(v * n for v, n in items) / max(sum(n for _, n in items), 1)

    matched, filled_abs_rel = weighted(matched_rel), weighted(filled_rel)
    print(f"[fill] {name}: density in the searched area {100 * density_before / total:.1f} % -> "
          f"{100 * density_after / total:.1f} % at fill_holes_max_px {fill}; holes filled "
          f"{100 * filled_count / max(holes, 1):.1f} % (goal >= 50 %); AbsRel matched {matched:.4f}, "
          f"filled {filled_abs_rel:.4f} = {filled_abs_rel / matched:.2f}x (goal <= 2x)")


def temporal(frames: list[GroundTruthFrame], alpha: float) -> None:
    from ccnext_ros.processor import OutputSelection

    outputs = OutputSelection(disparity=False, points=False)
    off, on = _config(SAMPLE_PARAMS), _config(SAMPLE_PARAMS, temporal_alpha=alpha)
    static = [with_noise(frames[5], 2.0, seed=i, stamp_ns=frames[0].stamp_ns + i * 100_000_000)
              for i in range(16)]
    stds = {}
    for label, config in (("off", off), ("on", on)):
        depths = np.stack([r["depth"] for r in run_processor(static, config, outputs)])
        stds[label] = depths
    for span, part in (("frames 1-8", slice(0, 8)), ("frames 9-16", slice(8, 16))):
        a, b = stds["off"][part], stds["on"][part]
        valid = np.isfinite(a).all(axis=0) & np.isfinite(b).all(axis=0)
        sa, sb = a[:, valid].std(axis=0), b[:, valid].std(axis=0)
        print(f"[temporal] static noisy pair, {span}: per-pixel depth std mean {sa.mean():.4f} m -> "
              f"{sb.mean():.4f} m ({100 * (1 - sb.mean() / sa.mean()):.0f} % lower; median "
              f"{100 * (1 - np.median(sb) / np.median(sa)):.0f} % lower; goal >= 50 %) at temporal_alpha "
              f"{alpha}, "
              f"{valid.sum()} pixels valid in all 8")
    rels = {}
    for label, config in (("off", off), ("on", on)):
        rels[label] = [_abs_rel(r["depth"], f.depth_gt, np.ones(f.depth_gt.shape, dtype=bool))
                       for r, f in zip(run_processor(frames, config, outputs), frames, strict=True)]
    ratio = np.array(rels["on"]) / np.array(rels["off"])
    print(f"[temporal] generated drive ({len(frames)} frames): AbsRel mean {np.mean(rels['off']):.4f} -> "
          f"{np.mean(rels['on']):.4f}; per frame filtered/unfiltered median {np.median(ratio):.3f}, "
          f"worst {ratio.max():.3f} (goal <= 1.05)")


def uncertainty(name: str, frames: list[GroundTruthFrame], params_file: Path, fill: int = 0) -> None:
    from ccnext_core.stereo.uncertainty import coverage
    from ccnext_ros.processor import OutputSelection

    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    covered = count = 0
    for r, frame in zip(run_processor(frames, _config(params_file, fill_holes_max_px=fill), outputs), frames,
                        strict=True):
        share, n = coverage(r["depth"], r["uncertainty"], frame.depth_gt)
        if n:
            covered, count = covered + share * n, count + n
    print(f"[uncertainty] {name}, fill_holes_max_px {fill}: |z - z_gt| <= 2 sigma_z for "
          f"{100 * covered / max(count, 1):.1f} % of {count} valid pixels (goal 85-98 %)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kitti", type=Path, default=KITTI_2015_000005, help="KITTI 2015 000005 folder")
    parser.add_argument("--fill", type=int, default=64)
    parser.add_argument("--alpha", type=float, default=0.4)
    args = parser.parse_args(argv)

    generated = generated_frames()
    kitti = [kitti_frame(args.kitti)] if (args.kitti / "Calib.txt").is_file() else []
    if not kitti:
        print(f"KITTI skipped: {args.kitti} has no Calib.txt")
    print("backend sgbm; generated: bags/synthetic_stereo (20 frames, 640x192) with "
          f"{SAMPLE_PARAMS.name}; KITTI 2015 000005 (1242x375) with {KITTI_PARAMS.name}")
    hole_filling("generated", generated, SAMPLE_PARAMS, args.fill)
    if kitti:
        hole_filling("KITTI 2015 000005", kitti, KITTI_PARAMS, args.fill)
    temporal(generated, args.alpha)
    uncertainty("generated, odd frames (not in the fit)", generated[1::2], SAMPLE_PARAMS)
    uncertainty("generated, odd frames with noise sigma 2",
                [with_noise(f, 2.0, seed=50 + i) for i, f in enumerate(generated[1::2])], SAMPLE_PARAMS)
    uncertainty("generated, odd frames through real_camera",
                [real_camera(f, seed=250 + i) for i, f in enumerate(generated[1::2])], SAMPLE_PARAMS)
    uncertainty("generated, all 20", generated, SAMPLE_PARAMS, args.fill)
    if (KITTI_ODOMETRY_07 / "image_depth_annotated").is_dir():
        uncertainty("KITTI odometry 07 frames 168-170 (the fit's data)",
                    kitti_odometry_frames(KITTI_ODOMETRY_07),
                    KITTI_PARAMS)
    if kitti:
        for fill in (0, args.fill):
            uncertainty("KITTI 2015 000005 (held out)", kitti, KITTI_PARAMS, fill)
    try:
        motorcycle = [middlebury_motorcycle()]
    except ImportError:
        print("Middlebury skipped: scikit-image is not installed")
    else:
        uncertainty("Middlebury 2014 Motorcycle (held out)", motorcycle, KITTI_PARAMS)
    print(cpu_and_load())
    return 0


if __name__ == "__main__":
    sys.exit(main())
