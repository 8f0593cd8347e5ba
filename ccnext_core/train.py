"""`ccnext-train`: self-supervised training of CCNeXt from rectified stereo pairs (paper Sec. 3.3-4.1).

The dual-decoder network predicts the disparity of both views; each view is warped into the other
and the auto-masked photometric error plus edge-aware smoothness (losses.py, Eq. 5) is minimised.
Defaults follow the paper and the reference: Adam 1e-4, x0.1 after 15 of 30 epochs, batch 8,
1280x384 (KITTI) or 640x288 (DrivingStereo), window fraction 0.26, colour jitter and flips
(augment.py). Each epoch writes ``epoch_NNN.pt`` (project format, dual decoder: ``load_model`` reads
it and prunes to the single decoder) and ``epoch_NNN.optim.pt`` (optimiser, scheduler, progress);
``--resume epoch_NNN.pt`` continues from there. The end of training exports ``model_single.pt``,
the single-view checkpoint the node loads. ``train_log.jsonl`` records every logged step and each
epoch's validation.

ImageNet initialisation: ``--backbone-weights FILE`` takes a local timm ``convnext_pico`` state
dict (for example saved once with ``timm.create_model("convnext_pico", pretrained=True)
.state_dict()`` on a machine that has timm); the CCNeXt stem is new and stays random. Nothing is
ever downloaded.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import torch
from torch.utils.data import DataLoader, Dataset

from ccnext_core.augment import AugmentConfig, augment_pair
from ccnext_core.errors import CCNeXtError
from ccnext_core.losses import SMOOTHNESS_WEIGHT, StereoLoss, stereo_loss
from ccnext_core.sync import add_bag_sync_arguments
from ccnext_core.warping import warp_direction

PRESETS = {"kitti": (1280, 384), "drivingstereo": (640, 288)}


class TrainingError(CCNeXtError, ValueError):
    """A training run is misconfigured (a user mistake)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs besides its data; defaults are the paper's KITTI recipe."""

    width: int = 1280
    height: int = 384
    batch_size: int = 8
    epochs: int = 30
    learning_rate: float = 1e-4
    lr_step_epochs: int = 15
    lr_gamma: float = 0.1
    window_fraction: float = 0.26
    smoothness_weight: float = SMOOTHNESS_WEIGHT
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    augmentation: bool = True
    seed: int = 0
    device: str = "cpu"
    bf16: bool = False
    num_workers: int = 0
    max_steps_per_epoch: int = 0      # 0: the whole dataset every epoch
    log_every: int = 10
    progress: bool = True

    def __post_init__(self) -> None:
        if self.width % 32 or self.height % 32 or min(self.width, self.height) < 64:
            raise TrainingError(f"training size must be multiples of 32 and at least 64, got "
                                f"{self.width}x{self.height}")
        for name in ("batch_size", "epochs", "lr_step_epochs"):
            if getattr(self, name) < 1:
                raise TrainingError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise TrainingError(f"learning rate must be > 0, got {self.learning_rate}")
        if self.device not in ("cpu", "cuda"):
            raise TrainingError(f"device must be cpu or cuda, got {self.device!r}")


def build_model(config: TrainConfig, backbone_weights: str | Path | None = None) -> torch.nn.Module:
    """A dual-decoder CCNeXt for training, optionally with an ImageNet backbone (timm layout file)."""
    from ccnext_core.checkpoint import load_backbone_weights
    from ccnext_core.config import CCNeXtConfig
    from ccnext_core.network import CCNeXt

    model = CCNeXt(CCNeXtConfig(decoder="dual", window_fraction=config.window_fraction))
    if backbone_weights:
        load_backbone_weights(model, backbone_weights)
    return model


def step_generator(seed: int, step: int) -> torch.Generator:
    """A CPU generator for one optimisation step: augmentation and tie-break noise are reproducible
    per step, so a resumed run draws what the uninterrupted one would have."""
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


