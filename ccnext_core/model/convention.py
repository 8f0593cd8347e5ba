"""From the network's sigmoid to disparity in pixels, under the convention the network was trained with.

Training (reference, monodepth2 style) maps the sigmoid to inverse depth in *training units*,
``scaled = 1/max_depth + (1/min_depth - 1/max_depth) * sigma``, and warps the other view with a
virtual baseline ``virtual_baseline`` (training units) and KITTI-normalised intrinsics
``fx = fx_normalised * width``. The disparity the network was thereby taught to produce is

    disparity_px = virtual_baseline * fx_normalised * width * scaled

for an image ``width`` px wide. Disparity is what the network actually measures (a pixel shift between
the views), so it transfers to any rectified camera: metric depth = fx_real * baseline_real / disparity
(``ccnext_core.stereo.geometry``). On KITTI (fx_real / width = 0.58, baseline 0.54 m) this is the reference's
rule depth_m = 5.4 / scaled; on other cameras it stays physically meaningful where x5.4 does not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch

ArrayLike = TypeVar("ArrayLike", np.ndarray, torch.Tensor, float)


@dataclass(frozen=True)
class DisparityConvention:
    """How the sigmoid was trained. Depths and baseline in training units (metres up to one scale factor);
    ``fx_normalised`` = fx / image width of the training intrinsics."""

    min_depth: float = 0.1
    max_depth: float = 100.0
    virtual_baseline: float = 0.1
    fx_normalised: float = 0.58

    def __post_init__(self) -> None:
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if not (self.virtual_baseline > 0 and self.fx_normalised > 0):
            raise ValueError(f"virtual_baseline and fx_normalised must be > 0: {self}")

    def disparity_range(self, width: int) -> tuple[float, float]:
        """(smallest, largest) disparity px the sigmoid can express at this image width."""
        scale = self.virtual_baseline * self.fx_normalised * width
        return scale / self.max_depth, scale / self.min_depth


def sigmoid_to_inverse_depth(sigma: ArrayLike, convention: DisparityConvention) -> ArrayLike:
    """The reference's ``scaled`` inverse depth (1 / training units), same shape and type as ``sigma``."""
    low = 1.0 / convention.max_depth
    return low + (1.0 / convention.min_depth - low) * sigma


def sigmoid_to_disparity(sigma: ArrayLike, width: int, convention: DisparityConvention) -> ArrayLike:
    """sigma in (0, 1), any shape (numpy, torch or float) -> disparity px for an image ``width`` px wide.

    ``width`` is the width of the image the disparity refers to (resize sigma to that size first: the
    value is a fraction of the width, so a sigma map may be resized like an image).
    """
    if width <= 0:
        raise ValueError(f"width must be > 0, got {width}")
    scale = convention.virtual_baseline * convention.fx_normalised * width
    return scale * sigmoid_to_inverse_depth(sigma, convention)


def disparity_to_sigmoid(disparity: ArrayLike, width: int, convention: DisparityConvention) -> ArrayLike:
    """Inverse of ``sigmoid_to_disparity``; values outside ``disparity_range(width)`` leave (0, 1)."""
    if width <= 0:
        raise ValueError(f"width must be > 0, got {width}")
    scaled = disparity / (convention.virtual_baseline * convention.fx_normalised * width)
    low = 1.0 / convention.max_depth
    return (scaled - low) / (1.0 / convention.min_depth - low)
