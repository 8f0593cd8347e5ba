"""Tiny layered stereo scenes with exact ground truth, for the training/evaluation tests.

A textured background at one disparity and a textured rectangle in front of it at a larger one;
the right image is rendered from the layers, so the left disparity is exact and occlusions are known.
"""

from __future__ import annotations

import numpy as np


def smooth_texture(rng: np.random.Generator, height: int, width: int, cell: int = 4) -> np.ndarray:
    """(H, W, 3) float32 in [0,1]: random colours on a coarse grid, bilinearly upsampled."""
    import cv2

    coarse = rng.random((height // cell + 2, width // cell + 2, 3)).astype(np.float32)
    return cv2.resize(coarse, (width + 2 * cell, height + 2 * cell), interpolation=cv2.INTER_LINEAR)[
        cell:cell + height, cell:cell + width]


def layered_pair(
    seed: int = 0, height: int = 64, width: int = 128, background: int = 4, foreground: int = 10,
    box: tuple[int, int, int, int] | None = None, cell: int = 4,
) -> dict[str, np.ndarray]:
    """Left/right (H,W,3) float32 images, left disparity (H,W) px and the left non-occluded mask.

    box = (row0, row1, col0, col1) of the foreground rectangle in left-image coordinates; ``cell``
    is the texture's grain in px (larger: smoother, wider basin for photometric matching).
    """
    rng = np.random.default_rng(seed)
    r0, r1, c0, c1 = box or (height // 4, 3 * height // 4, width // 3, 2 * width // 3)
    pad = foreground + 2
    back = smooth_texture(rng, height, width + 2 * pad, cell)
    front = smooth_texture(rng, height, width + 2 * pad, cell)
    u = np.arange(width)
    rows = np.arange(height)[:, None]
    in_box = (rows >= r0) & (rows < r1)
    left = np.where((in_box & (u >= c0) & (u < c1))[..., None], front[:, u + pad], back[:, u + pad])
    # Right pixel x sees the foreground at left column x + fg when that column is in the box.
    fg_seen = in_box & (u + foreground >= c0) & (u + foreground < c1)
    right = np.where(fg_seen[..., None], front[:, u + foreground + pad], back[:, u + background + pad])
    disparity = np.where(in_box & (u >= c0) & (u < c1), float(foreground), float(background))
    # A left background pixel u is visible in the right image at u - bg unless the box covers it there.
    hidden = in_box & (u - background + foreground >= c0) & (u - background + foreground < c1)
    visible = (u - disparity >= 0) & ~((disparity == background) & hidden)
    return {"left": left.astype(np.float32), "right": right.astype(np.float32),
            "disparity": disparity.astype(np.float32), "visible": visible}


def to_tensor(image: np.ndarray):
    """(H,W,3) float array -> (1,3,H,W) torch tensor."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]
