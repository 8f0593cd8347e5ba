"""The first-weights recipe (`scripts/gpu_train.sh`): synthetic pretraining on one GPU in minutes, then an
honest evaluation on real pairs with ground truth against SGBM.

1. Train the dual CCNeXt at 640x192 on FlyingThings3D-like pairs rendered on the fly by the
   machine's CPUs (``synth_scenes``; textures cropped from the shared KITTI odometry and OAK-D photos,
   never from the evaluation pairs), autocast bf16 (fp16 + GradScaler where the GPU lacks bf16), with
   the paper's self-supervised loss plus the project's supervised disparity term
   (``--supervised-weight``, default 1), until a wall-clock budget is spent.
2. Evaluate the exported single-view checkpoint and SGBM on KITTI 2015 training pair 000005 (sparse
   disparity ground truth, calibration from ``Calib.txt``) and the FlyingThings3D pairs (dense
   disparity; virtual baseline, so disparity metrics only) of the shared data folder.
3. Write under ``--out`` only what a device run can hand back (at most 8 files of <= 16 MiB):
   ``eval_summary.json``, ``train_log.jsonl``, ``train_curves.png`` and the fp16 single-view
   checkpoint (provenance: how it was trained, and the evaluation) in parts of at most 15 MiB,
   ``model_single_fp16.pt.00``, ``.01``, ... (``cat model_single_fp16.pt.* > model_single_fp16.pt``).
   Everything else (fp32 checkpoints, the last training checkpoint, ccnext-eval's per-set folders
   and pictures) goes to ``--work`` (default: a folder in the temporary directory).

``--smoke`` runs the same steps on the CPU at 64x64 for one step: it checks the plumbing, and its
weights are marked as untrained in their provenance.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ccnext_core.errors import CCNeXtError

SHARED_CANDIDATES = ("shared", "../shared", "/work/shared")
# Photos for synthetic textures: never the evaluation pairs (KITTI 2015, FlyingThings3D).
TEXTURE_FOLDERS = ("kitti_odometry_07/image_2", "kitti_odometry_07/image_3", "oakd")
COMPARED = ("epe", "d1", "abs_rel")


class RecipeError(CCNeXtError, ValueError):
    """The recipe cannot run as asked (a user mistake or a missing input)."""


def find_shared(explicit: str | None) -> Path | None:
    """The shared data folder: ``--shared`` (must exist), else the first of ``SHARED_CANDIDATES``."""
    if explicit:
        path = Path(explicit)
        if not (path / "data").is_dir():
            raise RecipeError(f"--shared {explicit}: no data/ folder there")
        return path
    return next((Path(c) for c in SHARED_CANDIDATES if (Path(c) / "data").is_dir()), None)


def kitti_camera(calib: Path, image: Path) -> tuple[float, float]:
    """(fx px, baseline m) of a KITTI stereo ``Calib.txt`` (P_rect_02 / P_rect_03) for ``image``'s size."""
    from ccnext_core.stereo.calibration import read_kitti_cam_to_cam
    from ccnext_core.stereo.geometry import StereoCamera
    from ccnext_core.stereo.images import read_rgb

    height, width = read_rgb(image).shape[:2]
    stereo = StereoCamera.from_camera_infos(*read_kitti_cam_to_cam(calib, width=width, height=height))
    return stereo.fx, stereo.baseline


def eval_sets(shared: Path) -> dict[str, dict[str, Any]]:
    """The real pairs with ground truth in ``shared/data`` that exist: name -> files and camera."""
    from ccnext_core.evaluation.evaluate import Camera

    data = shared / "data"
    sets: dict[str, dict[str, Any]] = {}
    kitti = data / "kitti_stereo2015_000005"
    if (kitti / "gt_disparity.png").is_file():
        fx, baseline = kitti_camera(kitti / "Calib.txt", kitti / "stereo_left.png")
        sets["kitti2015_000005"] = {"left": [kitti / "stereo_left.png"],
                                    "right": [kitti / "stereo_right.png"],
                                    "gt": [kitti / "gt_disparity.png"], "camera": Camera(fx, baseline)}
    things = sorted((data / "flyingthings3d").glob("*_disp_left.pfm"))
    if things:
        stems = [p.name.removesuffix("_disp_left.pfm") for p in things]
        folder = data / "flyingthings3d"
        sets["flyingthings3d"] = {"left": [folder / f"{s}_left.png" for s in stems],
                                  "right": [folder / f"{s}_right.png" for s in stems], "gt": things,
                                  "camera": None}
    return sets


