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
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from ccnext_core.cli import quiet_closed_pipe
from ccnext_core.errors import CCNeXtError
from ccnext_core.stereo.sync import add_bag_sync_arguments

from . import distributed
from .augment import AugmentConfig, augment_pair
from .distributed import DistributedContext, context_from_environment
from .losses import SMOOTHNESS_WEIGHT, Generators, StereoLoss, stereo_loss, supervised_disparity_loss
from .warping import warp_direction

PRESETS = {"kitti": (1280, 384), "drivingstereo": (640, 288)}


class TrainingError(CCNeXtError, ValueError):
    """A training run is misconfigured (a user mistake)."""


PRECISIONS = ("fp32", "bf16", "fp16", "auto")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs besides its data; defaults are the paper's KITTI recipe.

    ``batch_size`` is the *global* batch: under torchrun each of the N processes takes
    ``batch_size / N`` pairs per step (it must divide), gradients are averaged and BatchNorm statistics
    synchronised, so N processes train what one process would on the same batch.
    ``precision``: fp32, bf16 / fp16 autocast (fp16 with a GradScaler), or auto (CUDA: bf16 where the
    GPU supports it, else fp16; CPU: fp32). ``channels_last``: None = on for CUDA.
    ``supervised_weight``: weight of the project's supervised disparity term (0 = the paper's purely
    self-supervised loss; only datasets with ground truth, e.g. synthetic, can use it).
    ``profile_steps``: time the first N steps split into data / forward / backward / optimizer.
    """

    width: int = 1280
    height: int = 384
    batch_size: int = 8
    epochs: int = 30
    learning_rate: float = 1e-4
    lr_step_epochs: int = 15
    lr_gamma: float = 0.1
    window_fraction: float = 0.26
    smoothness_weight: float = SMOOTHNESS_WEIGHT
    supervised_weight: float = 0.0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    augmentation: bool = True
    seed: int = 0
    device: str = "cpu"
    precision: str = "fp32"
    channels_last: bool | None = None
    num_workers: int = 0
    max_steps_per_epoch: int = 0      # 0: the whole dataset every epoch
    log_every: int = 10
    profile_steps: int = 0
    time_limit_s: float = 0.0         # > 0: stop after the step that passes it (checkpoint + export)
    progress: bool = True
    pictures: bool = True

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
        if self.precision not in PRECISIONS:
            raise TrainingError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.supervised_weight < 0 or self.profile_steps < 0:
            raise TrainingError("--supervised-weight and --profile-steps must be >= 0")

    def per_process_batch(self, world_size: int) -> int:
        """The share of the global batch each of ``world_size`` processes takes."""
        if self.batch_size % world_size:
            raise TrainingError(f"--batch-size {self.batch_size} (the global batch) must be divisible by "
                                f"the number of processes ({world_size})")
        return self.batch_size // world_size


def autocast_dtype(config: TrainConfig) -> torch.dtype | None:
    """The autocast dtype of ``config.precision`` on its device; None = float32."""
    if config.precision == "auto":
        if not config.device.startswith("cuda"):
            return None
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[config.precision]


def uses_channels_last(config: TrainConfig) -> bool:
    return config.device.startswith("cuda") if config.channels_last is None else config.channels_last


def build_model(config: TrainConfig, backbone_weights: str | Path | None = None) -> torch.nn.Module:
    """A dual-decoder CCNeXt for training, optionally with an ImageNet backbone (timm layout file)."""
    from ccnext_core.model.checkpoint import load_backbone_weights
    from ccnext_core.model.config import CCNeXtConfig
    from ccnext_core.model.network import CCNeXt

    model = CCNeXt(CCNeXtConfig(decoder="dual", window_fraction=config.window_fraction))
    if backbone_weights:
        load_backbone_weights(model, backbone_weights)
    return model


def step_generator(seed: int, step: int) -> torch.Generator:
    """A CPU generator for one optimisation step (for callers that draw per batch, not per sample)."""
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


@dataclass(frozen=True)
class TrainBatch:
    """Augmented network inputs (B,3,H,W), the first view's warp direction (B,), ground-truth
    disparity px (B,1,H,W, NaN = none) of the first and second view, or None."""

    first: torch.Tensor
    second: torch.Tensor
    direction: torch.Tensor
    gt_first: torch.Tensor | None = None
    gt_second: torch.Tensor | None = None


def prepare_batch(batch: dict[str, torch.Tensor], config: TrainConfig,
                  generators: Sequence[torch.Generator | None]) -> TrainBatch:
    """Augment each pair with its own generator (one jitter draw per pair, flips; a flip mirrors the
    ground truth too)."""
    firsts, seconds, flips = [], [], []
    for first, second, generator in zip(batch["first"], batch["second"], generators, strict=True):
        if config.augmentation:
            pair = augment_pair(first, second, config.augment, generator)
            first, second, flipped = pair.first, pair.second, pair.flipped
        else:
            flipped = False
        firsts.append(first)
        seconds.append(second)
        flips.append(flipped)
    flipped = torch.tensor(flips)
    direction = warp_direction(batch["first_is_left"], flipped)

    def mirrored(key: str) -> torch.Tensor | None:
        if key not in batch:
            return None
        gt = batch[key]
        return torch.where(flipped[:, None, None, None], gt.flip(-1), gt)

    return TrainBatch(torch.stack(firsts), torch.stack(seconds), direction, mirrored("gt_disparity"),
                      mirrored("gt_disparity_second"))


def _autocast(config: TrainConfig) -> contextlib.AbstractContextManager:
    dtype = autocast_dtype(config)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type="cuda" if config.device.startswith("cuda") else "cpu", dtype=dtype)


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The CCNeXt inside a DistributedDataParallel wrapper (or the model itself)."""
    return getattr(model, "module", model)


