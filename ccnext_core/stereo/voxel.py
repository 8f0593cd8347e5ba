"""Voxel-grid downsampling of a point cloud: one point per occupied voxel, at the centroid of its points.

Voxels are axis-aligned cubes of edge `voxel_size` metres in the cloud's own frame: voxel (i, j, k)
holds the points with floor(x / s) = i, floor(y / s) = j, floor(z / s) = k. The output point is the
mean of the points inside (PCL VoxelGrid's rule, not the voxel's centre), its colour the rounded
mean colour. Vectorised with numpy: one sort of the voxel keys and a few bincounts.
"""

from __future__ import annotations

import numpy as np

_KEY_LIMIT = 2.0 ** 62     # voxel counts up to this fit one int64 key per point


def voxel_grid(points: np.ndarray, colours: np.ndarray | None,
               voxel_size: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Centroids of the occupied voxels of edge `voxel_size` (m, > 0).

    points: (..., 3) float metres (an organised (H, W, 3) cloud or (N, 3)); a point with any
    non-finite coordinate is invalid and skipped. colours: (..., 3) uint8 RGB of the same points, or
    None. Returns (M, 3) float32 centroids and (M, 3) uint8 mean colours (None without colours),
    one row per occupied voxel, ordered by voxel index (i, j, k); M = 0 when no point is valid.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 metres, got {voxel_size}")
    flat = np.asarray(points).reshape(-1, 3)
    finite = np.isfinite(flat)
    # Row selection with np.take on the valid row numbers: several times faster than flat[mask].
    rows = np.flatnonzero(finite[:, 0] & finite[:, 1] & finite[:, 2])
    if not len(rows):
        return np.zeros((0, 3), np.float32), (None if colours is None else np.zeros((0, 3), np.uint8))
    selected = np.take(flat, rows, axis=0)
    xyz = [selected[:, axis].astype(np.float64) for axis in range(3)]
    index = [np.floor(column / voxel_size).astype(np.int64) for column in xyz]
    index = [i - i.min() for i in index]
    extent = [int(i.max()) + 1 for i in index]
    voxels = float(extent[0]) * float(extent[1]) * float(extent[2])
    point_bits = max((len(rows) - 1).bit_length(), 1)
    if voxels * 2.0 ** point_bits < _KEY_LIMIT:
        inverse, counts = _group(index, extent, point_bits)
    elif voxels < _KEY_LIMIT:
        key = (index[0] * extent[1] + index[1]) * extent[2] + index[2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:  # a cloud spanning more voxels than one int64 can number: compare index rows instead
        _, inverse, counts = np.unique(np.stack(index, axis=1), axis=0, return_inverse=True,
                                       return_counts=True)
    inverse = inverse.reshape(-1)
    occupied = len(counts)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(inverse, weights=values, minlength=occupied) / counts

    centroids = np.stack([mean(column) for column in xyz], axis=1).astype(np.float32)
    if colours is None:
        return centroids, None
    rgb = np.take(np.asarray(colours).reshape(-1, 3), rows, axis=0)
    mean_rgb = np.stack([mean(rgb[:, channel].astype(np.float64)) for channel in range(3)], axis=1)
    return centroids, np.clip(np.rint(mean_rgb), 0, 255).astype(np.uint8)


def _group(index: list[np.ndarray], extent: list[int], point_bits: int) -> tuple[np.ndarray, np.ndarray]:
    """(voxel number of each point, points per voxel), voxels numbered in key order.

    One int64 per point holds its voxel key above its point number, so a plain value sort (much
    faster in numpy than argsort or np.unique) gives the sorted keys and the order at once.
    """
    count = len(index[0])
    key = (index[0] * extent[1] + index[1]) * extent[2] + index[2]
    packed = np.sort((key << point_bits) | np.arange(count, dtype=np.int64))
    sorted_key = packed >> point_bits
    first = np.empty(count, bool)
    first[0] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
    inverse = np.empty(count, np.int64)
    inverse[packed & ((1 << point_bits) - 1)] = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    return inverse, np.diff(np.append(starts, count))