def evaluate_against_sgbm(weights: Path, shared: Path | None, out: Path, size: tuple[int, int],
                          device: str, pictures: bool = True) -> dict[str, Any]:
    """ccnext-eval's evaluation of ``weights`` and of SGBM on every shared set; the combined summary."""
    from ccnext_core.evaluation.evaluate import file_samples, make_backend, run_evaluation
    from ccnext_core.evaluation.metrics import PROTOCOLS

    if shared is None:
        return {"skipped": "no shared data folder (give --shared DIR)"}
    summary: dict[str, Any] = {"shared": str(shared), "sets": {}}
    backends = {"ccnext": make_backend("ccnext", str(weights), device, size), "sgbm": make_backend("sgbm")}
    for name, files in eval_sets(shared).items():
        results = {}
        for label, backend in backends.items():
            samples = file_samples([str(p) for p in files["left"]], [str(p) for p in files["right"]],
                                   [str(p) for p in files["gt"]], "disparity")
            result = run_evaluation(samples, backend, files["camera"], PROTOCOLS["kitti"],
                                    out / name / label, pictures)
            results[label] = {k: v for k, v in result["mean"].items() if v is not None}
        better = {k: results["ccnext"][k] < results["sgbm"][k] for k in COMPARED
                  if k in results["ccnext"] and k in results["sgbm"]}
        summary["sets"][name] = {"pairs": len(files["gt"]), "mean": results, "ccnext_better": better}
    summary["ccnext_beats_sgbm_everywhere"] = bool(summary["sets"]) and all(
        all(s["ccnext_better"].values()) for s in summary["sets"].values())
    return summary


def format_summary(summary: dict[str, Any]) -> str:
    if "skipped" in summary:
        return f"evaluation skipped: {summary['skipped']}"
    lines = [f"{'set':<18} {'backend':<8} " + " ".join(f"{k:>8}" for k in COMPARED)]
    for name, result in summary["sets"].items():
        for backend, values in result["mean"].items():
            cells = " ".join(f"{values[k]:8.3f}" if k in values else f"{'-':>8}" for k in COMPARED)
            lines.append(f"{name:<18} {backend:<8} {cells}")
    verdict = summary["ccnext_beats_sgbm_everywhere"]
    lines.append(f"CCNeXt better than SGBM on every set and metric: {verdict}")
    return "\n".join(lines)


def _keep_last_checkpoint(folder: Path) -> None:
    """Delete all but the last ``epoch_NNN.pt`` / ``.optim.pt`` (each dual checkpoint set is ~90 MB)."""
    checkpoints = sorted(folder.glob("epoch_[0-9][0-9][0-9].pt"))
    for checkpoint in checkpoints[:-1]:
        checkpoint.unlink()
        checkpoint.with_suffix(".optim.pt").unlink(missing_ok=True)


PART_BYTES = 15 * 2**20


def _half_copy(weights: Path, target: Path, **entries: Any) -> None:
    """``weights`` with float tensors in fp16 (``load_model`` casts back) and ``entries`` added to
    the provenance."""
    payload = torch.load(weights, map_location="cpu", weights_only=True)
    state = payload["state_dict"]
    payload["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    payload["provenance"] = {**payload.get("provenance", {}), **json.loads(json.dumps(entries)),
                             "stored_as": "fp16"}
    torch.save(payload, target)


