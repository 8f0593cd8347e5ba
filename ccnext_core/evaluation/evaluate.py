"""`ccnext-eval`: evaluate any disparity backend against ground truth.

Ground truth: KITTI-style uint16 PNG (value / 256; 0 = no data) holding disparity px or depth m
(``--gt-kind``), PFM (FlyingThings3D: disparity px, rows stored bottom-up), NPY (float, NaN or 0 =
no data), or a depth topic in a bag. Predictions: a CCNeXt checkpoint (``--weights``) or SGBM.
Writes ``metrics.csv`` (one row per image), ``summary.json`` (means and medians) and, per image, an
error-map picture in the style of the paper's Figure 1: input, predicted depth, AbsRel map stacked.

``ccnext-eval --compare A.csv B.csv`` runs the paper's statistics on two such CSV files instead.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ccnext_core.bags.params_file import read_params_file
from ccnext_core.cli import quiet_closed_pipe
from ccnext_core.errors import CCNeXtError
from ccnext_core.stereo.images import read_rgb
from ccnext_core.stereo.sgbm import PARAMETER_NAMES as SGBM_PARAMETER_NAMES
from ccnext_core.stereo.sgbm import SgbmConfig
from ccnext_core.stereo.sync import add_bag_sync_arguments

from . import pictures as drawing
from .metrics import (
    DEPTH_METRICS,
    DISPARITY_METRICS,
    PROTOCOLS,
    DepthProtocol,
    abs_rel_map,
    depth_valid_mask,
    evaluate_depth,
    evaluate_disparity,
    garg_crop_mask,
)

GT_KINDS = ("disparity", "depth")


class EvaluationError(CCNeXtError, ValueError):
    """Inputs to an evaluation are missing, unreadable or inconsistent (a user mistake)."""


def read_pfm(path: str | Path) -> np.ndarray:
    """A PFM file as float32, rows top-down: (H, W) for ``Pf``, (H, W, 3) for ``PF``."""
    try:
        raw = Path(path).read_bytes()
    except OSError as err:
        raise EvaluationError(f"cannot read {path}: {err.strerror}") from err
    # Header: type, "W H", scale (negative = little endian), each on its own whitespace-separated token.
    tokens = raw.split(maxsplit=4)
    if len(tokens) < 5 or tokens[0] not in (b"PF", b"Pf"):
        raise EvaluationError(f"{path}: not a PFM file")
    try:
        width, height, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError as err:
        raise EvaluationError(f"{path}: malformed PFM header") from err
    channels = 3 if tokens[0] == b"PF" else 1
    header_end = raw.index(tokens[3]) + len(tokens[3]) + 1
    count = width * height * channels
    data = np.frombuffer(raw, dtype="<f4" if scale < 0 else ">f4", count=-1, offset=header_end)
    if data.size < count:
        raise EvaluationError(f"{path}: PFM holds {data.size} values, header says "
                              f"{width}x{height}x{channels}")
    image = data[:count].reshape((height, width, channels) if channels == 3 else (height, width))
    return np.ascontiguousarray(image[::-1]).astype(np.float32)


def read_ground_truth(path: str | Path) -> np.ndarray:
    """(H, W) float32 ground truth from PNG (uint16 / 256), PFM or NPY; NaN where there is no data."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        values = read_pfm(path)
    elif suffix == ".npy":
        try:
            values = np.load(path).astype(np.float32)
        except (OSError, ValueError) as err:
            raise EvaluationError(f"cannot read {path}: {err}") from err
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise EvaluationError(f"cannot read ground-truth image {path}")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise EvaluationError(f"{path}: expected a single-channel uint16 PNG (value/256), got "
                                  f"{raw.dtype} with shape {raw.shape}")
        values = raw.astype(np.float32) / 256.0
    if values.ndim != 2:
        raise EvaluationError(f"{path}: ground truth must be one channel, got shape {values.shape}")
    values = values.astype(np.float32)
    values[~np.isfinite(values) | (values <= 0)] = np.nan
    return values


@dataclass(frozen=True)
class EvalSample:
    """One pair with ground truth: left/right (H,W,3) uint8 RGB, gt (H',W') float32, NaN = none."""

    name: str
    left: np.ndarray
    right: np.ndarray
    gt: np.ndarray
    gt_kind: str
    stamp_ns: int | None = None     # bag samples: the left image's stamp (their name is the frame index)


@dataclass(frozen=True)
class Camera:
    """What depth <-> disparity needs at the evaluated image size: fx px, baseline m, doffs px."""

    fx: float
    baseline: float
    doffs: float = 0.0


