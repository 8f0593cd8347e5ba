"""Training augmentation of a stereo pair (REFERENCE_FACTS 1.5).

* Colour jitter: brightness, contrast, saturation factors in [0.8, 1.2], hue shift in [-0.1, 0.1]
  (fraction of the colour circle), applied in a random order like torchvision's ColorJitter, with
  **one** set of parameters for both views, with probability 0.99.
* Horizontal flip with probability 0.5 of both images, **not** swapped: the caller negates the warp
  direction (``ccnext_core.training.warping.warp_direction``), the reference's baseline sign flip.

Images are (3, H, W) float tensors in [0, 1]. Randomness comes from a ``torch.Generator`` so a seeded
run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    """Paper/reference defaults; ``*_range`` are (low, high) multiplicative factors."""

    brightness_range: tuple[float, float] = (0.8, 1.2)
    contrast_range: tuple[float, float] = (0.8, 1.2)
    saturation_range: tuple[float, float] = (0.8, 1.2)
    hue_shift: float = 0.1
    jitter_probability: float = 0.99
    flip_probability: float = 0.5


@dataclass(frozen=True)
class JitterParams:
    """One draw of colour-jitter parameters; ``order`` is a permutation of (0 b, 1 c, 2 s, 3 h)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float
    order: tuple[int, ...]


def _uniform(low: float, high: float, generator: torch.Generator | None) -> float:
    return float(low + (high - low) * torch.rand((), generator=generator))


def draw_jitter(config: AugmentConfig, generator: torch.Generator | None = None) -> JitterParams:
    """Random jitter parameters within ``config``'s ranges."""
    return JitterParams(
        _uniform(*config.brightness_range, generator),
        _uniform(*config.contrast_range, generator),
        _uniform(*config.saturation_range, generator),
        _uniform(-config.hue_shift, config.hue_shift, generator),
        tuple(int(i) for i in torch.randperm(4, generator=generator)),
    )


def _grey(image: torch.Tensor) -> torch.Tensor:
    r, g, b = image.unbind(-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)


def _rgb_to_hsv(image: torch.Tensor) -> torch.Tensor:
    r, g, b = image.unbind(-3)
    maxc, _ = image.max(-3)
    minc, _ = image.min(-3)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    hue = torch.where(maxc == r, ((g - b) / safe) % 6, torch.where(maxc == g, (b - r) / safe + 2,
                                                                    (r - g) / safe + 4)) / 6
    hue = torch.where(delta > 0, hue, torch.zeros_like(hue))
    saturation = torch.where(maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)),
                             torch.zeros_like(maxc))
    return torch.stack((hue, saturation, maxc), -3)


def _hsv_to_rgb(image: torch.Tensor) -> torch.Tensor:
    h, s, v = image.unbind(-3)
    k = torch.stack([(5 + 6 * h) % 6, (3 + 6 * h) % 6, (1 + 6 * h) % 6], -3)
    return v.unsqueeze(-3) - (v * s).unsqueeze(-3) * torch.clamp(torch.minimum(k, 4 - k), 0, 1)


def shift_hue(image: torch.Tensor, shift: float) -> torch.Tensor:
    """Rotate the hue of (..., 3, H, W) RGB in [0,1] by ``shift`` (fraction of a turn)."""
    hsv = _rgb_to_hsv(image)
    hsv = torch.stack(((hsv[..., 0, :, :] + shift) % 1.0, hsv[..., 1, :, :], hsv[..., 2, :, :]), -3)
    return _hsv_to_rgb(hsv)


def apply_jitter(image: torch.Tensor, params: JitterParams) -> torch.Tensor:
    """Colour jitter of (..., 3, H, W) RGB in [0,1]; results clamped to [0, 1] after each step."""
    for step in params.order:
        if step == 0:
            image = image * params.brightness
        elif step == 1:
            mean = _grey(image).mean((-3, -2, -1), keepdim=True)
            image = mean + params.contrast * (image - mean)
        elif step == 2:
            grey = _grey(image)
            image = grey + params.saturation * (image - grey)
        else:
            image = shift_hue(image, params.hue)
        image = image.clamp(0.0, 1.0)
    return image


@dataclass(frozen=True)
class AugmentedPair:
    """The augmented views (3, H, W) and whether they were mirrored (the warp direction flips)."""

    first: torch.Tensor
    second: torch.Tensor
    flipped: bool


def augment_pair(first: torch.Tensor, second: torch.Tensor, config: AugmentConfig,
                 generator: torch.Generator | None = None) -> AugmentedPair:
    """Jitter both views with one parameter draw (p ``jitter_probability``); mirror both
    (p ``flip_probability``)."""
    if float(torch.rand((), generator=generator)) < config.jitter_probability:
        params = draw_jitter(config, generator)
        jittered = apply_jitter(torch.stack((first, second)), params)
        first, second = jittered[0], jittered[1]
    flipped = float(torch.rand((), generator=generator)) < config.flip_probability
    if flipped:
        first, second = first.flip(-1), second.flip(-1)
    return AugmentedPair(first, second, flipped)


def resize_image(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(..., C, h, w) float -> (..., C, height, width), antialiased bilinear (the reference: PIL LANCZOS)."""
    if image.shape[-2:] == (height, width):
        return image
    batched = image if image.dim() == 4 else image.unsqueeze(0)
    out = F.interpolate(batched, size=(height, width), mode="bilinear", align_corners=False, antialias=True)
    return out if image.dim() == 4 else out[0]