def split_file(path: Path, folder: Path, part_bytes: int) -> list[Path]:
    """Copy ``path`` into ``folder`` as ``<name>.00``, ``.01``, ... of at most ``part_bytes`` each."""
    data = path.read_bytes()
    parts = []
    for number, start in enumerate(range(0, len(data), part_bytes)):
        part = folder / f"{path.name}.{number:02d}"
        part.write_bytes(data[start:start + part_bytes])
        parts.append(part)
    return parts


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gpu_train.sh", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output folder (the GPU box's $OUT)")
    parser.add_argument("--work", help="folder for checkpoints and eval pictures (default: in the temp dir)")
    parser.add_argument("--shared", help="the shared folder (holding data/); default: shared, ../shared, "
                                         "/work/shared")
    parser.add_argument("--smoke", action="store_true", help="CPU, 64x64, one step: plumbing only")
    parser.add_argument("--train-seconds", type=float, default=330.0,
                        help="wall-clock training budget (default 330 s: the whole recipe fits 10 min)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--supervised-weight", type=float, default=1.0)
    parser.add_argument("--workers", type=int, help="rendering DataLoader workers (default: CPUs - 1, <= 12)")
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from ccnext_core.scenes import flyingthings as synth_scenes

    from .train import TrainConfig, train

    args = _parser().parse_args(argv)
    started = time.perf_counter()
    try:
        out = Path(args.out)
        work = Path(args.work) if args.work else Path(tempfile.gettempdir()) / "ccnext_first_weights"
        shared = find_shared(args.shared)
        cuda = torch.cuda.is_available() and not args.smoke
        if not (cuda or args.smoke):
            raise RecipeError("no CUDA device: the full recipe needs a GPU (--smoke checks the plumbing)")
        width, height = (64, 64) if args.smoke else (640, 192)
        workers = 0 if args.smoke else (args.workers or max(1, min((os.cpu_count() or 2) - 1, 12)))
        config = TrainConfig(width=width, height=height, batch_size=1 if args.smoke else args.batch_size,
                             epochs=1 if args.smoke else 1000, lr_step_epochs=1000, learning_rate=args.lr,
                             supervised_weight=args.supervised_weight, seed=args.seed,
                             device="cuda" if cuda else "cpu", precision="auto", num_workers=workers,
                             max_steps_per_epoch=1 if args.smoke else 0,
                             profile_steps=1 if args.smoke else 20,
                             time_limit_s=0.0 if args.smoke else args.train_seconds, log_every=20,
                             progress=False, pictures=True)
        folders = [shared / "data" / f for f in TEXTURE_FOLDERS] if shared else []
        textures = synth_scenes.TextureSource([f for f in folders if f.is_dir()])
        synth = synth_scenes.SynthConfig(width=width, height=height)
        pairs = 2 if args.smoke else 4000      # per epoch: a validation point and checkpoint each
        train_set = synth_scenes.SyntheticPairs(synth, pairs, seed=args.seed, textures=textures)
        val_set = synth_scenes.SyntheticPairs(synth, 1 if args.smoke else 16, seed=args.seed + 1_000_000,
                                              textures=textures)
        device_name = torch.cuda.get_device_name(0) if cuda else "cpu"
        provenance = {
            "recipe": "scripts/gpu_train.sh" + (" --smoke" if args.smoke else ""),
            "trained": "NOT TRAINED: smoke test of the recipe, one step at 64x64" if args.smoke else
                       f"synthetic pretraining only, {args.train_seconds:g} s on {device_name}",
            "data": f"ccnext_core.scenes.flyingthings on the fly, seed {args.seed}, "
                    f"{len(textures.paths)} photos for textures",
            "loss": f"paper self-supervised Eq. 5 + {args.supervised_weight:g} x supervised disparity L1",
            "device": device_name, "torch": str(torch.__version__),
        }
        single = train(config, train_set, work / "train", val_set, provenance=provenance)
        _keep_last_checkpoint(work / "train")
        trained_s = time.perf_counter() - started
        eval_size = (width, height)
        summary = evaluate_against_sgbm(single, shared, work / "eval", eval_size, config.device,
                                        pictures=not args.smoke)
        summary.update({"weights": "model_single_fp16.pt.* (join with cat)", "smoke": args.smoke,
                        "train_wall_s": trained_s, "total_wall_s": time.perf_counter() - started})
        log = [json.loads(line) for line in (work / "train" / "train_log.jsonl").read_text().splitlines()]
        profile = [r for r in log if r.get("event") == "profile"]
        epochs = [r for r in log if r.get("event") == "epoch"]
        if profile:
            summary["step_s"] = profile[-1]["total_s"]
            summary["profile"] = profile[-1]
        if epochs:
            summary["pairs_per_s"] = epochs[-1]["pairs_per_s"]
            summary["steps"] = epochs[-1]["step"]
        if "step_s" in summary and not args.smoke:
            # The paper's recipe: 30 epochs of the KITTI Eigen training split (22 600 pairs, paper
            # Sec. 4) at 1280x384, batch 8; assumes the step time grows with the pixel count (4x).
            steps = 30 * 22_600 / config.batch_size
            summary["paper_recipe_estimate_h_4x_pixels"] = steps * summary["step_s"] * 4 / 3600
        out.mkdir(parents=True, exist_ok=True)
        final = work / "model_single_fp16.pt"
        _half_copy(single, final, eval=summary.get("sets", summary.get("skipped")))
        parts = split_file(final, out, PART_BYTES)
        summary["weights_parts"] = [p.name for p in parts]
        for name in ("train_log.jsonl", "train_curves.png"):
            shutil.copyfile(work / "train" / name, out / name)
        (out / "eval_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    except (CCNeXtError, ValueError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    print(f"recipe done in {summary['total_wall_s']:.0f} s; weights {final} (in {len(parts)} parts under "
          f"{out}); summary {out / 'eval_summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
