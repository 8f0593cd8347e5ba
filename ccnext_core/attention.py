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

from .errors import ModelInputError


@lru_cache(maxsize=64)
def band_mask(width: int, radius: int, device: torch.device) -> torch.Tensor:
    """(width, width) bool, True where |key - query| <= radius (row = query column)."""
    idx = torch.arange(width, device=device)
    return (idx[None, :] - idx[:, None]).abs() <= radius


@lru_cache(maxsize=64)
def _tile_mask(width: int, radius: int, tile: int, device: torch.device) -> torch.Tensor:
    """(tiles, tile, tile + 2 radius) bool, True where a score must be DROPPED.

    Tile t holds queries t*tile + i and keys t*tile - radius + m (zero padding outside [0, width)).
    Padded query rows (beyond width) keep every real key so that their (discarded) softmax stays finite.
    """
    tiles = -(-width // tile)
    query = torch.arange(tiles * tile, device=device).reshape(tiles, tile, 1)
    key = (torch.arange(tiles, device=device).reshape(tiles, 1, 1) * tile - radius
           + torch.arange(tile + 2 * radius, device=device).reshape(1, 1, -1))
    inside = (key >= 0) & (key < width)
    in_band = (key - query).abs() <= radius
    return ~(inside & (in_band | (query >= width)))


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


# Rows are processed in groups whose score block holds about this many elements (4 MB in fp32), so
# that scores, softmax and the second product stay in cache: memory traffic, not FLOPs, dominates.
_SCORE_BLOCK = 1 << 20


def banded_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, radius: int,
                     tile: int = 32) -> torch.Tensor:
    """Same result as ``dense_band_attention`` computing only tile x (tile + 2 radius) score blocks.

    (N, w, C) rows -> (N, w, C). Queries are cut into tiles of ``tile`` columns; each tile meets the
    keys it can reach, an overlapping window taken with ``unfold`` of the zero-padded keys.
    """
    _check(q, k, v, radius)
    n, width, _ = q.shape
    radius = min(radius, width - 1)
    tile = min(tile, width)
    rows = max(1, _SCORE_BLOCK // (width * (tile + 2 * radius)))
    if rows >= n:
        return _banded_rows(q, k, v, radius, tile)
    return torch.cat([_banded_rows(q[i:i + rows], k[i:i + rows], v[i:i + rows], radius, tile)
                      for i in range(0, n, rows)])


def _banded_rows(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, radius: int, tile: int) -> torch.Tensor:
    n, width, channels = q.shape
    tiles = -(-width // tile)
    extra = tiles * tile - width
    span = tile + 2 * radius
    q_tiles = F.pad(q, (0, 0, 0, extra)).reshape(n, tiles, tile, channels)
    k_win = F.pad(k, (0, 0, radius, radius + extra)).unfold(1, span, tile)  # (n, tiles, C, span)
    v_win = F.pad(v, (0, 0, radius, radius + extra)).unfold(1, span, tile)
    scores = torch.matmul(q_tiles, k_win)  # (n, tiles, tile, span)
    scores = scores.masked_fill(_tile_mask(width, radius, tile, q.device), float("-inf"))
    out = torch.matmul(torch.softmax(scores, dim=-1), v_win.transpose(2, 3))  # (n, tiles, tile, C)
    return out.reshape(n, tiles * tile, channels)[:, :width]


def _rows(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B*H, W, C); free for channels_last tensors."""
    b, c, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(b * h, w, c)


def _unrows(rows: torch.Tensor, batch: int, height: int) -> torch.Tensor:
    """(B*H, W, C) -> (B, C, H, W) as a channels_last-strided view."""
    _, w, c = rows.shape
    return rows.reshape(batch, height, w, c).permute(0, 3, 1, 2)


def _fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights (C_out, C_in, 1, 1), bias (C_out) of conv followed by an eval-mode BatchNorm."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    weight = conv.weight * scale.reshape(-1, 1, 1, 1)
    bias = (conv.bias - bn.running_mean) * scale + bn.bias
    return weight, bias


class CrossAttention(nn.Module):
    """W_CA: (x1, x2) each (B, C, H, W) -> (z1, z2) same shapes, attention along rows within ``radius``.

    ``banded`` picks the row kernel. In eval mode the banded module also fuses the Q/K/V projections
    (with V's BatchNorm folded in) into one 1x1 conv over both views and batches both directions; the
    dense module keeps the reference's module-by-module order, so it stays the oracle of all of it.
    """

    def __init__(self, channels: int, banded: bool = True, tile: int = 32) -> None:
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
        if self.banded and not self.training:
            return self._fused_forward(x1, x2, radius)
        b, _, h, _ = x1.shape
        # BatchNorm sees each view on its own, as in the reference (matters for training statistics).
        q1, q2 = self.query(x1), self.query(x2)
        k1, k2 = self.key(x1), self.key(x2)
        v1, v2 = self.value(x1), self.value(x2)
        o1 = _unrows(self._attend(_rows(q1), _rows(k2), _rows(v2), radius), b, h)
        o2 = _unrows(self._attend(_rows(q2), _rows(k1), _rows(v1), radius), b, h)
        return x1 + self.out(o1), x2 + self.out(o2)

    def _fused_forward(self, x1: torch.Tensor, x2: torch.Tensor,
                       radius: int) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, h, _ = x1.shape
        v_weight, v_bias = _fold_bn(self.value[0], self.value[1])
        weight = torch.cat([self.query.weight, self.key.weight, v_weight])
        bias = torch.cat([self.query.bias, self.key.bias, v_bias])
        x = torch.cat([x1, x2])
        q, k, v = F.conv2d(x, weight, bias).split(c, dim=1)
        # Both directions in one call: view-1 queries meet view-2 keys and vice versa.
        swap = torch.cat([torch.arange(b, 2 * b), torch.arange(b)]).to(x.device)
        o = self._attend(_rows(q), _rows(k[swap]), _rows(v[swap]), radius)
        out_weight, out_bias = _fold_bn(self.out[0], self.out[1])
        z = x + F.conv2d(_unrows(o, 2 * b, h), out_weight, out_bias)
        return z[:b], z[b:]
