"""Photometric error, SSIM, auto-masking, smoothness and the Eq. 5 total."""

import torch
from training_scene import layered_pair, to_tensor

from ccnext_core.model.convention import DisparityConvention, sigmoid_to_disparity
from ccnext_core.training.losses import (
    automask,
    photometric_error,
    smoothness,
    ssim,
    stereo_loss,
    view_loss,
)

CONVENTION = DisparityConvention()


def disparity_to_sigma(disparity: torch.Tensor, width: int) -> torch.Tensor:
    """Inverse of sigmoid_to_disparity (affine in sigma), derived from two evaluations of it."""
    zero = sigmoid_to_disparity(torch.zeros(1), width, CONVENTION)
    one = sigmoid_to_disparity(torch.ones(1), width, CONVENTION)
    return (disparity - zero) / (one - zero)


def test_ssim_of_identical_images_is_one_and_lower_otherwise():
    image = torch.rand(2, 3, 16, 20, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(ssim(image, image), torch.ones_like(image), atol=1e-5)
    assert ssim(image, image.roll(1, -1)).mean() < 0.9
    assert torch.allclose(photometric_error(image, image), torch.zeros(2, 1, 16, 20), atol=1e-6)


def test_photometric_error_weights():
    a = torch.full((1, 3, 8, 8), 0.2)
    b = torch.full((1, 3, 8, 8), 0.6)
    # Constant images: SSIM = (2*0.12 + C1) / (0.04 + 0.36 + C1), L1 = 0.4.
    c1 = 0.01**2
    s = (2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1)
    expected = 0.85 * (1 - s) / 2 + 0.15 * 0.4
    assert torch.allclose(photometric_error(a, b), torch.full((1, 1, 8, 8), expected), atol=2e-5)


def test_loss_at_true_disparity_is_lower_than_at_shifted_one():
    scene = layered_pair(seed=4, height=32, width=96)
    left, right = to_tensor(scene["left"]), to_tensor(scene["right"])
    disparity = torch.from_numpy(scene["disparity"])[None, None]
    losses = []
    for offset in (0.0, 1.5, -3.0):
        sigma = disparity_to_sigma(disparity + offset, 96)
        losses.append(view_loss({0: sigma}, left, right, 1.0, CONVENTION, tie_break_std=0).photometric)
    assert losses[0] < losses[1] and losses[0] < losses[2]


def test_smoothness_is_zero_for_constant_disparity_and_edge_aware():
    image = torch.rand(1, 3, 10, 12, generator=torch.Generator().manual_seed(1))
    assert smoothness(torch.full((1, 1, 10, 12), 0.3), image) == 0
    step = torch.zeros(1, 1, 10, 12)
    step[..., 6:] = 1.0
    step = step + 0.5
    flat = torch.zeros(1, 3, 10, 12)
    edge = flat.clone()
    edge[..., 6:] = 1.0
    # The same disparity edge costs less where the image has an edge too.
    assert smoothness(step, edge) < smoothness(step, flat)
    # Mean normalisation: scaling the disparity does not change the loss.
    assert torch.allclose(smoothness(step, flat), smoothness(3 * step, flat), rtol=1e-5)


def test_automask_selects_identity_where_views_are_identical():
    target = torch.rand(1, 3, 8, 10, generator=torch.Generator().manual_seed(2))
    source = target.clone()
    source[..., 5:] = 1 - source[..., 5:]
    identity = photometric_error(source, target)
    reprojection = torch.full_like(identity, 0.05)
    minimum, identity_selected = automask(reprojection, identity, generator=torch.Generator().manual_seed(0))
    # Columns 4 and 5 share a 3x3 SSIM window with both halves; away from them the choice is clear.
    assert identity_selected[..., :4].all()
    assert not identity_selected[..., 6:].any()
    assert torch.allclose(minimum[..., 6:], reprojection[..., 6:])
    assert minimum[..., :4].abs().max() < 1e-4


def test_stereo_loss_combines_both_views_over_scales():
    scene = layered_pair(seed=5, height=32, width=64)
    left, right = to_tensor(scene["left"]), to_tensor(scene["right"])
    sigma = disparity_to_sigma(torch.from_numpy(scene["disparity"])[None, None], 64)
    sigmas = {s: torch.nn.functional.interpolate(sigma, scale_factor=0.5**s, mode="bilinear")
              for s in range(4)}
    loss = stereo_loss(sigmas, sigmas, left, right, 1.0, CONVENTION, tie_break_std=0)
    first = view_loss(sigmas, left, right, 1.0, CONVENTION, tie_break_std=0)
    second = view_loss(sigmas, right, left, -1.0, CONVENTION, tie_break_std=0)
    expected = (first.photometric + second.photometric + 1e-3 * (first.smoothness + second.smoothness)) / 8
    assert torch.allclose(loss.total, expected)
    assert loss.total.requires_grad is False and loss.photometric > 0


def test_every_scale_gets_the_same_photometric_signal_for_the_same_field():
    # Guards the scale-0 path (no upsampling) against drifting from the others (detach, width, image):
    # a constant sigma map means the same full-resolution disparity at every scale, so the photometric
    # term and its gradient w.r.t. a uniform offset of the map (the sum of its gradient) must agree.
    scene = layered_pair(seed=2, height=32, width=64)
    left, right = to_tensor(scene["left"]), to_tensor(scene["right"])
    value = float(disparity_to_sigma(torch.tensor(5.3), 64))  # off-integer: no one-sided sampling gradient
    terms, offsets = [], []
    for scale in range(4):
        sigma = torch.full((1, 1, 32 >> scale, 64 >> scale), value, requires_grad=True)
        loss = view_loss({scale: sigma}, left, right, 1.0, CONVENTION, tie_break_std=0)
        loss.photometric.backward()
        terms.append(loss.photometric.detach())
        offsets.append(sigma.grad.sum())
    assert offsets[0].abs() > 0
    for scale in range(1, 4):
        assert torch.allclose(terms[scale], terms[0], atol=1e-6)
        assert torch.allclose(offsets[scale], offsets[0], rtol=1e-4, atol=1e-6)
