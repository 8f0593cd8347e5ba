"""Stereo augmentation: one jitter draw for both views, flips without swapping, determinism."""

import torch

from ccnext_core.training.augment import (
    AugmentConfig,
    JitterParams,
    apply_jitter,
    augment_pair,
    draw_jitter,
    resize_image,
    shift_hue,
)


def rand_image(seed, h=8, w=12):
    return torch.rand(3, h, w, generator=torch.Generator().manual_seed(seed))


def test_hue_rotation_and_roundtrip():
    image = rand_image(0)
    assert torch.allclose(shift_hue(image, 0.0), image, atol=1e-5)
    assert torch.allclose(shift_hue(shift_hue(image, 0.07), -0.07), image, atol=1e-5)
    red = torch.zeros(3, 2, 2)
    red[0] = 1.0
    green = shift_hue(red, 1 / 3)
    assert torch.allclose(green[:, 0, 0], torch.tensor([0.0, 1.0, 0.0]), atol=1e-5)


def test_jitter_factors():
    image = torch.full((3, 4, 4), 0.4)
    brighter = apply_jitter(image, JitterParams(1.2, 1.0, 1.0, 0.0, (0, 1, 2, 3)))
    assert torch.allclose(brighter, torch.full_like(image, 0.48))
    # Contrast and saturation leave a uniform grey image unchanged.
    unchanged = apply_jitter(image, JitterParams(1.0, 0.8, 1.2, 0.0, (1, 2, 0, 3)))
    assert torch.allclose(unchanged, image, atol=1e-6)
    params = draw_jitter(AugmentConfig(), torch.Generator().manual_seed(3))
    for factor in (params.brightness, params.contrast, params.saturation):
        assert 0.8 <= factor <= 1.2
    assert -0.1 <= params.hue <= 0.1 and sorted(params.order) == [0, 1, 2, 3]


def test_one_parameter_draw_for_both_views_and_flip_without_swap():
    image = rand_image(1)
    config = AugmentConfig(jitter_probability=1.0, flip_probability=1.0)
    out = augment_pair(image, image.clone(), config, torch.Generator().manual_seed(0))
    assert out.flipped
    # Identical inputs stay identical: the same jitter applied to both.
    assert torch.equal(out.first, out.second)
    assert not torch.allclose(out.first, image.flip(-1))
    left, right = rand_image(2), rand_image(3)
    plain = augment_pair(left, right, AugmentConfig(jitter_probability=0.0, flip_probability=1.0))
    # Flipped in place: the first output is still the first input, mirrored.
    assert torch.equal(plain.first, left.flip(-1)) and torch.equal(plain.second, right.flip(-1))


def test_probabilities_and_determinism():
    config = AugmentConfig()
    image = rand_image(4)
    no_jitter = AugmentConfig(jitter_probability=0.0)
    flips = [augment_pair(image, image, no_jitter, torch.Generator().manual_seed(s)).flipped
             for s in range(400)]
    assert 0.4 < sum(flips) / 400 < 0.6
    a = augment_pair(image, image, config, torch.Generator().manual_seed(7))
    b = augment_pair(image, image, config, torch.Generator().manual_seed(7))
    assert torch.equal(a.first, b.first) and a.flipped == b.flipped
    never = AugmentConfig(jitter_probability=0.0, flip_probability=0.0)
    assert torch.equal(augment_pair(image, image, never).first, image)


def test_resize_image():
    image = rand_image(5, 16, 32)
    assert resize_image(image, 8, 16).shape == (3, 8, 16)
    assert resize_image(image[None], 8, 16).shape == (1, 3, 8, 16)
    constant = torch.full((3, 16, 32), 0.3)
    assert torch.allclose(resize_image(constant, 5, 7), torch.full((3, 5, 7), 0.3))
