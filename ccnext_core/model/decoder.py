"""The ICEP decoder (the reference's IDEP_Skip / IDEP_Skip_Dual): fused stereo features -> sigmoid maps.

Input: the five encoder levels of both views, ``left[i]``, ``right[i]`` with
C_i = 64, 64, 128, 256, 512 at H/2, H/4, H/8, H/16, H/32 (level 0 is the stem feature).
Per level i, fusion ``F_i = ReLU(conv3x3(cat[left_i, right_i]))`` (2 C_i -> C_i, zero padding, no bias).
Then for i = 4 .. 0:  x = upconv(i,0)(x); if i < 4: x = cat(x, F_i); x = upconv(i,1)(x);
if i >= 2: x = skip_i(x); x = nearest-upsample x2; if i <= 3: sigma_i = sigmoid(head_i(x)),
starting from x = F_4. Output scale s is at H/2^s. Upconvs are reflection-pad + conv3x3 + ELU,
heads reflection-pad + conv3x3.

A branch owns its fusion convs, upconvs and heads; the intra-skip blocks are shared by all branches.
The single decoder has one branch; the dual (training) decoder has two: branch 0 predicts the first
input view, branch 1 the second, both from the same cat[left, right] order. Dropping branch 1 is the
lossless dual -> single conversion (the reference's convert_single_decoder).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

ENCODER_CHANNELS = (64, 64, 128, 256, 512)
DECODER_CHANNELS = (16, 32, 64, 128, 256)
SKIP_LEVELS = (4, 3, 2)
SCALES = (0, 1, 2, 3)


class ConvBlock(nn.Module):
    """Reflection-pad 1 + conv3x3 (+ ELU): (B, C_in, H, W) -> (B, C_out, H, W)."""

    def __init__(self, in_channels: int, out_channels: int, activation: bool = True) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3)
        self.activation = activation

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(F.pad(x, (1, 1, 1, 1), mode="reflect"))
        return F.elu(x) if self.activation else x


class SkipBlock(nn.Module):
    """Intra-skip: x + BN2(conv2(BN1(conv1(x)))), 1x1 convs C -> C; BN2 starts at zero (identity)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 1)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 1)
        self.bn2 = nn.BatchNorm2d(channels)
        for bn in (self.bn1, self.bn2):
            nn.init.zeros_(bn.weight)
            nn.init.zeros_(bn.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.bn2(self.conv2(self.bn1(self.conv1(x))))


class DecoderBranch(nn.Module):
    """Fusion convs, upconvs and sigmoid heads of one predicted view."""

    def __init__(self) -> None:
        super().__init__()
        self.fusion = nn.ModuleList(nn.Conv2d(2 * c, c, 3, padding=1, bias=False) for c in ENCODER_CHANNELS)
        self.upconvs = nn.ModuleDict()
        for i in range(4, -1, -1):
            in_0 = ENCODER_CHANNELS[4] if i == 4 else DECODER_CHANNELS[i + 1]
            in_1 = DECODER_CHANNELS[i] + (ENCODER_CHANNELS[i] if i < 4 else 0)
            self.upconvs[f"{i}_0"] = ConvBlock(in_0, DECODER_CHANNELS[i])
            self.upconvs[f"{i}_1"] = ConvBlock(in_1, DECODER_CHANNELS[i])
        self.heads = nn.ModuleList(ConvBlock(DECODER_CHANNELS[s], 1, activation=False) for s in SCALES)

    def forward(self, left: list[torch.Tensor], right: list[torch.Tensor],
                skips: nn.ModuleDict) -> dict[int, torch.Tensor]:
        dtype = self.fusion[0].weight.dtype  # the encoder may run in another precision
        fused = [F.relu(conv(torch.cat([l_i, r_i], 1).to(dtype)))
                 for conv, l_i, r_i in zip(self.fusion, left, right, strict=True)]
        out: dict[int, torch.Tensor] = {}
        x = fused[4]
        for i in range(4, -1, -1):
            x = self.upconvs[f"{i}_0"](x)
            if i < 4:
                x = torch.cat([x, fused[i]], 1)
            x = self.upconvs[f"{i}_1"](x)
            if i in SKIP_LEVELS:
                x = skips[str(i)](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if i in SCALES:
                head = self.heads[i]
                out[i] = torch.sigmoid(head(x.to(head.conv.weight.dtype)))
        return dict(sorted(out.items()))


class ICEPDecoder(nn.Module):
    """``branches`` = 1 (single) or 2 (dual). forward -> one {scale: (B, 1, H/2^s, W/2^s)} per branch."""

    def __init__(self, branches: int = 1) -> None:
        super().__init__()
        self.skips = nn.ModuleDict({str(i): SkipBlock(DECODER_CHANNELS[i]) for i in SKIP_LEVELS})
        self.branches = nn.ModuleList(DecoderBranch() for _ in range(branches))

    def forward(self, left: list[torch.Tensor], right: list[torch.Tensor]) -> list[dict[int, torch.Tensor]]:
        return [branch(left, right, self.skips) for branch in self.branches]
