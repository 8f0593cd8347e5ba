"""Robot mask: an image of the left view whose zero pixels are never given a depth (the robot's body).

A mask is any image OpenCV reads (PNG, meant to be lossless) of the left image's size, as the
outputs see it (rectified with `rectify: true`). A pixel whose colour channels are all zero is
masked (alpha ignored); any other value keeps the pixel.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from ccnext_core.errors import MaskError

_MASKS_CACHED = 4


def load_mask(path: str | Path) -> np.ndarray:
    """(H, W) bool of the image at `path`: True = keep, False = masked (zero). Raises MaskError.

    Cached by path, modification time and size, so validating a mask and then using it reads the
    file once; an edited file is read again.
    """
    path = Path(path).expanduser()
    try:
        stat = os.stat(path)
    except OSError as err:
        raise MaskError(f"{path}: cannot read the mask ({err.strerror or err})") from err
    return _load(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=_MASKS_CACHED)
def _load(path: str, mtime_ns: int, size: int) -> np.ndarray:
    import cv2

    del mtime_ns, size  # cache key only
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise MaskError(f"{path}: not an image OpenCV can read (expected a PNG of the left image's size)")
    if image.ndim == 3:
        colour = image[..., :3] if image.shape[2] >= 3 else image[..., :1]
        keep = np.any(colour != 0, axis=2)
    else:
        keep = image != 0
    keep.setflags(write=False)
    return keep


def mask_size_problem(keep: np.ndarray, width: int, height: int, path: str | Path = "mask") -> str | None:
    """None when `keep` (H, W) fits images of width x height, else the one-line problem."""
    if keep.shape == (height, width):
        return None
    return (f"{path} is {keep.shape[1]}x{keep.shape[0]} but the left images are {width}x{height}; "
            "the mask must have the left image's size")


def apply_mask(values: np.ndarray, keep: np.ndarray | None, fill: float = np.nan) -> np.ndarray:
    """`values` (H, W) with `fill` (NaN: invalid) where `keep` is False; unchanged when keep is None."""
    if keep is None:
        return values
    return np.where(keep, values, np.asarray(fill, dtype=values.dtype))