def compute_loss(model: torch.nn.Module, first: torch.Tensor, second: torch.Tensor, direction: torch.Tensor,
                 config: TrainConfig, generator: Generators = None, tie_break_std: float | None = None,
                 gt_first: torch.Tensor | None = None, gt_second: torch.Tensor | None = None) -> StereoLoss:
    """Forward the dual model (autocast if configured) and evaluate Eq. 5 in float32, plus
    ``config.supervised_weight`` x the supervised term where ground truth is given."""
    device = next(model.parameters()).device
    memory = torch.channels_last if uses_channels_last(config) else torch.contiguous_format
    first = first.to(device, non_blocking=True).contiguous(memory_format=memory)
    second = second.to(device, non_blocking=True).contiguous(memory_format=memory)
    direction = direction.to(device)
    with _autocast(config):
        outputs = model(first, second)
    convention = _unwrap(model).convention
    sigmas_first = {s: v.float() for s, v in outputs["left"].items()}
    sigmas_second = {s: v.float() for s, v in outputs["right"].items()}
    kwargs = {} if tie_break_std is None else {"tie_break_std": tie_break_std}
    loss = stereo_loss(sigmas_first, sigmas_second, first, second, direction, convention,
                       config.smoothness_weight, generator=generator, **kwargs)
    if config.supervised_weight > 0 and gt_first is not None:
        views = [(sigmas_first, gt_first)] + ([(sigmas_second, gt_second)] if gt_second is not None else [])
        terms = [supervised_disparity_loss(s, g.to(device), convention) for s, g in views]
        supervised = sum(terms) / len(terms)
        loss = dataclasses.replace(loss, total=loss.total + config.supervised_weight * supervised,
                                   supervised=supervised)
    return loss


def first_view_disparity(model: torch.nn.Module, first: torch.Tensor, second: torch.Tensor,
                         config: TrainConfig) -> torch.Tensor:
    """(B,1,H,W) disparity px of the first view at full resolution from the dual model's scale 0."""
    from ccnext_core.model.convention import sigmoid_to_disparity

    with _autocast(config):
        outputs = model(first, second)
    return sigmoid_to_disparity(outputs["left"][0].float(), first.shape[-1], model.convention)


