"""Sigmoid -> disparity under the training convention, against the reference's x5.4 KITTI rule."""

import numpy as np
import pytest
import torch

from ccnext_core.model.convention import (
    DisparityConvention,
    disparity_to_sigmoid,
    sigmoid_to_disparity,
    sigmoid_to_inverse_depth,
)

SIGMA = np.linspace(0.0, 1.0, 101)


def _reference_kitti_depth(sigma):
    """layers.disp_to_depth(sigma, 0.1, 100) then x5.4 (evaluate_kitti_model.py)."""
    scaled = 1 / 100 + (1 / 0.1 - 1 / 100) * sigma
    return 5.4 / scaled


def test_inverse_depth_is_the_reference_scaled_disparity():
    conv = DisparityConvention()
    assert np.allclose(sigmoid_to_inverse_depth(SIGMA, conv), 0.01 + 9.99 * SIGMA)


@pytest.mark.parametrize("width", [640, 1242, 1280])
def test_kitti_like_camera_reproduces_reference_rule(width):
    conv = DisparityConvention()
    fx, baseline = 0.58 * width, 0.54  # the reference's KITTI normalisation and baseline
    depth = fx * baseline / sigmoid_to_disparity(SIGMA, width, conv)
    assert np.allclose(depth, _reference_kitti_depth(SIGMA), rtol=1e-12)


def test_real_kitti_intrinsics_agree_with_reference_rule():
    # KITTI raw camera 2 (2011_09_26): fx = 721.5377 px at width 1242, baseline 0.5327 m.
    width, fx, baseline = 1242, 721.5377, 0.5327
    depth = fx * baseline / sigmoid_to_disparity(SIGMA, width, DisparityConvention())
    ratio = depth / _reference_kitti_depth(SIGMA)
    # The x5.4 rule assumes fx = 0.58 W and B = 0.54; the exact ratio is (fx / 0.58 W) * (B / 0.54).
    assert np.allclose(ratio, (fx / (0.58 * width)) * (baseline / 0.54), rtol=1e-12)
    assert np.all(np.abs(ratio - 1) < 0.015)


def test_disparity_scales_with_width_and_is_monotone():
    conv = DisparityConvention()
    d640, d1280 = sigmoid_to_disparity(SIGMA, 640, conv), sigmoid_to_disparity(SIGMA, 1280, conv)
    assert np.allclose(d1280, 2 * d640)
    assert np.all(np.diff(d640) > 0)
    low, high = conv.disparity_range(1280)
    assert np.isclose(d1280[0], low) and np.isclose(d1280[-1], high)
    assert np.isclose(high, 0.1 * 0.58 * 1280 / 0.1)


def test_round_trip_numpy_torch_and_float():
    conv = DisparityConvention(min_depth=0.5, max_depth=80.0, virtual_baseline=0.2, fx_normalised=0.7)
    back = disparity_to_sigmoid(sigmoid_to_disparity(SIGMA, 512, conv), 512, conv)
    assert np.allclose(back, SIGMA)
    t = torch.rand(2, 1, 4, 8, dtype=torch.float64)
    out = sigmoid_to_disparity(t, 512, conv)
    assert isinstance(out, torch.Tensor) and out.shape == t.shape
    assert torch.allclose(disparity_to_sigmoid(out, 512, conv), t)
    assert isinstance(sigmoid_to_disparity(0.5, 100, conv), float)


def test_invalid_conventions_and_widths():
    with pytest.raises(ValueError):
        DisparityConvention(min_depth=10.0, max_depth=1.0)
    with pytest.raises(ValueError):
        DisparityConvention(virtual_baseline=0.0)
    with pytest.raises(ValueError):
        sigmoid_to_disparity(SIGMA, 0, DisparityConvention())
