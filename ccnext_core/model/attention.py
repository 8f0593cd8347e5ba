"""Windowed epipolar cross-attention between the two views (the reference's W_CA module).

Per image row, every query column j of one view attends to the key columns k of the same row of the
other view with |k - j| <= radius (a symmetric band, truncated at the borders; the same band for both
directions). One head, inter-channels = C, no 1/sqrt(C) scaling; Q and K are 1x1 convs, V and the
output projection W are 1x1 conv + BatchNorm whose BN gamma/beta start at zero, so a fresh module is
the identity. Q, K, V, W are shared by both directions and the residual is on the query view:

    z1 = x1 + W(softmax_band(Q(x1) K(x2)^T) V(x2)),   z2 = x2 + W(softmax_band(Q(x2) K(x1)^T) V(x1))

Two interchangeable row kernels compute ``softmax_band(q k^T) v`` on (N, w, C) rows:
``dense_band_attention`` (the reference: full w x w scores, masked; the test oracle) and
``banded_attention`` (only tiles around the band; cost ~ N * w * (tile + 2 radius) * C).
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F
from torch import nn

from ccnext_core.errors import ModelInputError


@lru_cache(maxsize=64)
def band_mask(width: int, radius: int, device: torch.device) -> torch.Tensor:
    """(width, width) bool, True where |key - query| <= radius (row = query column)."""
    with torch.inference_mode(False):  # cached: must stay usable by autograd after an inference call
        idx = torch.arange(width, device=device)
        return (idx[None, :] - idx[:, None]).abs() <= radius


@lru_cache(maxsize=64)
def tile_masks(width: int, radius: int, tile: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    """Per query tile [t0, t1): (t1 - t0, k1 - k0) bool, True where a key is in the band, for the
    keys [k0, k1) = [t0 - radius, t1 + radius) clipped to the row."""
    masks = []
    with torch.inference_mode(False):  # cached: must stay usable by autograd after an inference call
        for t0 in range(0, width, tile):
            t1, k0, k1 = min(t0 + tile, width), max(0, t0 - radius), min(width, t0 + tile + radius)
            keys, queries = torch.arange(k0, k1, device=device), torch.arange(t0, t1, device=device)
            masks.append((keys[None, :] - queries[:, None]).abs() <= radius)
    return tuple(masks)


def _check(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, radius: int) -> None:
    if q.dim() != 3 or q.shape != k.shape or q.shape != v.shape:
        raise ModelInputError(f"attention rows must be three equal (N, w, C) tensors, got "
                              f"{tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    if radius < 0:
        raise ModelInputError(f"attention window admits no key (radius {radius}) on rows {q.shape[1]} wide")


def dense_band_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, radius: int) -> torch.Tensor:
    """Reference form: (N, w, C) rows -> (N, w, C); full (N, w, w) scores, out-of-band set to -inf."""
    _check(q, k, v, radius)
    scores = torch.matmul(q, k.transpose(1, 2))
    scores = scores.masked_fill(~band_mask(q.shape[1], radius, q.device), float("-inf"))
    return torch.matmul(torch.softmax(scores, dim=-1), v)


def banded_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, radius: int,
                     tile: int = 64) -> torch.Tensor:
    """Same result as ``dense_band_attention`` computing only tile x (tile + 2 radius) score blocks.

    (N, w, C) rows -> (N, w, C) contiguous. Queries are cut into tiles of ``tile`` columns; each tile
    meets only the keys it can reach, a slice of the key rows (a view: no key window is copied, and
    inputs may be strided views such as channel slices of a fused QKV projection). Each tile runs
    through ``scaled_dot_product_attention`` (scale 1: the reference has no 1/sqrt(C)), whose fused
    CPU kernel never materialises the probabilities: ~1.4x faster than matmul + mask + softmax +
    matmul per tile, measured with ``ccnext-bench attention``.
    """
    _check(q, k, v, radius)
    width = q.shape[1]
    radius = min(radius, width - 1)
    masks = tile_masks(width, radius, tile, q.device)
    outputs = []
    for index, t0 in enumerate(range(0, width, tile)):
        t1, k0, k1 = min(t0 + tile, width), max(0, t0 - radius), min(width, t0 + tile + radius)
        outputs.append(F.scaled_dot_product_attention(q[:, None, t0:t1], k[:, None, k0:k1], v[:, None, k0:k1],
                                                      attn_mask=masks[index], scale=1.0)[:, 0])
    return torch.cat(outputs, dim=1)


def _rows(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B*H, W, C); free for channels_last tensors."""
    b, c, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(b * h, w, c)


def _unrows(rows: torch.Tensor, batch: int, height: int) -> torch.Tensor:
    """(B*H, W, C) -> (B, C, H, W) as a channels_last-strided view (contiguous rows)."""
    _, w, c = rows.shape
    return rows.reshape(batch, height, w, c).permute(0, 3, 1, 2)


def _fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights (C_out, C_in, 1, 1), bias (C_out) of conv followed by an eval-mode BatchNorm."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale.reshape(-1, 1, 1, 1)
    bias = (conv.bias - bn.running_mean) * scale + bn.bias
    return weight, bias