@dataclass(frozen=True)
class ValidationPair:
    """One validation pair kept for the per-epoch error-map picture: first view (H,W,3) uint8 RGB,
    predicted and ground-truth disparity (H,W) px (NaN = no ground truth)."""

    image: np.ndarray
    disparity: np.ndarray
    gt: np.ndarray


@torch.no_grad()
def validate(model: torch.nn.Module, loader: DataLoader, config: TrainConfig
             ) -> tuple[dict[str, float], ValidationPair | None]:
    """Mean loss (no augmentation, no tie-break noise) and, where there is ground truth, the EPE (px)
    and AbsRel (|gt/pred - 1|: the depth error ratio, independent of the camera) of the first view's
    scale-0 disparity; plus the first pair with ground truth for the error-map picture."""
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    losses, photometric, errors, ratios, pixels = [], [], 0.0, 0.0, 0
    kept = None
    for batch in loader:
        first, second = batch["first"].to(device), batch["second"].to(device)
        direction = warp_direction(batch["first_is_left"], False)
        loss = compute_loss(model, first, second, direction, config, tie_break_std=0.0)
        losses.append(float(loss.total))
        photometric.append(float(loss.photometric))
        if "gt_disparity" in batch:
            gt = batch["gt_disparity"].to(device)
            valid = torch.isfinite(gt) & (gt > 0)
            if valid.any():
                disparity = first_view_disparity(model, first, second, config)
                errors += float((disparity - gt).abs()[valid].sum())
                ratios += float((gt / disparity.clamp(min=1e-6) - 1).abs()[valid].sum())
                pixels += int(valid.sum())
                if kept is None:
                    index = int(valid.flatten(1).any(1).nonzero()[0])
                    image = (first[index].permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy()
                    kept = ValidationPair(image, disparity[index, 0].cpu().numpy(),
                                          torch.where(valid, gt, torch.nan)[index, 0].cpu().numpy())
    model.train(was_training)
    result = {"val_loss": sum(losses) / len(losses), "val_photometric": sum(photometric) / len(photometric)}
    if pixels:
        result["val_epe"] = errors / pixels
        result["val_abs_rel"] = ratios / pixels
    return result, kept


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


PROFILE_PARTS = ("data", "forward", "backward", "optimizer")


class StepProfiler:
    """Wall time of ``steps`` steps split into :data:`PROFILE_PARTS` (s per step), after ``warmup``
    steps that are not counted (on CUDA one: cudnn.benchmark tries its algorithms in the first step).

    ``data``: waiting for the DataLoader plus augmentation; ``forward``: network and loss; CUDA work
    is synchronised at each boundary while profiling so the split is real (slower for those steps).
    """

    def __init__(self, steps: int, device: torch.device, warmup: int = 0) -> None:
        self.steps, self.device, self.warmup = steps, device, warmup
        self.totals = dict.fromkeys(PROFILE_PARTS, 0.0)
        self.count = 0
        self._last = 0.0

    @property
    def active(self) -> bool:
        return self.steps > 0 and self.count < self.steps + self.warmup

    def start(self) -> None:
        if self.active:
            self._sync()
            self._last = time.perf_counter()

    def mark(self, part: str) -> None:
        if self.active:
            self._sync()
            now = time.perf_counter()
            self.totals[part] += now - self._last
            self._last = now

    def end_step(self) -> dict[str, float] | None:
        """Count a step; returns the summary (s per step, and ``total``) when the last one is done."""
        if not self.active:
            return None
        self.count += 1
        if self.count == self.warmup:
            self.totals = dict.fromkeys(PROFILE_PARTS, 0.0)
        if self.count < self.steps + self.warmup:
            return None
        summary = {part: self.totals[part] / self.steps for part in PROFILE_PARTS}
        summary["total"] = sum(summary.values())
        return summary

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


def format_profile(summary: dict[str, float], steps: int) -> str:
    parts = "  ".join(f"{p} {1e3 * summary[p]:.1f} ms ({100 * summary[p] / summary['total']:.0f} %)"
                      for p in PROFILE_PARTS)
    return f"profile over {steps} steps: {1e3 * summary['total']:.1f} ms/step  {parts}"


def _optimizer(model: torch.nn.Module, config: TrainConfig) -> tuple[torch.optim.Optimizer, Any]:
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=config.lr_step_epochs,
                                                gamma=config.lr_gamma)
    return optimizer, scheduler


