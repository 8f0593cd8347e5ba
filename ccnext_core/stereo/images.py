"""Image files and resampling shared by the backends, training and evaluation.

Every image here is ``(H, W, 3) uint8 RGB``. Sizes are given as ``width, height`` (OpenCV's order).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ccnext_core.errors import ImageEncodingError


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (grey images repeated to three channels);
    ImageEncodingError when OpenCV cannot read it."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageEncodingError(f"cannot read image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def resize_rgb(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """The network input: INTER_AREA when either side shrinks (no aliasing on textured scenes),
    bilinear when both grow; the array itself when the size already matches."""
    if (image.shape[1], image.shape[0]) == (width, height):
        return image
    shrinking = width < image.shape[1] or height < image.shape[0]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def resize_rgb_sharp(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Training crops: INTER_AREA when both sides shrink, Lanczos otherwise (keeps texture for the
    photometric loss); the array itself when the size already matches."""
    if (image.shape[1], image.shape[0]) == (width, height):
        return image
    shrinking = width < image.shape[1] and height < image.shape[0]
    method = cv2.INTER_AREA if shrinking else cv2.INTER_LANCZOS4
    return cv2.resize(image, (width, height), interpolation=method)
