"""Differentiable horizontal warping of one rectified view into the other from pixel disparity.

Sign convention (rectified pair, disparity ``d >= 0`` in pixels of the *target* view):

* target = left camera, source = right camera: the left image at ``(u, v)`` sees the right image at
  ``(u - d, v)`` -> ``direction = +1``;
* target = right camera, source = left camera: the right image at ``(u, v)`` sees the left image at
  ``(u + d, v)`` -> ``direction = -1``.

Flip augmentation (REFERENCE_FACTS 1.5): both images are mirrored horizontally *without* being
swapped, and the reference negates the sign of the stereo baseline. Mirroring maps column ``u`` to
``W - 1 - u``, so in mirrored coordinates the left image at ``u'`` sees the right image at ``u' + d``:
the warp direction flips, ``direction -> -direction``. :func:`warp_direction` encodes both rules.

The reference converts the sigmoid to depth, back-projects with ``K^-1``, applies the baseline
translation ``t_x = direction * -0.1`` and projects with ``K``; on a rectified pair that moves every
pixel horizontally by ``fx * t_x / depth`` pixels, which is exactly a shift by the disparity of
``convention.sigmoid_to_disparity`` (see losses.py and test_warping.py, which checks it numerically).
We sample with the geometrically exact ``align_corners=True`` pixel convention; the reference
normalises coordinates with ``/(W-1)`` but calls ``grid_sample`` with ``align_corners=False``, which
displaces its samples by up to half a pixel - a quirk we do not reproduce.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def warp_direction(target_is_left: torch.Tensor | bool, flipped: torch.Tensor | bool) -> torch.Tensor:
    """+1 / -1 warp direction (float tensor, shape of the broadcast inputs) for a target view.

    ``target_is_left``: the target image is the left camera's; ``flipped``: the pair was mirrored.
    """
    left = torch.as_tensor(target_is_left, dtype=torch.bool)
    flip = torch.as_tensor(flipped, dtype=torch.bool)
    return torch.where(left ^ flip, 1.0, -1.0)


def warp_horizontal(
    source: torch.Tensor, disparity: torch.Tensor, direction: torch.Tensor | float = 1.0
) -> torch.Tensor:
    """Sample ``source`` at ``(u - direction * d, v)`` for every target pixel ``(u, v)``.

    source: (B,C,H,W) image of the other view; disparity: (B,1,H,W) px in the target view;
    direction: +1 / -1 scalar or (B,) tensor (see the module docstring). Returns (B,C,H,W), the source
    image seen from the target view. Samples outside the image repeat the border (as the reference).
    """
    if source.dim() != 4 or disparity.dim() != 4 or disparity.shape[1] != 1:
        raise ValueError(f"expected source (B,C,H,W) and disparity (B,1,H,W), got {tuple(source.shape)} "
                         f"and {tuple(disparity.shape)}")
    b, _, h, w = source.shape
    if disparity.shape[0] != b or disparity.shape[2:] != (h, w):
        raise ValueError(f"disparity {tuple(disparity.shape)} does not match source {tuple(source.shape)}")
    direction = torch.as_tensor(direction, dtype=disparity.dtype, device=disparity.device).reshape(-1, 1, 1)
    u = torch.arange(w, dtype=disparity.dtype, device=disparity.device).view(1, 1, w)
    v = torch.arange(h, dtype=disparity.dtype, device=disparity.device).view(1, h, 1)
    x = u - direction * disparity[:, 0]
    grid_x = 2.0 * x / max(w - 1, 1) - 1.0
    grid_y = (2.0 * v / max(h - 1, 1) - 1.0).expand(b, h, w)
    grid = torch.stack((grid_x, grid_y), dim=-1)
    return F.grid_sample(source, grid.to(source.dtype), mode="bilinear", padding_mode="border",
                         align_corners=True)
