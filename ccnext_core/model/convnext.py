"""ConvNeXt-Pico backbone (timm ``convnext_pico`` layout) with CCNeXt's bottleneck stem.

Depths 2, 2, 6, 2; widths 64, 128, 256, 512. Each block: depthwise 7x7 conv, LayerNorm over channels,
1x1-conv MLP (x4, exact GELU), per-channel layer scale ``gamma``, residual. Stages 1-3 start with
LayerNorm + 2x2 stride-2 conv. The stem replaces timm's 4x4 patchify conv by
conv7x7/2 -> LayerNorm -> 1x1 (64->256) -> GELU -> 1x1 (256->64) -> max-pool 3/2, and its pre-pool
output is the decoder's H/2 feature.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DEPTHS = (2, 2, 6, 2)
WIDTHS = (64, 128, 256, 512)
LAYER_SCALE_INIT = 1e-6


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channel axis of a (B, C, H, W) tensor (timm's LayerNorm2d, eps 1e-6)."""

    def __init__(self, channels: int, eps: float = 1e-6) -> None:
        super().__init__(channels, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The NHWC view is free for channels_last inputs and a copy otherwise.
        y = F.layer_norm(x.permute(0, 2, 3, 1), self.normalized_shape, self.weight, self.bias, self.eps)
        return y.permute(0, 3, 1, 2)


class ConvNeXtBlock(nn.Module):
    """x + gamma * fc2(GELU(fc1(LN(dwconv7x7(x))))), channels preserved."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv_dw = nn.Conv2d(channels, channels, 7, padding=3, groups=channels)
        self.norm = LayerNorm2d(channels)
        self.fc1 = nn.Conv2d(channels, 4 * channels, 1)
        self.act = nn.GELU()
        self.fc2 = nn.Conv2d(4 * channels, channels, 1)
        self.gamma = nn.Parameter(torch.full((channels,), LAYER_SCALE_INIT))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.fc2(self.act(self.fc1(self.norm(self.conv_dw(x)))))
        return x + y * self.gamma.reshape(1, -1, 1, 1)


class Downsample(nn.Module):
    """LayerNorm then 2x2 stride-2 conv: (B, C_in, H, W) -> (B, C_out, H/2, W/2)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.norm = LayerNorm2d(in_channels)
        self.conv = nn.Conv2d(in_channels, out_channels, 2, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.norm(x))


class Stage(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, depth: int) -> None:
        super().__init__()
        self.downsample = Downsample(in_channels, out_channels) if in_channels != out_channels else None
        self.blocks = nn.Sequential(*(ConvNeXtBlock(out_channels) for _ in range(depth)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.downsample is not None:
            x = self.downsample(x)
        return self.blocks(x)


class BottleneckStem(nn.Module):
    """(B, 3, H, W) normalised image -> (feature (B, 64, H/2, W/2), pooled (B, 64, H/4, W/4))."""

    def __init__(self, channels: int = 64) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, channels, 7, stride=2, padding=3)
        self.norm = LayerNorm2d(channels)
        self.expand = nn.Conv2d(channels, 4 * channels, 1)
        self.act = nn.GELU()
        self.project = nn.Conv2d(4 * channels, channels, 1)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.to(self.conv.weight.dtype)
        feature = self.project(self.act(self.expand(self.norm(self.conv(x)))))
        return feature, self.pool(feature)


class ConvNeXtPico(nn.Module):
    """The backbone without classifier. Stages are run one by one by the stereo encoder, which
    interleaves cross-attention between them; ``stem_norm`` is timm's ``stem.1``."""

    def __init__(self) -> None:
        super().__init__()
        self.stem = BottleneckStem(WIDTHS[0])
        self.stem_norm = LayerNorm2d(WIDTHS[0])
        ins = (WIDTHS[0], *WIDTHS[:-1])
        self.stages = nn.ModuleList(Stage(i, o, d) for i, o, d in zip(ins, WIDTHS, DEPTHS, strict=True))


def timm_to_backbone(timm_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Map a timm ``convnext_pico`` state dict onto ``ConvNeXtPico`` keys.

    The patchify stem conv (``stem.0``) has no counterpart (CCNeXt's stem replaces it) and the
    classifier (``head.*``) is not part of the backbone; both are dropped. Other keys that are not
    recognised are dropped too and reported by the caller through a strict shape/key check.
    """
    mapped: dict[str, torch.Tensor] = {}
    for key, value in timm_state.items():
        if key.startswith("stem.1."):
            mapped["stem_norm." + key[len("stem.1."):]] = value
        elif key.startswith("stages."):
            parts = key.split(".")
            if parts[2] == "downsample":
                sub = {"0": "norm", "1": "conv"}.get(parts[3])
                if sub is not None:
                    mapped[".".join([*parts[:3], sub, *parts[4:]])] = value
            elif parts[2] == "blocks" and parts[4] == "mlp":
                mapped[".".join([*parts[:4], *parts[5:]])] = value
            elif parts[2] == "blocks":
                mapped[key] = value
    return mapped