class CrossAttention(nn.Module):
    """W_CA: (x1, x2) each (B, C, H, W) -> (z1, z2) same shapes, attention along rows within ``radius``
    (``forward_stacked`` takes and returns both views stacked on the batch axis, saving two copies).

    ``banded`` picks the row kernel. In eval mode the banded module also fuses the Q/K/V projections
    (with V's BatchNorm folded in) into one 1x1 conv over both views and batches both directions; the
    dense module keeps the reference's module-by-module order, so it stays the oracle of all of it.
    """

    def __init__(self, channels: int, banded: bool = True, tile: int = 64) -> None:
        super().__init__()
        self.banded = banded
        self.tile = tile
        self.query = nn.Conv2d(channels, channels, 1)
        self.key = nn.Conv2d(channels, channels, 1)
        self.value = nn.Sequential(nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels))
        self.out = nn.Sequential(nn.Conv2d(channels, channels, 1), nn.BatchNorm2d(channels))
        for bn in (self.value[1], self.out[1]):
            nn.init.zeros_(bn.weight)
            nn.init.zeros_(bn.bias)

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, radius: int) -> torch.Tensor:
        if self.banded:
            return banded_attention(q, k, v, radius, self.tile)
        return dense_band_attention(q, k, v, radius)

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
        if x1.shape != x2.shape or x1.dim() != 4:
            raise ModelInputError(f"cross-attention needs two equal (B, C, H, W) maps, got "
                                  f"{tuple(x1.shape)} and {tuple(x2.shape)}")
        z = self.forward_stacked(torch.cat([x1, x2]), radius)
        return z[: x1.shape[0]], z[x1.shape[0]:]

    def forward_stacked(self, x: torch.Tensor, radius: int) -> torch.Tensor:
        """Both views stacked on the batch axis, (2B, C, H, W) = cat[x1, x2] -> cat[z1, z2]."""
        if x.dim() != 4 or x.shape[0] % 2:
            raise ModelInputError(f"stacked cross-attention input must be (2B, C, H, W), "
                                  f"got {tuple(x.shape)}")
        if x.dtype != self.query.weight.dtype or torch.is_autocast_enabled(x.device.type):
            # Unscaled dot products make the softmax sharp: low-precision scores would change which
            # keys win, so attention runs in its parameters' precision (fp32) whatever surrounds it.
            with torch.autocast(x.device.type, enabled=False):
                return self.forward_stacked(x.to(self.query.weight.dtype), radius).to(x.dtype)
        if self.banded and not self.training:
            return self._fused_forward(x, radius)
        b, _, h, _ = x.shape
        b //= 2
        x1, x2 = x[:b], x[b:]
        # BatchNorm sees each view on its own, as in the reference (matters for training statistics).
        q1, q2 = self.query(x1), self.query(x2)
        k1, k2 = self.key(x1), self.key(x2)
        v1, v2 = self.value(x1), self.value(x2)
        o1 = _unrows(self._attend(_rows(q1), _rows(k2), _rows(v2), radius), b, h).contiguous()
        o2 = _unrows(self._attend(_rows(q2), _rows(k1), _rows(v1), radius), b, h).contiguous()
        return torch.cat([x1 + self.out(o1), x2 + self.out(o2)])

    def fused_weights(self) -> tuple[torch.Tensor, ...]:
        """Eval-mode projections as matrices: (q_weight (C, C), q_bias, k_weight (C, C), v_weight (C, C),
        out_weight (C, C), out_bias), V's and W's BatchNorms folded in (running statistics).

        K and V lose their biases exactly: K's adds q . b_k to every score of a query, a constant the
        softmax cancels; V's comes out of the softmax unchanged (weights sum to 1) and is moved into
        the output bias, W b_v + b_out.
        """
        c = self.query.weight.shape[0]
        v_weight, v_bias = _fold_bn(self.value[0], self.value[1])
        out_weight, out_bias = _fold_bn(self.out[0], self.out[1])
        out_weight = out_weight.reshape(c, c)
        return (self.query.weight.reshape(c, c), self.query.bias, self.key.weight.reshape(c, c),
                v_weight.reshape(c, c), out_weight, out_weight @ v_bias + out_bias)

    def _fused_forward(self, x: torch.Tensor, radius: int) -> torch.Tensor:
        return fused_stacked_attention(x, self.fused_weights(), radius, self.tile)


def fused_stacked_attention(x: torch.Tensor, weights: tuple[torch.Tensor, ...], radius: int,
                            tile: int) -> torch.Tensor:
    """Eval-mode stacked cross-attention, (2B, C, H, W) = cat[x1, x2] -> cat[z1, z2] (channels_last
    strides), from ``CrossAttention.fused_weights``; banded row kernel.

    Channels-last rows throughout: 1x1 convs become matmuls with no layout copies (one copy up front
    if ``x`` is not channels_last). Keys and values come from the views swapped, so one call serves
    both directions (view-1 queries meet view-2 keys and vice versa).
    """
    q_weight, q_bias, k_weight, v_weight, out_weight, out_bias = weights
    b, c, h, w = x.shape
    x = x.permute(0, 2, 3, 1).contiguous()  # (2B, H, W, C); free for channels_last inputs
    half = b // 2
    q = F.linear(x, q_weight, q_bias).reshape(b * h, w, c)
    swapped = torch.cat([x[half:], x[:half]])
    # Separate bias-free K and V products: contiguous rows, read by the per-tile kernels without copies.
    k = torch.matmul(swapped, k_weight.t()).reshape(b * h, w, c)
    v = torch.matmul(swapped, v_weight.t()).reshape(b * h, w, c)
    o = banded_attention(q, k, v, radius, tile)
    z = torch.addmm(x.reshape(-1, c), o.reshape(-1, c), out_weight.t())
    return z.add_(out_bias).reshape(b, h, w, c).permute(0, 3, 1, 2)
