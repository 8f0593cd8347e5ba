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
    valid = finite[:, 0] & finite[:, 1] & finite[:, 2]     # (faster than .all(axis=1) on 3 columns)
    xyz = flat[valid].astype(np.float64)
    rgb = None if colours is None else np.asarray(colours).reshape(-1, 3)[valid]
    if not len(xyz):
        return np.zeros((0, 3), np.float32), (None if colours is None else np.zeros((0, 3), np.uint8))
    index = np.floor(xyz / voxel_size).astype(np.int64)
    index -= index.min(axis=0)
    extent = index.max(axis=0) + 1
    if float(np.prod(extent.astype(np.float64))) < _KEY_LIMIT:
        key = (index[:, 0] * extent[1] + index[:, 1]) * extent[2] + index[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:  # a cloud spanning more voxels than one int64 can number: compare index rows instead
        _, inverse, counts = np.unique(index, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    occupied = len(counts)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.bincount(inverse, weights=values, minlength=occupied) / counts

    centroids = np.stack([mean(xyz[:, axis]) for axis in range(3)], axis=1).astype(np.float32)
    if rgb is None:
        return centroids, None
    mean_rgb = np.stack([mean(rgb[:, channel].astype(np.float64)) for channel in range(3)], axis=1)
    return centroids, np.clip(np.rint(mean_rgb), 0, 255).astype(np.uint8)