def prepare_batch(batch: dict[str, torch.Tensor], config: TrainConfig,
                  generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Augment each pair (one jitter draw per pair, flips) -> first, second (B,3,H,W), direction (B,)."""
    firsts, seconds, flips = [], [], []
    for first, second in zip(batch["first"], batch["second"], strict=True):
        if config.augmentation:
            pair = augment_pair(first, second, config.augment, generator)
            first, second, flipped = pair.first, pair.second, pair.flipped
        else:
            flipped = False
        firsts.append(first)
        seconds.append(second)
        flips.append(flipped)
    direction = warp_direction(batch["first_is_left"], torch.tensor(flips))
    return torch.stack(firsts), torch.stack(seconds), direction


def _autocast(config: TrainConfig) -> contextlib.AbstractContextManager:
    if not config.bf16:
        return contextlib.nullcontext()
    return torch.autocast(device_type=config.device, dtype=torch.bfloat16)


def compute_loss(model: torch.nn.Module, first: torch.Tensor, second: torch.Tensor, direction: torch.Tensor,
                 config: TrainConfig, generator: torch.Generator | None = None,
                 tie_break_std: float | None = None) -> StereoLoss:
    """Forward the dual model (bf16 autocast if configured) and evaluate Eq. 5 in float32."""
    device = torch.device(config.device)
    first, second, direction = first.to(device), second.to(device), direction.to(device)
    with _autocast(config):
        outputs = model(first, second)
    sigmas_first = {s: v.float() for s, v in outputs["left"].items()}
    sigmas_second = {s: v.float() for s, v in outputs["right"].items()}
    kwargs = {} if tie_break_std is None else {"tie_break_std": tie_break_std}
    return stereo_loss(sigmas_first, sigmas_second, first, second, direction, model.convention,
                       config.smoothness_weight, generator=generator, **kwargs)


def first_view_disparity(model: torch.nn.Module, first: torch.Tensor, second: torch.Tensor,
                         config: TrainConfig) -> torch.Tensor:
    """(B,1,H,W) disparity px of the first view at full resolution from the dual model's scale 0."""
    from ccnext_core.convention import sigmoid_to_disparity

    with _autocast(config):
        outputs = model(first, second)
    return sigmoid_to_disparity(outputs["left"][0].float(), first.shape[-1], model.convention)


@torch.no_grad()
def validate(model: torch.nn.Module, loader: DataLoader, config: TrainConfig) -> dict[str, float]:
    """Mean loss (no augmentation, no tie-break noise) and, where there is ground truth, the EPE
    (px) of the first view's scale-0 disparity."""
    was_training = model.training
    model.eval()
    device = torch.device(config.device)
    losses, photometric, errors, pixels = [], [], 0.0, 0
    for batch in loader:
        first, second = batch["first"].to(device), batch["second"].to(device)
        direction = warp_direction(batch["first_is_left"], False)
        loss = compute_loss(model, first, second, direction, config, tie_break_std=0.0)
        losses.append(float(loss.total))
        photometric.append(float(loss.photometric))
        if "gt_disparity" in batch:
            gt = batch["gt_disparity"].to(device)
            valid = torch.isfinite(gt)
            if valid.any():
                disparity = first_view_disparity(model, first, second, config)
                errors += float((disparity - gt).abs()[valid].sum())
                pixels += int(valid.sum())
    model.train(was_training)
    result = {"val_loss": sum(losses) / len(losses), "val_photometric": sum(photometric) / len(photometric)}
    if pixels:
        result["val_epe"] = errors / pixels
    return result


class Progress:
    """A one-line text progress bar on a terminal stream (no dependency); silent when disabled."""

    def __init__(self, total: int, label: str, stream: TextIO = sys.stderr, enabled: bool = True) -> None:
        self.total, self.label, self.stream, self.enabled = total, label, stream, enabled
        self.start = time.perf_counter()

    def update(self, done: int, text: str) -> None:
        if not self.enabled:
            return
        width = 24
        filled = int(width * done / max(self.total, 1))
        rate = done / max(time.perf_counter() - self.start, 1e-9)
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} "
                          f"{rate:.2f} it/s {text}")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _optimizer(model: torch.nn.Module, config: TrainConfig) -> tuple[torch.optim.Optimizer, Any]:
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=config.lr_step_epochs,
                                                gamma=config.lr_gamma)
    return optimizer, scheduler


def optimizer_state_path(checkpoint: Path) -> Path:
    """``epoch_NNN.pt`` -> ``epoch_NNN.optim.pt`` beside it."""
    return checkpoint.with_suffix(".optim.pt")


