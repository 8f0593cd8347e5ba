"""`make demo`: depth from the bundled sample bag through the depth_node pipeline.

Runs `ccnext-bag process` (same code as the live node) on bags/synthetic_stereo with its params
file, then writes into out/demo/:
    depth_<frame>.png   the left image above its depth (turbo on inverse depth, near = red), a colour bar
                        in metres and a legend for invalid pixels and the matcher's unsearched margin
    depth.mp4           every processed pair as a video frame: the left image beside its depth on the
                        same colour scale and legend, the stamp (`ccnext-bag process --preview`)
    depth_bag/          the processed rosbag2 bag (depth, depth/camera_info, disparity, points2)
    summary.txt         pairs, fps, latency, and AbsRel / delta<1.25 against the bag's exact ground truth
No trained CCNeXt weights ship with the repository, so the default backend is OpenCV SGBM;
`python -m ccnext_ros.demo --weights FILE_OR_DIR` runs the network instead.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

from ccnext_core.bags.io import detect_stereo_topics, read_images, read_rgb_images
from ccnext_core.errors import CCNeXtError
from ccnext_core.evaluation import pictures
from ccnext_core.evaluation.metrics import depth_metrics

from .bag.preview import PreviewWriter, pair_rate
from .bag.process import process_bag
from .params import ParameterError, build_config, load_params_file

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "synthetic_stereo"
SAMPLE_PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"


def depth_figure(left_rgb: np.ndarray, depth: np.ndarray, title: str, min_depth: float | None = None,
                 max_depth: float | None = None) -> np.ndarray:
    """Left image above its colour-mapped depth, a colour bar in metres and a legend (BGR uint8).

    The colour scale is the node's depth/color one (pictures.depth_limits within min/max_depth).
    Height: 2 H + 2 title strips + the colour bar + the legend (pictures.py sizes), width W.
    """
    width = depth.shape[1]
    near, far = pictures.depth_limits(depth, min_depth=min_depth, max_depth=max_depth)
    panel, entries = pictures.depth_panel(depth, near, far)
    return np.vstack([
        pictures.title_strip(width, f"left image, {title}"),
        cv2.cvtColor(left_rgb, cv2.COLOR_RGB2BGR),
        pictures.title_strip(width, f"depth, {title}"),
        panel,
        pictures.depth_colour_bar(width, near, far),
        pictures.legend(width, entries),
    ])


def run_demo(out_dir: Path, bag: Path = SAMPLE_BAG, params: Path = SAMPLE_PARAMS, weights: str | None = None,
             frame: int | None = None, progress: bool = True, sync_slop: float | None = None) -> list[str]:
    """Process ``bag`` into ``out_dir`` and evaluate it; returns the summary lines (also in summary.txt).

    ``sync_slop`` (s): pair by approximate sync within it (bags whose cameras stamp separately).
    Raises CCNeXtError when no pair was processed, saying why.
    """
    values = dict(load_params_file(params).values) if params else {}
    if weights:
        values.update(backend="ccnext", weights=weights)
    if sync_slop is not None:
        values.update(approximate_sync=True, sync_slop=sync_slop)
    config = build_config(values)
    out_dir.mkdir(parents=True, exist_ok=True)
    processed = out_dir / "depth_bag"
    shutil.rmtree(processed, ignore_errors=True)
    topics = detect_stereo_topics(bag)
    video = out_dir / "depth.mp4"
    video.unlink(missing_ok=True)   # a rerun replaces the video, as it replaces the bag
    preview = PreviewWriter(video, pair_rate(bag, topics.left_image), config.backend.name, config.min_depth,
                            config.max_depth)
    try:
        summary = process_bag(bag, processed, config, topics, progress=progress, on_pair=preview.add)
    finally:
        preview.close()
    if summary.damage:
        raise CCNeXtError(summary.damage)
    if summary.pairs == 0:
        gap = summary.largest_stamp_gap_s()
        hint = (f"; the left and right stamps differ by up to {1e3 * gap:.1f} ms: add --approximate-sync"
                if gap and not config.approximate_sync else "")
        raise CCNeXtError(f"no stereo pair was processed from {summary.images} images of {bag}{hint}")

    predicted = read_images(processed, summary.output_topics["depth"])
    truth = read_images(bag, topics.depth) if topics.depth else {}
    lefts = read_rgb_images(bag, topics.left_image)   # Image or CompressedImage
    stamps = sorted(predicted)
    gt_all, pred_all = [], []
    for stamp in stamps:
        if stamp in truth:
            gt, pred = truth[stamp].astype(np.float64), predicted[stamp].astype(np.float64)
            both = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
            gt_all.append(gt[both])
            pred_all.append(pred[both])
    index = len(stamps) // 2 if frame is None else min(max(frame, 0), len(stamps) - 1)
    png = out_dir / f"depth_{index:04d}.png"
    stamp = stamps[index]
    figure = depth_figure(lefts[stamp], predicted[stamp], f"frame {index}, backend {config.backend.name}",
                          config.min_depth, config.max_depth)
    cv2.imwrite(str(png), figure)

    backend = config.backend.name
    lines = [f"ccnext demo on {bag.relative_to(REPO) if bag.is_relative_to(REPO) else bag}"]
    if config.backend_auto_selected or backend == "sgbm":
        lines.append("backend: sgbm (OpenCV StereoSGBM). No trained CCNeXt weights ship with the repository; "
                     "run `python -m ccnext_ros.demo --weights FILE_OR_DIR` (a project checkpoint or the "
                     "authors' release folder) to use the network.")
    else:
        lines.append(f"backend: {backend} ({config.backend.weights})")
    lines += summary.lines()
    if gt_all:
        metrics = depth_metrics(np.concatenate(gt_all), np.concatenate(pred_all))
        truth_pixels = sum(int(np.isfinite(truth[s]).sum()) for s in stamps if s in truth)
        coverage = sum(len(g) for g in gt_all) / truth_pixels
        lines.append(f"vs ground truth ({len(gt_all)} frames, {100 * coverage:.1f} % of pixels have depth): "
                     f"AbsRel {metrics['abs_rel']:.4f}, delta<1.25 {metrics['a1']:.4f}, "
                     f"RMSE {metrics['rmse']:.3f} m")
    else:
        lines.append("no ground-truth depth topic in the bag: metrics skipped")
    lines.append(f"depth image: {png}")
    lines.append(f"depth video: {video} ({preview.frames} frames at {preview.fps:.3g} fps, the left image "
                 "beside its depth)")
    lines.append(f"processed bag: {processed}")
    (out_dir / "summary.txt").write_text("\n".join(lines) + "\n")
    return lines


def build_parser() -> argparse.ArgumentParser:
    """The demo's options (the README lists every one)."""
    parser = argparse.ArgumentParser(prog="python -m ccnext_ros.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", type=Path, default=Path("out/demo"), help="default: out/demo")
    parser.add_argument("--bag", type=Path, default=SAMPLE_BAG, help="default: the bundled sample bag")
    parser.add_argument("--params-file", type=Path, default=SAMPLE_PARAMS, help="depth_node params file")
    parser.add_argument("--weights", help="CCNeXt weights (checkpoint file or the authors' release folder)")
    parser.add_argument("--frame", type=int, help="which processed frame to draw (default: the middle one)")
    parser.add_argument("--approximate-sync", action="store_true",
                        help="pair images by nearest stamps (bags whose cameras stamp separately, e.g. "
                             "bags/synthetic_kitti_bare.mcap)")
    parser.add_argument("--sync-slop", type=float, default=0.01,
                        help="with --approximate-sync, s (default 0.01)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        lines = run_demo(args.out_dir, args.bag, args.params_file, args.weights, args.frame,
                         sync_slop=args.sync_slop if args.approximate_sync else None)
    except (CCNeXtError, ParameterError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