def optimizer_state_path(checkpoint: Path) -> Path:
    """``epoch_NNN.pt`` -> ``epoch_NNN.optim.pt`` beside it."""
    return checkpoint.with_suffix(".optim.pt")


def save_checkpoint(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any, path: Path,
                    epoch: int, step: int, config: TrainConfig, scaler: Any = None,
                    **provenance: object) -> None:
    """Model in the project format (``load_model`` reads it) + optimiser/scheduler/progress beside it."""
    from ccnext_core.model.checkpoint import save_model

    save_model(model, path, source="ccnext-train", epoch=epoch, step=step,
               train_config=json.loads(json.dumps(dataclasses.asdict(config))), **provenance)
    state = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "epoch": epoch,
             "step": step, "torch_rng": torch.get_rng_state()}
    if scaler is not None:
        state["grad_scaler"] = scaler.state_dict()
    torch.save(state, optimizer_state_path(path))


def resume_checkpoint(path: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                      scheduler: Any, device: str, scaler: Any = None) -> tuple[int, int]:
    """Load a checkpoint written by :func:`save_checkpoint` (by any number of processes: the files do
    not depend on it); returns (epochs done, steps done)."""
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
        if scaler is not None and "grad_scaler" in state:
            scaler.load_state_dict(state["grad_scaler"])
        torch.set_rng_state(state["torch_rng"].cpu())
        return int(state["epoch"]), int(state["step"])
    except TrainingError:
        raise
    except (OSError, RuntimeError, KeyError, ValueError, AttributeError) as err:
        raise TrainingError(f"cannot resume from {path}: {err}") from err


