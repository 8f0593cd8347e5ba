"""SGBM backend: known synthetic disparity, invalid pixels, config validation, a real KITTI pair."""

import cv2
import numpy as np
import pytest

from ccnext_core.errors import ModelInputError
from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher


def shifted_pair(shift=24, height=64, width=192, seed=0):
    """Random texture; right(u) = left(u + shift), i.e. every left pixel has disparity ``shift``."""
    rng = np.random.default_rng(seed)
    texture = rng.integers(0, 256, size=(height, width + shift)).astype(np.uint8)
    texture = cv2.GaussianBlur(texture, (3, 3), 0.7)
    grey_left, grey_right = texture[:, :width], texture[:, shift:shift + width]
    return np.repeat(grey_left[..., None], 3, axis=2), np.repeat(grey_right[..., None], 3, axis=2)


def test_recovers_a_constant_disparity():
    left, right = shifted_pair()
    matcher = SgbmMatcher()
    assert matcher.name == "sgbm"
    disparity = matcher.compute(left, right)
    assert disparity.shape == (64, 192) and disparity.dtype == np.float32
    # columns left of the search range cannot be matched: NaN, never 0
    config = matcher.config
    assert np.isnan(disparity[:, : config.min_disparity + config.disparity_range - 1]).all()
    window = config.correlation_window_size // 2
    inner = disparity[window:-window, config.disparity_range + window:]
    assert np.mean(np.abs(inner - 24) <= 1) >= 0.95
    assert np.nanmin(disparity) > 0


def test_grey_and_rgb_inputs_agree():
    left, right = shifted_pair(shift=17, seed=1)
    matcher = SgbmMatcher(SgbmConfig(correlation_window_size=5, disparity_range=32))
    from_rgb = matcher.compute(left, right)
    from_grey = matcher.compute(left[..., 0], right[..., 0])
    np.testing.assert_array_equal(from_rgb, from_grey)
    inner = from_rgb[4:-4, 40:]
    assert np.mean(np.abs(inner - 17) <= 1) >= 0.95


def test_unmatchable_region_is_nan():
    """Left pixels 104..164 see, in the right image, texture unrelated to theirs: no valid match."""
    left, right = shifted_pair()
    right[:, 80:140] = np.random.default_rng(5).integers(0, 256, size=(64, 60, 1)).astype(np.uint8)
    disparity = SgbmMatcher().compute(left, right)
    assert np.isnan(disparity[8:-8, 112:156]).mean() > 0.9
    assert np.isfinite(disparity[8:-8, 70:96]).mean() > 0.95


def test_input_errors():
    left, right = shifted_pair()
    matcher = SgbmMatcher()
    with pytest.raises(ModelInputError, match="differ in size"):
        matcher.compute(left, right[:, :-1])
    with pytest.raises(ModelInputError, match="left image must be uint8, got float32"):
        matcher.compute(left.astype(np.float32), right)
    with pytest.raises(ModelInputError, match=r"right image must be \(H, W\) or \(H, W, 3\)"):
        matcher.compute(left, np.zeros((64, 192, 4), np.uint8))


def test_defaults_are_stereo_image_procs():
    c = SgbmConfig()
    assert (c.min_disparity, c.disparity_range, c.correlation_window_size) == (0, 64, 15)
    assert c.uniqueness_ratio == 15.0
    assert (c.speckle_size, c.speckle_range, c.disp12_max_diff, c.p1, c.p2) == (100, 4, 0, 200.0, 400.0)
    assert (c.full_dp, c.prefilter_cap) == (False, 31)
    SgbmMatcher(SgbmConfig(full_dp=True, min_disparity=-16))  # other valid corners construct


@pytest.mark.parametrize(
    "changes, pattern",
    [
        ({"disparity_range": 40}, "disparity_range must be a multiple of 16"),
        ({"disparity_range": 0}, "disparity_range must be a multiple of 16"),
        ({"correlation_window_size": 8}, "correlation_window_size must be odd"),
        ({"correlation_window_size": 2.5}, "correlation_window_size must be an integer"),
        ({"uniqueness_ratio": 101.0}, "uniqueness_ratio must be in"),
        ({"speckle_size": -1}, "speckle_size must be >= 0"),
        ({"p1": 500.0}, r"p2 must be >= p1 \(500.0\)"),
        ({"p1": -1.0, "p2": -1.0}, "p1 must be >= 0"),
        ({"prefilter_cap": 0}, "prefilter_cap must be in"),
        ({"min_disparity": 5000}, "min_disparity must be in"),
        ({"full_dp": "yes"}, "full_dp must be a bool"),
        ({"p2": float("nan")}, "p2 must be a finite number"),
    ],
)
def test_invalid_config_rejected(changes, pattern):
    with pytest.raises(ValueError, match=pattern):
        SgbmConfig(**changes)


def test_kitti_2015_pair(shared_dir):
    """KITTI Stereo 2015 training pair 000005 against its sparse ground truth.

    Measured with this config (disparity_range 128 since the GT reaches 101 px): estimates on
    62.5 % of GT pixels, D1 7.3 % and EPE 1.61 px on those; the bounds leave margin.
    """
    root = shared_dir / "data/kitti_stereo2015_000005"
    left = cv2.cvtColor(cv2.imread(str(root / "stereo_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(root / "stereo_right.png")), cv2.COLOR_BGR2RGB)
    gt_raw = cv2.imread(str(root / "gt_disparity.png"), cv2.IMREAD_UNCHANGED)
    assert gt_raw.dtype == np.uint16 and gt_raw.shape == left.shape[:2]
    gt, has_gt = gt_raw.astype(np.float32) / 256.0, gt_raw > 0
    disparity = SgbmMatcher(SgbmConfig(disparity_range=128)).compute(left, right)
    scored = has_gt & np.isfinite(disparity)
    error = np.abs(disparity - gt)[scored]
    density = scored.sum() / has_gt.sum()
    d1 = np.mean((error > 3.0) & (error > 0.05 * gt[scored]))
    epe = error.mean()
    print(f"KITTI 2015 000005, SGBM disparity_range 128: estimates on {density:.1%} of GT pixels, "
          f"D1 {d1:.2%}, EPE {epe:.3f} px on those")
    assert density > 0.5, density
    assert d1 < 0.12, d1
    assert epe < 2.5, epe