def disparity_to_depth(disparity: np.ndarray, camera: Camera) -> np.ndarray:
    """depth = fx * B / (d + doffs), NaN where the disparity is not positive or not finite."""
    with np.errstate(divide="ignore", invalid="ignore"):
        shifted = disparity + camera.doffs
        return np.where(np.isfinite(shifted) & (shifted > 0), camera.fx * camera.baseline / shifted, np.nan)


def ground_truth_depth(sample: EvalSample, camera: Camera | None) -> np.ndarray | None:
    """(H', W') metres of the sample's ground truth; None for disparity ground truth without a camera."""
    if sample.gt_kind == "depth":
        return sample.gt
    return disparity_to_depth(sample.gt, camera) if camera else None


def evaluate_prediction(
    sample: EvalSample, disparity: np.ndarray, camera: Camera | None, protocol: DepthProtocol
) -> tuple[dict[str, float], np.ndarray | None, np.ndarray | None]:
    """Metrics of one predicted (H,W) disparity px against ``sample.gt``.

    The prediction is resized to the ground truth's size first (values scaled by the width ratio).
    Returns (metrics, predicted depth or None, AbsRel map or None); depth metrics need ``camera``,
    disparity metrics need disparity ground truth or a camera to convert depth ground truth.
    """
    gh, gw = sample.gt.shape
    if disparity.shape != (gh, gw):
        scale = gw / disparity.shape[1]
        disparity = cv2.resize(disparity.astype(np.float32), (gw, gh), interpolation=cv2.INTER_LINEAR) * scale
    metrics: dict[str, float] = {}
    gt_depth = ground_truth_depth(sample, camera)
    if sample.gt_kind == "disparity":
        gt_disparity = sample.gt
    else:
        gt_disparity = None
        if camera:
            with np.errstate(divide="ignore", invalid="ignore"):
                gt_disparity = camera.fx * camera.baseline / gt_depth - camera.doffs
    if gt_disparity is not None:
        metrics.update(evaluate_disparity(gt_disparity, disparity))
    if gt_depth is None:
        return metrics, None, None
    pred_depth = disparity_to_depth(disparity, camera)
    metrics.update(evaluate_depth(gt_depth, pred_depth, protocol))
    mask = depth_valid_mask(gt_depth, protocol) & np.isfinite(pred_depth)
    clamped = np.clip(pred_depth, protocol.min_depth, protocol.max_depth)
    return metrics, pred_depth, abs_rel_map(gt_depth, clamped, mask)


MAX_ABS_REL_SHOWN = 0.3


def error_map_picture(left: np.ndarray, pred_depth: np.ndarray, abs_rel: np.ndarray,
                      gt_depth: np.ndarray | None = None, protocol: DepthProtocol | None = None,
                      title: str = "", max_abs_rel: float = MAX_ABS_REL_SHOWN) -> np.ndarray:
    """BGR uint8 figure in the style of the paper's Figure 1, width W of the ground truth:

    input | predicted depth (turbo on inverse depth, colour bar in metres; grey = no depth, hatched
    = the matcher's unsearched margin) | AbsRel map (jet,
    0 - max_abs_rel, colour bar) | legend. Each panel has a title strip. In the AbsRel panel black
    is "no ground truth", magenta "ground truth but no prediction", hatched "outside the protocol's
    crop" and the matcher's unsearched margin (the leading columns without any predicted depth,
    hatched as in the depth panel: docs/EVALUATION.md), `gt_depth` and `protocol` telling those
    apart (without them every NaN is black). Sparse ground truth (KITTI) is dilated so the error
    points are visible.
    """
    h, w = abs_rel.shape
    rgb = cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA)
    near, far = drawing.depth_limits(pred_depth)
    depth_picture, depth_entries = drawing.depth_panel(pred_depth, near, far, "no depth predicted")
    has_error = np.isfinite(abs_rel)
    error_picture = drawing.colourise_linear(abs_rel, 0.0, max_abs_rel, cv2.COLORMAP_JET)
    missing = np.zeros((h, w), bool)
    outside = np.zeros((h, w), bool)
    unsearched = np.zeros((h, w), bool)   # what the matcher cannot reach: not its error, hatched
    unsearched[:, :drawing.leading_empty_columns(pred_depth)] = True
    if gt_depth is not None and protocol is not None:
        missing = depth_valid_mask(gt_depth, protocol) & ~has_error & ~unsearched
        if protocol.garg_crop:
            outside = ~garg_crop_mask(h, w)
    error_picture[missing] = drawing.MISSING_BGR
    if (has_error | missing).mean() < 0.5:
        kernel = np.ones((3, 3), np.uint8)
        shown = (has_error | missing).astype(np.uint8)
        grown = cv2.dilate(error_picture, kernel)
        error_picture = np.where(cv2.dilate(shown, kernel)[..., None] > 0,
                                 np.where(shown[..., None] > 0, error_picture, grown), 0).astype(np.uint8)
    drawing.hatch(error_picture, (outside | unsearched) & ~(has_error | missing))
    ticks = [round(max_abs_rel * k / 3, 3) for k in range(4)]
    entries = [("no ground truth", drawing.NO_DATA_BGR), ("no prediction", drawing.MISSING_BGR)]
    if outside.any():
        entries.append((f"outside the {protocol.name} crop", "hatch"))
    entries += depth_entries
    prefix = f"{title}: " if title else ""
    return np.vstack([
        drawing.title_strip(w, f"{prefix}left input"),
        cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
        drawing.title_strip(w, f"{prefix}predicted depth"),
        depth_picture,
        drawing.depth_colour_bar(w, near, far),
        drawing.title_strip(w, f"{prefix}AbsRel |pred - gt| / gt, 0 - {max_abs_rel:g} (above: clipped)"),
        error_picture,
        drawing.linear_colour_bar(w, 0.0, max_abs_rel, cv2.COLORMAP_JET, ticks,
                                   f"AbsRel, linear scale 0 - {max_abs_rel:g} (blue = low)"),
        drawing.legend(w, entries),
    ])