def save_checkpoint(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, path: Path,
                    epoch: int, step: int, config: TrainConfig) -> None:
    """Model in the project format (``load_model`` reads it) + optimiser/scheduler/progress beside it."""
    from ccnext_core.checkpoint import save_model

    save_model(model, path, source="ccnext-train", epoch=epoch, step=step,
               train_config=json.loads(json.dumps(dataclasses.asdict(config))))
    torch.save({"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "epoch": epoch,
                "step": step, "torch_rng": torch.get_rng_state()}, optimizer_state_path(path))


def resume_checkpoint(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                      scheduler: Any, device: str) -> tuple[int, int]:
    """Load a checkpoint written by :func:`save_checkpoint`; returns (epochs done, steps done)."""
    state_file = optimizer_state_path(path)
    if not state_file.is_file():
        raise TrainingError(f"cannot resume from {path}: {state_file.name} (optimiser state) is missing")
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
        if payload.get("config", {}).get("decoder") != "dual":
            raise TrainingError(f"cannot resume from {path}: not a dual-decoder training checkpoint")
        model.load_state_dict(payload["state_dict"])
        state = torch.load(state_file, map_location=device, weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        return int(state["epoch"]), int(state["step"])
    except TrainingError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, AttributeError) as err:
        raise TrainingError(f"cannot resume from {path}: {err}") from err


def _batches(loader: DataLoader, limit: int) -> Iterator[dict[str, torch.Tensor]]:
    for index, batch in enumerate(loader):
        if limit and index >= limit:
            return
        yield batch


def train(config: TrainConfig, train_set: Dataset, out_dir: str | Path, val_set: Dataset | None = None,
          resume: str | Path | None = None, backbone_weights: str | Path | None = None,
          model: torch.nn.Module | None = None) -> Path:
    """The training loop. Returns the exported single-view checkpoint ``out_dir/model_single.pt``."""
    from ccnext_core.checkpoint import save_model
    from ccnext_core.network import to_single_view

    if config.device == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda was requested but torch sees no CUDA device")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    model = (model or build_model(config, backbone_weights)).to(config.device).train()
    optimizer, scheduler = _optimizer(model, config)
    start_epoch, step = 0, 0
    if resume:
        start_epoch, step = resume_checkpoint(Path(resume), model, optimizer, scheduler, config.device)
    val_loader = DataLoader(val_set, batch_size=config.batch_size, shuffle=False) if val_set else None
    with open(out_dir / "train_log.jsonl", "a") as log:
        for epoch in range(start_epoch, config.epochs):
            order = torch.Generator().manual_seed(config.seed * 7919 + epoch)
            loader = DataLoader(train_set, batch_size=config.batch_size, shuffle=True, generator=order,
                                num_workers=config.num_workers, drop_last=len(train_set) > config.batch_size)
            total = min(len(loader), config.max_steps_per_epoch or len(loader))
            progress = Progress(total, f"epoch {epoch + 1}/{config.epochs}", enabled=config.progress)
            started = time.perf_counter()
            pairs = 0
            for index, batch in enumerate(_batches(loader, config.max_steps_per_epoch)):
                generator = step_generator(config.seed, step)
                first, second, direction = prepare_batch(batch, config, generator)
                loss = compute_loss(model, first, second, direction, config, generator)
                optimizer.zero_grad(set_to_none=True)
                loss.total.backward()
                optimizer.step()
                step += 1
                pairs += first.shape[0]
                record = {"epoch": epoch + 1, "step": step, "loss": loss.total.item(),
                          "photometric": loss.photometric.item(), "smoothness": loss.smoothness.item(),
                          "lr": optimizer.param_groups[0]["lr"]}
                if step % config.log_every == 0 or index + 1 == total:
                    record["pairs_per_s"] = pairs / (time.perf_counter() - started)
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                progress.update(index + 1, f"loss {record['loss']:.4f}")
            progress.close()
            scheduler.step()
            elapsed = time.perf_counter() - started
            summary = {"epoch": epoch + 1, "step": step, "pairs_per_s": pairs / elapsed}
            if val_loader is not None:
                summary.update(validate(model, val_loader, config))
            log.write(json.dumps(summary) + "\n")
            log.flush()
            save_checkpoint(model, optimizer, scheduler, out_dir / f"epoch_{epoch + 1:03d}.pt", epoch + 1,
                            step, config)
    single = out_dir / "model_single.pt"
    save_model(to_single_view(model).cpu(), single, source="ccnext-train", epoch=config.epochs, step=step)
    return single


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ccnext-train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True, choices=("kitti", "drivingstereo", "folder", "bag"))
    parser.add_argument("--data", nargs="+", required=True,
                        help="kitti/drivingstereo: dataset root; folder: LEFT_DIR RIGHT_DIR; bag: bag(s)")
    parser.add_argument("--split", help="kitti: Eigen split file of training pairs")
    parser.add_argument("--val-split", help="kitti: split file of validation pairs")
    parser.add_argument("--val-bag", nargs="+", help="bag(s) for validation (EPE where they carry depth)")
    parser.add_argument("--calib", help="folder: calibration (JSON/YAML fx + baseline, or KITTI cam_to_cam)")
    parser.add_argument("--left-topic")
    parser.add_argument("--right-topic")
    add_bag_sync_arguments(parser)
    parser.add_argument("--out", required=True, help="output folder for checkpoints and the log")
    parser.add_argument("--size", help="training WxH (default: 1280x384, DrivingStereo 640x288)")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--lr-step", type=int, default=15, help="epochs between x0.1 learning-rate steps")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--window-fraction", type=float, default=0.26)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the network")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--max-steps-per-epoch", type=int, default=0)
    parser.add_argument("--no-augment", dest="augmentation", action="store_false")
    parser.add_argument("--resume", help="epoch_NNN.pt of an earlier run in --out")
    parser.add_argument("--backbone-weights", help="local timm convnext_pico state dict (ImageNet init)")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    return parser


