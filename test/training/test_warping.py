"""Horizontal warping: geometry against ground truth, sign conventions, reference equivalence."""

import numpy as np
import pytest
import torch
from training_scene import layered_pair, to_tensor

from ccnext_core.model.convention import DisparityConvention, sigmoid_to_disparity
from ccnext_core.training.warping import warp_direction, warp_horizontal


def test_right_warped_with_true_disparity_reproduces_left_where_visible():
    scene = layered_pair(seed=1)
    left, right = to_tensor(scene["left"]), to_tensor(scene["right"])
    disparity = torch.from_numpy(scene["disparity"])[None, None]
    warped = warp_horizontal(right, disparity, 1.0)
    visible = torch.from_numpy(scene["visible"])
    error = (warped - left).abs().amax(1)[0]
    assert visible.float().mean() > 0.8
    assert error[visible].max() < 1e-5
    # The occluded strip is not reproduced, so the check above is not vacuous.
    assert error[~visible].max() > 0.05
    # The wrong direction does not reproduce it.
    assert (warp_horizontal(right, disparity, -1.0) - left).abs().amax(1)[0][visible].mean() > 0.05


def test_left_warped_into_right_view_uses_opposite_direction():
    ramp = torch.linspace(0, 1, 50).expand(1, 3, 8, 50).contiguous()
    shifted = warp_horizontal(ramp, torch.full((1, 1, 8, 50), 2.5), -1.0)
    # direction -1 samples the source at u + d; a linear ramp is interpolated exactly.
    step = 1 / 49
    assert torch.allclose(shifted[..., :40], ramp[..., :40] + 2.5 * step, atol=1e-6)


def test_flip_convention_mirrors_the_warp():
    scene = layered_pair(seed=2)
    left, right = to_tensor(scene["left"]), to_tensor(scene["right"])
    disparity = torch.from_numpy(scene["disparity"])[None, None]
    direction = warp_direction(True, True)
    assert direction.item() == -1.0 and warp_direction(False, True).item() == 1.0
    assert warp_direction(True, False).item() == 1.0 and warp_direction(False, False).item() == -1.0
    flipped = warp_horizontal(right.flip(-1), disparity.flip(-1), direction)
    visible = torch.from_numpy(scene["visible"]).flip(-1)
    assert (flipped - left.flip(-1)).abs().amax(1)[0][visible].max() < 1e-5


def test_per_sample_directions():
    scene = layered_pair(seed=3)
    left, right = to_tensor(scene["left"]), to_tensor(scene["right"])
    disparity = torch.from_numpy(scene["disparity"])[None, None]
    source = torch.cat([right, right.flip(-1)])
    out = warp_horizontal(source, torch.cat([disparity, disparity.flip(-1)]), torch.tensor([1.0, -1.0]))
    visible = torch.from_numpy(scene["visible"])
    assert (out[0] - left[0]).abs().amax(0)[visible].max() < 1e-5
    assert (out[1] - left[0].flip(-1)).abs().amax(0)[visible.flip(-1)].max() < 1e-5


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="disparity"):
        warp_horizontal(torch.zeros(1, 3, 4, 5), torch.zeros(1, 1, 4, 6))


def reference_reprojection_x(sigma: torch.Tensor, convention: DisparityConvention, t_x: float):
    """The reference's path, written out: sigmoid -> depth -> back-project -> translate -> project (px x)."""
    _, _, h, w = sigma.shape
    a = 1 / convention.min_depth - 1 / convention.max_depth
    depth = 1 / (a * sigma + 1 / convention.max_depth)
    k = torch.tensor([[convention.fx_normalised * w, 0, 0.5 * w], [0, 1.92 * h, 0.5 * h], [0, 0, 1.0]],
                     dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                          indexing="ij")
    pixels = torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=torch.float64)])
    points = torch.linalg.inv(k) @ pixels * depth.flatten()
    points = points + torch.tensor([[t_x], [0.0], [0.0]], dtype=torch.float64)
    projected = k @ points
    return (projected[0] / projected[2]).reshape(h, w)


def test_sigmoid_disparity_warp_equals_reference_reprojection():
    convention = DisparityConvention()
    generator = torch.Generator().manual_seed(0)
    sigma = torch.rand(1, 1, 12, 40, generator=generator, dtype=torch.float64) * 0.98 + 0.01
    disparity = sigmoid_to_disparity(sigma, 40, convention)
    u = torch.arange(40, dtype=torch.float64).expand(12, 40)
    # Frame 0 = left: the reference's translation is -virtual_baseline; it lands at u - d.
    x_left = reference_reprojection_x(sigma, convention, -convention.virtual_baseline)
    np.testing.assert_allclose((u - disparity[0, 0]).numpy(), x_left.numpy(), rtol=0, atol=1e-9)
    x_right = reference_reprojection_x(sigma, convention, convention.virtual_baseline)
    np.testing.assert_allclose((u + disparity[0, 0]).numpy(), x_right.numpy(), rtol=0, atol=1e-9)