def make_backend(name: str, weights: str | None = None, device: str = "cpu",
                 size: tuple[int, int] = (640, 192), precision: str = "auto",
                 sgbm: SgbmConfig | None = None) -> Any:
    """'sgbm' (settings ``sgbm``, default SgbmConfig()) or 'ccnext' (needs ``weights``; network input
    ``size`` = (W, H)) backend."""
    from ccnext_core.runtime.backend import BackendConfig
    from ccnext_core.runtime.backend import make_backend as build

    return build(BackendConfig(name=name, weights=weights or "", device=device, precision=precision,
                               input_width=size[0], input_height=size[1], sgbm=sgbm or SgbmConfig()))


def file_samples(lefts: Sequence[str], rights: Sequence[str], gts: Sequence[str],
                 gt_kind: str) -> Iterator[EvalSample]:
    """Samples from lists of image and ground-truth files (same lengths, same order), read lazily."""
    if not (len(lefts) == len(rights) == len(gts)):
        raise EvaluationError(f"need as many --left, --right and --gt files, got {len(lefts)}, "
                              f"{len(rights)}, {len(gts)}")
    for path in (*lefts, *rights, *gts):
        if not Path(path).is_file():
            raise EvaluationError(f"cannot read {path}: no such file")
    return (EvalSample(Path(left).stem, read_rgb(left), read_rgb(right), read_ground_truth(gt), gt_kind)
            for left, right, gt in zip(lefts, rights, gts, strict=True))


def _camera_info_topic(image_topic: str) -> str:
    return image_topic.rsplit("/", 1)[0] + "/camera_info"


def bag_samples(bag: str, left_topic: str | None = None, right_topic: str | None = None,
                gt_topic: str | None = None, approximate: bool = False,
                slop_s: float = 0.02) -> tuple[Iterator[EvalSample], Camera]:
    """Samples (read lazily) from a bag's stereo pairs with a ground-truth depth image (metres), and
    the rig's camera from the first pair's CameraInfo messages.

    Topics left as None are auto-detected (``bagio.detect_stereo_topics``); camera_info topics sit
    beside the image topics. Pairs without a depth image are skipped. Pairing: equal header stamps,
    or with ``approximate`` the nearest partner (and depth image) within ``slop_s`` seconds.
    """
    from ccnext_core.bags import io as bagio
    from ccnext_core.stereo.geometry import StereoCamera

    if (left_topic is None) != (right_topic is None):
        raise EvaluationError("--left-topic and --right-topic go together")
    rig = bagio.detect_stereo_topics(bag)
    if left_topic is not None:
        rig = bagio.StereoTopics(left_topic, right_topic, _camera_info_topic(left_topic),
                                 _camera_info_topic(right_topic), rig.depth)
    depth = gt_topic or rig.depth
    if depth is None:
        raise EvaluationError(f"{bag}: no ground-truth depth topic found; name one with --gt-topic")
    frames = (f for f in bagio.iter_stereo_frames(bag, rig.left_image, rig.right_image, rig.left_info,
                                                  rig.right_info, depth, approximate, slop_s)
              if f.depth is not None)
    first = next(frames, None)
    if first is None:
        how = (f"within {slop_s:g} s; try a larger --sync-slop" if approximate else
               "with exact stamp matching; for cameras stamped separately (e.g. kitti2mcap bags) try "
               "--approximate-sync (and --sync-slop S)")
        raise EvaluationError(f"{bag}: no synchronised stereo pair with a ground-truth depth image on "
                              f"{depth} {how}")
    stereo = StereoCamera.from_camera_infos(first.left_info, first.right_info)

    def samples() -> Iterator[EvalSample]:
        for index, f in enumerate(itertools.chain([first], frames)):
            yield EvalSample(f"frame_{index:04d}", f.left, f.right, f.depth, "depth", f.stamp_ns)

    return samples(), Camera(stereo.fx, stereo.baseline, stereo.doffs)