def _size(args: argparse.Namespace) -> tuple[int, int]:
    if args.size is None:
        return PRESETS["drivingstereo" if args.dataset == "drivingstereo" else "kitti"]
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError as err:
        raise TrainingError(f"--size must look like 640x192, got {args.size!r}") from err
    return width, height


def build_datasets(args: argparse.Namespace, width: int, height: int) -> tuple[Dataset, Dataset | None]:
    """The training and (optional) validation datasets named on the command line."""
    from ccnext_core import datasets

    val = None
    if not args.sync_slop > 0:
        raise TrainingError(f"--sync-slop must be > 0 seconds, got {args.sync_slop}")
    sync = {"approximate": args.approximate_sync, "slop_s": args.sync_slop}
    if args.dataset == "kitti":
        if not args.split:
            raise TrainingError("--dataset kitti needs --split (an Eigen split file)")
        records = datasets.kitti_raw_records(args.data[0], args.split)
        if args.val_split:
            val_records = datasets.kitti_raw_records(args.data[0], args.val_split)
            val = datasets.StereoPairs(val_records, height, width)
    elif args.dataset == "drivingstereo":
        records = datasets.drivingstereo_records(args.data[0])
    elif args.dataset == "folder":
        if len(args.data) != 2:
            raise TrainingError("--dataset folder needs --data LEFT_DIR RIGHT_DIR")
        records = datasets.folder_records(args.data[0], args.data[1], args.calib)
    else:
        records = datasets.bag_records(args.data, args.left_topic, args.right_topic, height=height,
                                       width=width, **sync)
    if args.val_bag:
        val_records = datasets.bag_records(args.val_bag, args.left_topic, args.right_topic, height=height,
                                           width=width, **sync)
        val = datasets.StereoPairs(val_records, height, width, with_ground_truth=True)
    return datasets.StereoPairs(records, height, width), val


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        width, height = _size(args)
        config = TrainConfig(width=width, height=height, batch_size=args.batch_size, epochs=args.epochs,
                             learning_rate=args.lr, lr_step_epochs=args.lr_step,
                             window_fraction=args.window_fraction, augmentation=args.augmentation,
                             seed=args.seed, device=args.device, bf16=args.bf16, num_workers=args.workers,
                             max_steps_per_epoch=args.max_steps_per_epoch, progress=args.progress)
        train_set, val_set = build_datasets(args, width, height)
        single = train(config, train_set, args.out, val_set, args.resume, args.backbone_weights)
    except (CCNeXtError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; resume with --resume on the last epoch_NNN.pt", file=sys.stderr)
        return 130
    print(f"single-view checkpoint for the node: {single}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

