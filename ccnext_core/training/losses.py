"""Self-supervised stereo losses of CCNeXt (paper Eq. 3-5, REFERENCE_FACTS 1.4), each written once.

All images are (B,3,H,W) float in [0,1]; per-pixel error maps are (B,1,H,W).

Sigmoid -> warp: the reference turns the sigmoid ``sigma`` into depth ``1 / (a*sigma + b)``
(``a = 1/min_depth - 1/max_depth``, ``b = 1/max_depth``), back-projects with ``K^-1``, translates by
the virtual baseline ``t_x`` and projects with ``K = fx_normalised * W``. A pixel at depth ``z`` moves
by ``fx * t_x / z = W * fx_normalised * virtual_baseline * (a*sigma + b)`` pixels, which is
``convention.sigmoid_to_disparity(sigma, W, convention)``; so warping horizontally by that disparity is
the reference's reprojection (checked numerically in test_warping.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ccnext_core.model.convention import DisparityConvention, sigmoid_to_disparity

from .warping import warp_horizontal

SSIM_WEIGHT = 0.85
SMOOTHNESS_WEIGHT = 1e-3
TIE_BREAK_STD = 1e-5
_C1 = 0.01**2
_C2 = 0.03**2


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM (B,C,H,W) of two images, 3x3 mean window, reflection padding; 1 where equal."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    denominator = (mu_x**2 + mu_y**2 + _C1) * (sigma_x + sigma_y + _C2)
    return numerator / denominator


def photometric_error(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 3: ``0.85 * clamp((1 - SSIM)/2, 0, 1) + 0.15 * |pred - target|``, channel mean -> (B,1,H,W)."""
    l1 = (prediction - target).abs().mean(1, keepdim=True)
    dssim = ((1 - ssim(prediction, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return SSIM_WEIGHT * dssim + (1 - SSIM_WEIGHT) * l1


Generators = torch.Generator | Sequence[torch.Generator] | None


def tie_break_noise(like: torch.Tensor, generator: Generators = None) -> torch.Tensor:
    """Standard normal noise shaped like ``like`` (B,...): from the global RNG (None), one CPU
    generator, or one CPU generator per sample (a sample's draws then do not depend on its batch)."""
    if generator is None:
        return torch.randn(like.shape, dtype=like.dtype, device=like.device)
    if isinstance(generator, torch.Generator):
        return torch.randn(like.shape, generator=generator, dtype=like.dtype).to(like.device)
    if len(generator) != like.shape[0]:
        raise ValueError(f"need one generator per sample: {len(generator)} for a batch of {like.shape[0]}")
    return torch.stack([torch.randn(like.shape[1:], generator=g, dtype=like.dtype) for g in generator]
                       ).to(like.device)


def automask(
    reprojection_error: torch.Tensor,
    identity_error: torch.Tensor,
    tie_break_std: float = TIE_BREAK_STD,
    generator: Generators = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2 auto-masking: per-pixel minimum of the reprojection and identity errors.

    identity_error: (B,1,H,W) error of the *unwarped* other view against the target; a tiny Gaussian
    (std ``tie_break_std``, drawn by :func:`tie_break_noise`; 0 disables it) breaks ties as the
    reference does. Returns ``(min_error (B,1,H,W), identity_selected (B,1,H,W) bool)``.
    """
    if tie_break_std > 0:
        identity_error = identity_error + tie_break_std * tie_break_noise(identity_error, generator)
    identity_selected = identity_error < reprojection_error
    return torch.minimum(identity_error, reprojection_error), identity_selected


def smoothness(disparity: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Eq. 4 edge-aware smoothness (scalar) of mean-normalised ``disparity`` (B,1,h,w).

    ``image``: (B,3,h,w) at the same size. Returns ``mean|dx d*| exp(-|dx I|) + mean|dy d*| exp(-|dy I|)``
    with ``d* = d / mean(d)`` per image.
    """
    normalised = disparity / (disparity.mean((2, 3), keepdim=True) + 1e-7)
    grad_dx = (normalised[:, :, :, :-1] - normalised[:, :, :, 1:]).abs()
    grad_dy = (normalised[:, :, :-1, :] - normalised[:, :, 1:, :]).abs()
    grad_ix = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    grad_iy = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (grad_dx * torch.exp(-grad_ix)).mean() + (grad_dy * torch.exp(-grad_iy)).mean()


def downsample(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Image at a pyramid scale: antialiased bilinear (the reference uses PIL LANCZOS on the data side)."""
    if image.shape[-2:] == (height, width):
        return image
    return F.interpolate(image, size=(height, width), mode="bilinear", align_corners=False, antialias=True)


@dataclass(frozen=True)
class ViewLoss:
    """Loss terms of one target view, summed over scales (scalars)."""

    photometric: torch.Tensor
    smoothness: torch.Tensor


def view_loss(
    sigmas: dict[int, torch.Tensor],
    target: torch.Tensor,
    source: torch.Tensor,
    direction: torch.Tensor | float,
    convention: DisparityConvention,
    tie_break_std: float = TIE_BREAK_STD,
    generator: Generators = None,
) -> ViewLoss:
    """Photometric (auto-masked, full resolution) and smoothness (native scale) terms of one view.

    sigmas: {scale: (B,1,H/2^s,W/2^s) sigmoid} for the target view; target/source: (B,3,H,W);
    direction: +1/-1 per sample (warping.py). Each scale is upsampled bilinearly to (H,W) before the
    sigmoid -> disparity conversion and the warp, as in the reference.
    """
    h, w = target.shape[-2:]
    identity = photometric_error(source, target)
    photometric = target.new_zeros(())
    smooth = target.new_zeros(())
    for sigma in sigmas.values():
        full = sigma if sigma.shape[-2:] == (h, w) else F.interpolate(
            sigma, size=(h, w), mode="bilinear", align_corners=False)
        disparity = sigmoid_to_disparity(full, w, convention)
        warped = warp_horizontal(source, disparity, direction)
        minimum, _ = automask(photometric_error(warped, target), identity, tie_break_std, generator)
        photometric = photometric + minimum.mean()
        smooth = smooth + smoothness(sigma, downsample(target, *sigma.shape[-2:]))
    return ViewLoss(photometric, smooth)


@dataclass(frozen=True)
class StereoLoss:
    """Eq. 5 total and its parts, each already divided by ``2 * number_of_scales``."""

    total: torch.Tensor
    photometric: torch.Tensor
    smoothness: torch.Tensor
    supervised: torch.Tensor | None = None


def stereo_loss(
    sigmas_first: dict[int, torch.Tensor],
    sigmas_second: dict[int, torch.Tensor],
    first: torch.Tensor,
    second: torch.Tensor,
    direction: torch.Tensor | float,
    convention: DisparityConvention,
    smoothness_weight: float = SMOOTHNESS_WEIGHT,
    tie_break_std: float = TIE_BREAK_STD,
    generator: Generators = None,
) -> StereoLoss:
    """Eq. 5 for the dual decoder: both views, all scales, divided by ``2 * m``.

    first/second: (B,3,H,W) the network's first and second input (frame 0 and "s");
    sigmas_first / sigmas_second: the dual decoder's outputs for each; direction: +1/-1 (scalar or (B,))
    warp direction of the *first* view (the second view warps the opposite way).
    """
    direction = torch.as_tensor(direction, dtype=first.dtype, device=first.device)
    a = view_loss(sigmas_first, first, second, direction, convention, tie_break_std, generator)
    b = view_loss(sigmas_second, second, first, -direction, convention, tie_break_std, generator)
    norm = 2 * len(sigmas_first)
    photometric = (a.photometric + b.photometric) / norm
    smooth = (a.smoothness + b.smoothness) / norm
    return StereoLoss(photometric + smoothness_weight * smooth, photometric, smooth)


def supervised_disparity_loss(sigmas: dict[int, torch.Tensor], gt_disparity: torch.Tensor,
                              convention: DisparityConvention) -> torch.Tensor:
    """The project's own supervised term (not in the paper), for data with exact ground truth.

    Mean over scales of the mean ``|d_pred - d_gt| / W`` over pixels with finite, positive ground
    truth: disparity as a fraction of the image width, so the weight does not depend on the training
    size. sigmas: {scale: (B,1,H/2^s,W/2^s)}, upsampled bilinearly like the photometric term;
    gt_disparity: (B,1,H,W) px (NaN = none). 0 when no pixel has ground truth.
    """
    h, w = gt_disparity.shape[-2:]
    valid = torch.isfinite(gt_disparity) & (gt_disparity > 0)
    if not valid.any():
        return gt_disparity.new_zeros(())
    gt = torch.where(valid, gt_disparity, torch.zeros_like(gt_disparity))
    total = gt.new_zeros(())
    for sigma in sigmas.values():
        full = sigma if sigma.shape[-2:] == (h, w) else F.interpolate(
            sigma, size=(h, w), mode="bilinear", align_corners=False)
        error = (sigmoid_to_disparity(full, w, convention) - gt).abs() / w
        total = total + error[valid].mean()
    return total / len(sigmas)