SUMMARY_KEYS = DISPARITY_METRICS + ("disparity_density",) + DEPTH_METRICS + ("density",)


def run_evaluation(samples: Iterator[EvalSample], backend: Any, camera: Camera | None,
                   protocol: DepthProtocol, out_dir: Path, pictures: bool = True) -> dict[str, Any]:
    """Evaluate every sample, write metrics.csv, summary.json and pictures; return the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for sample in samples:
        disparity = backend.compute(sample.left, sample.right)
        metrics, pred_depth, abs_rel = evaluate_prediction(sample, disparity, camera, protocol)
        rows.append({"image": sample.name, **metrics})
        if pictures and pred_depth is None and len(rows) == 1:
            print("note: no error pictures: they show depth error, and without a camera (--fx and --baseline,"
                  " or a bag's camera_info) disparities cannot be turned into depth", file=sys.stderr)
        if pictures and pred_depth is not None:
            title = sample.name if sample.stamp_ns is None else f"{sample.name} (stamp {sample.stamp_ns})"
            picture = error_map_picture(sample.left, pred_depth, abs_rel, ground_truth_depth(sample, camera),
                                        protocol, title)
            cv2.imwrite(str(out_dir / f"{sample.name}_error.png"), picture)
    if not rows:
        raise EvaluationError("no samples to evaluate")
    columns = ["image"] + [k for k in SUMMARY_KEYS if k in rows[0]]
    with open(out_dir / "metrics.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    summary: dict[str, Any] = {"backend": getattr(backend, "name", "?"), "protocol": protocol.name,
                               "images": len(rows), "mean": {}, "median": {}}
    for key in columns[1:]:
        values = np.array([r[key] for r in rows], dtype=np.float64)
        values = values[np.isfinite(values)]
        summary["mean"][key] = float(values.mean()) if values.size else None
        summary["median"][key] = float(np.median(values)) if values.size else None
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ccnext-eval", description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="ccnext", choices=("ccnext", "sgbm"))
    parser.add_argument("--weights", help="CCNeXt checkpoint (project file or authors' release dir)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--size", help="network input WxH, multiples of 32 (default: the params file's "
                        "input_width x input_height, else 640x192)")
    parser.add_argument("--params-file", help="depth_node ROS 2 params file: its sgbm settings and network "
                        "size apply (the --sgbm-* and --size options override them)")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "fp16"),
                        help="auto: fused bf16 where the CPU has native bf16, else fused fp32; fp16 on CUDA")
    parser.add_argument("--left", nargs="+", default=[], help="left image files")
    parser.add_argument("--right", nargs="+", default=[], help="right image files")
    parser.add_argument("--gt", nargs="+", default=[], help="ground truth (.png uint16/256, .pfm, .npy)")
    parser.add_argument("--gt-kind", default="disparity", choices=GT_KINDS)
    parser.add_argument("--bag", help="bag with stereo topics and a ground-truth depth topic")
    parser.add_argument("--left-topic")
    parser.add_argument("--right-topic")
    parser.add_argument("--gt-topic")
    add_bag_sync_arguments(parser)
    parser.add_argument("--sgbm-disparity-range", type=int, metavar="N",
                        help="sgbm: number of disparities searched, a multiple of 16 (default 64)")
    parser.add_argument("--sgbm-window", type=int, metavar="N",
                        help="sgbm: odd matching window width px (default 15)")
    parser.add_argument("--fx", type=float, help="focal length px at the image size")
    parser.add_argument("--baseline", type=float, help="baseline m")
    parser.add_argument("--doffs", type=float, default=0.0, help="cx_right - cx_left px")
    parser.add_argument("--protocol", default="kitti", choices=sorted(PROTOCOLS))
    parser.add_argument("--out", default="eval_out", help="output folder")
    parser.add_argument("--no-pictures", dest="pictures", action="store_false")
    parser.add_argument("--compare", nargs=2, metavar=("A_CSV", "B_CSV"),
                        help="Wilcoxon/Bonferroni comparison of two metrics.csv files instead")
    return parser


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise EvaluationError(f"--size must look like 640x192, got {text!r}") from err
    if width % 32 or height % 32 or width <= 0 or height <= 0:
        raise EvaluationError(f"--size sides must be positive multiples of 32, got {text}")
    return width, height


def _params_file_values(args: argparse.Namespace) -> dict[str, Any]:
    """The depth_node parameters the --params-file sets ({} without one)."""
    return read_params_file(args.params_file, "depth_node") if args.params_file else {}


def _network_size(args: argparse.Namespace, params: Mapping[str, Any]) -> tuple[int, int]:
    if args.size is not None:
        return _parse_size(args.size)
    size = params.get("input_width", 640), params.get("input_height", 192)
    if not all(type(side) is int for side in size):
        raise EvaluationError(
            f"{args.params_file}: input_width and input_height must be integers, got {size}")
    return _parse_size(f"{size[0]}x{size[1]}")


def _sgbm_config(args: argparse.Namespace, params: Mapping[str, Any] | None = None) -> SgbmConfig:
    """SgbmConfig of the params file's sgbm parameters, then the --sgbm-* options."""
    changes = {field: params[name] for name, field in SGBM_PARAMETER_NAMES.items() if name in (params or {})}
    options = {name: value for name, value in (("disparity_range", args.sgbm_disparity_range),
                                               ("correlation_window_size", args.sgbm_window))
               if value is not None}
    if options and args.backend != "sgbm":
        raise EvaluationError("--sgbm-disparity-range / --sgbm-window need --backend sgbm")
    changes.update(options)
    try:
        return SgbmConfig(**changes)
    except ValueError as err:
        option = {"disparity_range": "--sgbm-disparity-range", "correlation_window_size": "--sgbm-window"}
        text = str(err)
        for field_name, flag in option.items():
            text = text.replace(f"SgbmConfig.{field_name}", flag)
        if args.params_file:
            text = f"{text} (after reading {args.params_file})"
        raise EvaluationError(text) from err


