"""Data-parallel training across processes, as launched by ``torchrun`` (single or multi node).

``torchrun`` sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` in every process; without them the
run is one process and nothing here talks to a process group. Backends: NCCL on CUDA, gloo on CPU.

BatchNorm under data parallelism: plain BatchNorm would normalise with each process's share of the
batch only, so N processes would train a different network than one process on the same global
batch. The attention's BatchNorms are therefore synchronised: ``torch.nn.SyncBatchNorm`` on CUDA,
:class:`GlobalBatchNorm2d` (the same statistics through differentiable all-reduces) on CPU, where
torch's SyncBatchNorm does not run.

Randomness per sample: augmentation and the auto-mask tie-break noise are drawn from a generator
keyed by (seed, global step, dataset index) (:func:`sample_generator`), so a sample gets the same
draws whichever process handles it and however many processes there are.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistributedContext:
    """This process's place in the run: global ``rank``, ``world_size``, ``local_rank`` on its node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0 writes checkpoints, logs, progress and the export."""
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1


def context_from_environment(environ: Mapping[str, str] = os.environ) -> DistributedContext:
    """The context torchrun describes in the environment; one process when it does not."""
    try:
        return DistributedContext(int(environ.get("RANK", 0)), int(environ.get("WORLD_SIZE", 1)),
                                  int(environ.get("LOCAL_RANK", 0)))
    except ValueError as err:
        raise ValueError(f"bad torchrun environment (RANK/WORLD_SIZE/LOCAL_RANK): {err}") from err


def initialise(context: DistributedContext, device: str) -> str:
    """Join the process group (when distributed) and pick this process's device; returns the device
    string to use (``cuda:LOCAL_RANK`` on CUDA)."""
    if device == "cuda":
        torch.cuda.set_device(context.local_rank)
        device = f"cuda:{context.local_rank}"
    if context.is_distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return device


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every process (no-op in a single-process run)."""
    if dist.is_initialized() and dist.get_world_size() > 1:
        dist.barrier()


def any_rank(flag: bool, device: str) -> bool:
    """Whether ``flag`` is true on any process (the flag itself in a single-process run)."""
    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return flag
    value = torch.tensor([float(flag)], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def sample_generator(seed: int, step: int, index: int) -> torch.Generator:
    """The CPU generator of one sample (dataset ``index``) at one optimisation ``step``."""
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 1_000_033 + index)


class _SumOverProcesses(torch.autograd.Function):
    """All-reduce (sum) with the matching backward: the gradient of a sum over processes with respect
    to each process's term is the sum of every process's upstream gradient."""

    @staticmethod
    def forward(ctx: Any, tensor: torch.Tensor) -> torch.Tensor:
        total = tensor.clone()
        dist.all_reduce(total)
        return total

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        total = grad.clone()
        dist.all_reduce(total)
        return total


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics cover the whole global batch (all processes).

    Per-channel sums, then centred sums of squares, are all-reduced (differentiably:
    :class:`_SumOverProcesses`),
    so the result equals one process's BatchNorm over the concatenated batch. Outside a multi-process
    training step it is plain BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        channels = x.shape[1]
        # Two passes (mean, then centred squares) like single-process BatchNorm: the variance of a
        # nearly constant channel stays accurate.
        local = torch.cat((x.sum((0, 2, 3)), x.new_full((1,), x.numel() / channels)))
        totals = _SumOverProcesses.apply(local)
        count = totals[-1]
        mean = totals[:channels] / count
        centred = x - mean[None, :, None, None]
        var = _SumOverProcesses.apply((centred * centred).sum((0, 2, 3))) / count
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                unbiased = var * count / (count - 1).clamp(min=1)
                self.running_mean.mul_(1 - self.momentum).add_(self.momentum * mean)
                self.running_var.mul_(1 - self.momentum).add_(self.momentum * unbiased)
        out = centred * torch.rsqrt(var + self.eps)[None, :, None, None]
        if self.affine:
            out = out * self.weight[None, :, None, None] + self.bias[None, :, None, None]
        return out


def synchronise_batchnorm(model: nn.Module, device: str) -> nn.Module:
    """Replace every BatchNorm2d by its synchronised form (in place where possible; same state keys)."""
    if device.startswith("cuda"):
        return nn.SyncBatchNorm.convert_sync_batchnorm(model)
    for name, child in model.named_children():
        if type(child) is nn.BatchNorm2d:
            replacement = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum, child.affine,
                                            child.track_running_stats)
            replacement.load_state_dict(child.state_dict())
            setattr(model, name, replacement.to(next(child.buffers()).device))
        else:
            synchronise_batchnorm(child, device)
    return model