class IndexedDataset(Dataset):
    """A dataset whose samples also carry their ``index`` (keys the per-sample random draws)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {**self.dataset[index], "index": torch.tensor(index)}


def _train_loader(train_set: Dataset, config: TrainConfig, context: DistributedContext,
                  batch: int) -> tuple[DataLoader, DistributedSampler]:
    """Every run, one process or many, draws its order from a DistributedSampler (rank r takes every
    N-th index of the epoch's permutation), so the global batches are the same sets of pairs for any
    number of processes."""
    sampler = DistributedSampler(train_set, num_replicas=context.world_size, rank=context.rank,
                                 shuffle=True, seed=config.seed)
    cuda = config.device.startswith("cuda")
    loader = DataLoader(train_set, batch_size=batch, sampler=sampler, num_workers=config.num_workers,
                        drop_last=len(sampler) > batch, pin_memory=cuda,
                        persistent_workers=config.num_workers > 0)
    return loader, sampler


def _batches(loader: DataLoader, limit: int) -> Iterator[dict[str, torch.Tensor]]:
    for index, batch in enumerate(loader):
        if limit and index >= limit:
            return
        yield batch


def train(config: TrainConfig, train_set: Dataset, out_dir: str | Path, val_set: Dataset | None = None,
          resume: str | Path | None = None, backbone_weights: str | Path | None = None,
          model: torch.nn.Module | None = None, context: DistributedContext | None = None,
          provenance: dict[str, object] | None = None) -> Path:
    """The training loop. Returns the exported single-view checkpoint ``out_dir/model_single.pt``.

    ``context``: this process's place in a torchrun job (default: read from the environment). Only
    rank 0 writes files and prints; every rank returns the same path once the files exist.
    ``provenance``: extra plain-data entries for the checkpoints (how the weights were made).
    """
    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import to_single_view

    from .report import TrainingReport

    if config.device == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda was requested but torch sees no CUDA device")
    context = context or context_from_environment()
    batch = config.per_process_batch(context.world_size)
    device = distributed.initialise(context, config.device)
    out_dir = Path(out_dir)
    if context.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    if device.startswith("cuda"):
        torch.backends.cudnn.benchmark = True
    torch.manual_seed(config.seed)
    model = model or build_model(config, backbone_weights)
    if context.is_distributed:
        model = distributed.synchronise_batchnorm(model, device)
    model = model.to(device).train()
    if uses_channels_last(config):
        model = model.to(memory_format=torch.channels_last)
    optimizer, scheduler = _optimizer(model, config)
    dtype = autocast_dtype(config)
    scaler = torch.amp.GradScaler(device.split(":")[0]) if dtype == torch.float16 else None
    start_epoch, step = 0, 0
    if resume:
        start_epoch, step = resume_checkpoint(Path(resume), model, optimizer, scheduler, device, scaler)
    network = model
    if context.is_distributed:
        from torch.nn.parallel import DistributedDataParallel

        # The depthwise 7x7 weights (C,1,7,7) get gradients with an equivalent but differently written
        # stride for their size-1 axis; DDP copies them into its buckets correctly and warns.
        warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
        network = DistributedDataParallel(model, device_ids=[context.local_rank] if device != "cpu" else None)
    loader, sampler = _train_loader(IndexedDataset(train_set), config, context, batch)
    val_loader = DataLoader(val_set, batch_size=batch, shuffle=False) if val_set and context.is_main else None
    provenance = {"world_size": context.world_size, "precision": config.precision, **(provenance or {})}
    start = {"event": "start", "world_size": context.world_size, "per_process_batch": batch,
             "global_batch": config.batch_size, "device": device, "precision": config.precision,
             "autocast": str(dtype).replace("torch.", "") if dtype else "none",
             "channels_last": uses_channels_last(config), "resumed_from_step": step}
    report = TrainingReport(out_dir, enabled=context.is_main, pictures=config.pictures)
    profiler = StepProfiler(config.profile_steps, torch.device(device), warmup=int(device.startswith("cuda")))
    if context.is_main:
        print(f"ccnext-train: world_size {context.world_size}, per-process batch {batch} (global "
              f"{config.batch_size}), device {device}, autocast {start['autocast']}", flush=True)
        report.log(start)
    run_started = time.perf_counter()
    for epoch in range(start_epoch, config.epochs):
        sampler.set_epoch(epoch)
        total = min(len(loader), config.max_steps_per_epoch or len(loader))
        progress = Progress(total, f"epoch {epoch + 1}/{config.epochs}",
                            enabled=config.progress and context.is_main)
        started = time.perf_counter()
        pairs = 0
        out_of_time = False
        profiler.start()
        for index, batch_data in enumerate(_batches(loader, config.max_steps_per_epoch)):
            generators = [distributed.sample_generator(config.seed, step, int(i))
                          for i in batch_data["index"]]
            prepared = prepare_batch(batch_data, config, generators)
            profiler.mark("data")
            loss = compute_loss(network, prepared.first, prepared.second, prepared.direction, config,
                                generators, gt_first=prepared.gt_first, gt_second=prepared.gt_second)
            profiler.mark("forward")
            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(loss.total).backward()
                profiler.mark("backward")
                scaler.step(optimizer)
                scaler.update()
            else:
                loss.total.backward()
                profiler.mark("backward")
                optimizer.step()
            profiler.mark("optimizer")
            step += 1
            pairs += prepared.first.shape[0] * context.world_size
            profiled = profiler.end_step()
            if profiled and context.is_main:
                print(format_profile(profiled, config.profile_steps), flush=True)
                report.log({"event": "profile", "steps": config.profile_steps,
                            **{f"{k}_s": v for k, v in profiled.items()}})
            record = {"epoch": epoch + 1, "step": step, "loss": loss.total.item(),
                      "photometric": loss.photometric.item(), "smoothness": loss.smoothness.item(),
                      "lr": optimizer.param_groups[0]["lr"]}
            if loss.supervised is not None:
                record["supervised"] = loss.supervised.item()
            if step % config.log_every == 0 or index + 1 == total:
                record["pairs_per_s"] = pairs / (time.perf_counter() - started)
                report.log(record)
            report.add_step(record)
            progress.update(index + 1, f"loss {record['loss']:.4f}")
            if config.time_limit_s and distributed.any_rank(
                    time.perf_counter() - run_started > config.time_limit_s, device):
                out_of_time = True      # decided together: every rank stops after the same step
                break
            profiler.start()
        progress.close()
        scheduler.step()
        summary = {"epoch": epoch + 1, "step": step, "pairs_per_s": pairs / (time.perf_counter() - started)}
        if context.is_main:
            kept = None
            if val_loader is not None:
                values, kept = validate(model, val_loader, config)
                summary.update(values)
            report.end_epoch(summary, kept)
            save_checkpoint(model, optimizer, scheduler, out_dir / f"epoch_{epoch + 1:03d}.pt", epoch + 1,
                            step, config, scaler, **provenance)
        distributed.barrier()
        if out_of_time:
            report.log({"event": "time_limit", "epoch": epoch + 1, "step": step,
                        "limit_s": config.time_limit_s})
            break
    single = out_dir / "model_single.pt"
    if context.is_main:
        save_model(to_single_view(model).cpu(), single, source="ccnext-train", epoch=config.epochs, step=step,
                   **provenance)
        report.close()
    distributed.barrier()
    return single


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ccnext-train", description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", required=True,
                        choices=("kitti", "drivingstereo", "folder", "bag", "synthetic"))
    parser.add_argument("--data", nargs="+",
                        help="kitti/drivingstereo: dataset root; folder: LEFT_DIR RIGHT_DIR; bag: bag(s); "
                             "synthetic: optional folder(s) of photos for textures, or a ccnext-synth "
                             "generate folder")
    parser.add_argument("--pairs", type=int, default=2000,
                        help="synthetic (rendered on the fly): pairs per epoch")
    parser.add_argument("--val-pairs", type=int, default=0,
                        help="synthetic: held-out rendered pairs for validation (EPE/AbsRel)")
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
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="autocast: auto = CUDA bf16 where supported, else fp16 with a GradScaler")
    parser.add_argument("--bf16", dest="precision", action="store_const", const="bf16",
                        help="same as --precision bf16")
    parser.add_argument("--supervised-weight", type=float, default=0.0,
                        help="weight of the supervised disparity term (project addition; synthetic data)")
    parser.add_argument("--profile-steps", type=int, default=0,
                        help="print the data/forward/backward/optimizer split of the first N steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--max-steps-per-epoch", type=int, default=0)
    parser.add_argument("--no-augment", dest="augmentation", action="store_false")
    parser.add_argument("--resume", help="epoch_NNN.pt of an earlier run in --out")
    parser.add_argument("--backbone-weights", help="local timm convnext_pico state dict (ImageNet init)")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    parser.add_argument("--no-pictures", dest="pictures", action="store_false",
                        help="skip train_curves.png and the per-epoch validation error map")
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
    from . import datasets

    val = None
    if not args.sync_slop > 0:
        raise TrainingError(f"--sync-slop must be > 0 seconds, got {args.sync_slop}")
    sync = {"approximate": args.approximate_sync, "slop_s": args.sync_slop}
    if args.dataset == "synthetic":
        return _synthetic_datasets(args, width, height)
    if not args.data:
        raise TrainingError(f"--dataset {args.dataset} needs --data")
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


@quiet_closed_pipe
def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    context = DistributedContext()
    try:
        width, height = _size(args)
        config = TrainConfig(width=width, height=height, batch_size=args.batch_size, epochs=args.epochs,
                             learning_rate=args.lr, lr_step_epochs=args.lr_step,
                             window_fraction=args.window_fraction, augmentation=args.augmentation,
                             seed=args.seed, device=args.device, precision=args.precision,
                             num_workers=args.workers, max_steps_per_epoch=args.max_steps_per_epoch,
                             progress=args.progress, supervised_weight=args.supervised_weight,
                             profile_steps=args.profile_steps, pictures=args.pictures)
        context = context_from_environment()
        train_set, val_set = build_datasets(args, width, height)
        if config.supervised_weight > 0 and "gt_disparity" not in train_set[0]:
            raise TrainingError(f"--supervised-weight needs ground truth; --dataset {args.dataset} has none")
        provenance = {"dataset": args.dataset, "size": f"{width}x{height}", "epochs": config.epochs,
                      "global_batch": config.batch_size, "supervised_weight": config.supervised_weight}
        single = train(config, train_set, args.out, val_set, args.resume, args.backbone_weights,
                       context=context, provenance=provenance)
    except (CCNeXtError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; resume with --resume on the last epoch_NNN.pt", file=sys.stderr)
        return 130
    finally:
        distributed.shutdown()
    if context.is_main:
        print(f"single-view checkpoint for the node: {single}")
        note = smoke_note(pairs_trained(Path(args.out)), config.width, config.height)
        if note:
            print(note)
    return 0


# Below this many training pairs (steps x global batch, all epochs) a run is a smoke test of the pipeline,
# not a model: the paper's recipe is 30 epochs over KITTI raw (tens of thousands of pairs) at 1280x384. The
# README's one-epoch run on the 20-pair sample bag sees 20 and scores AbsRel ~0.9 there (untrained level).
SMOKE_PAIRS = 100_000


def pairs_trained(out_dir: Path) -> int:
    """Training pairs seen by the run in ``out_dir`` (resumed runs too): last logged step x global batch."""
    steps, batch = 0, 0
    with contextlib.suppress(OSError):
        for line in (out_dir / "train_log.jsonl").read_text().splitlines():
            with contextlib.suppress(ValueError):
                record = json.loads(line)
                if record.get("event") == "start":
                    batch = int(record.get("global_batch", batch))
                steps = int(record.get("step", steps))
    return steps * batch


def smoke_note(pairs: int, width: int, height: int) -> str | None:
    """The closing line of a run too small to give a depth model (None for a real run)."""
    if pairs >= SMOKE_PAIRS:
        return None
    return (f"note: smoke weights, not a depth model: {pairs} training pairs at {width}x{height} (AbsRel ~0.9"
            " on the sample bag from the README's run, an untrained network's level); a real run needs a "
            "CUDA GPU, KITTI-size data (tens of thousands of pairs, 30 epochs at 1280x384) and hours of "
            "training: scripts/gpu_train.sh, docs/TRAINING.md")


def _synthetic_datasets(args: argparse.Namespace, width: int, height: int) -> tuple[Dataset, Dataset | None]:
    """Rendered on the fly (``synth_scenes.SyntheticPairs``) or read from a ``ccnext-synth generate``
    folder given as the only --data entry."""
    from ccnext_core.scenes import flyingthings as synth_scenes

    data = args.data or []
    if len(data) == 1 and synth_scenes.is_generated_folder(data[0]):
        return synth_scenes.GeneratedPairs(data[0], height, width), None
    if args.pairs < 1:
        raise TrainingError(f"--pairs must be >= 1, got {args.pairs}")
    config = synth_scenes.SynthConfig(width=width, height=height)
    textures = synth_scenes.TextureSource(data)
    train_set = synth_scenes.SyntheticPairs(config, args.pairs, seed=args.seed, textures=textures)
    val_set = None
    if args.val_pairs > 0:
        val_set = synth_scenes.SyntheticPairs(config, args.val_pairs, seed=args.seed + 1_000_000,
                                              textures=textures)
    return train_set, val_set


if __name__ == "__main__":
    sys.exit(main())