def compare_labels(paths: Sequence[str | Path]) -> tuple[str, ...]:
    """Column labels of compared CSV files: the file stems, or where stems collide
    (``runs/a/metrics.csv`` vs ``runs/b/metrics.csv``) the paths below their common folder
    without the suffix (``a/metrics``, ``b/metrics``)."""
    stems = tuple(Path(p).stem for p in paths)
    if len(set(stems)) == len(stems):
        return stems
    resolved = [Path(p).resolve() for p in paths]
    common = Path(os.path.commonpath([p.parent for p in resolved]))
    labels = tuple(p.relative_to(common).with_suffix("").as_posix() for p in resolved)
    return labels if len(set(labels)) == len(labels) else tuple(str(p) for p in paths)


def _compare(paths: Sequence[str]) -> None:
    from .stats import compare, format_comparison, read_results

    a, b = (read_results(p) for p in paths)
    print(format_comparison(compare(a, b), *compare_labels(paths)))


@quiet_closed_pipe
def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.compare:
            _compare(args.compare)
            return 0
        params = _params_file_values(args)
        sgbm = _sgbm_config(args, params)
        size = _network_size(args, params)
        camera = None
        if args.fx is not None or args.baseline is not None:
            if args.fx is None or args.baseline is None or args.fx <= 0 or args.baseline <= 0:
                raise EvaluationError("--fx and --baseline go together and must be positive")
            camera = Camera(args.fx, args.baseline, args.doffs)
        if args.bag:
            if not args.sync_slop > 0:
                raise EvaluationError(f"--sync-slop must be > 0 seconds, got {args.sync_slop}")
            samples, bag_camera = bag_samples(args.bag, args.left_topic, args.right_topic, args.gt_topic,
                                              args.approximate_sync, args.sync_slop)
            camera = camera or bag_camera
        elif args.left:
            samples = file_samples(args.left, args.right, args.gt, args.gt_kind)
        else:
            raise EvaluationError("give --left/--right/--gt files or --bag")
        backend = make_backend(args.backend, args.weights, args.device, size,
                               args.precision, sgbm)
        summary = run_evaluation(samples, backend, camera, PROTOCOLS[args.protocol], Path(args.out),
                                 args.pictures)
    except (CCNeXtError, ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
