"""Left-right confidence, the mirrored-pair tricks and flip post-processing
(ccnext_core.stereo.confidence)."""

import numpy as np
import pytest

from ccnext_core.evaluation.metrics import depth_metrics
from ccnext_core.scenes.sample import SceneConfig, render_frame
from ccnext_core.stereo.confidence import (
    lr_confidence,
    matcher_lr_confidence,
    mirror,
    mirrored_prediction,
    occlusion_mask,
    post_process_disparity,
    right_view_disparity,
    validity_confidence,
    warp_right_to_left,
)
from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher


def _layered_disparities(width=64, height=4, background=4.0, foreground=12.0, span=(30, 40)):
    """A fronto-parallel foreground strip before a background: exact left and right disparities."""
    left = np.full((height, width), background)
    left[:, span[0]:span[1]] = foreground
    right = np.full((height, width), background)
    # The foreground's left pixels u land at x = u - foreground in the right view, over the background.
    right[:, span[0] - int(foreground):span[1] - int(foreground)] = foreground
    return left, right


def test_warp_samples_the_right_disparity_where_each_left_pixel_lands():
    left, right = _layered_disparities()
    right = right + np.arange(64)[None, :] * 0.01   # distinguishable columns
    warped = warp_right_to_left(right, left)
    u = 50
    assert warped[0, u] == pytest.approx(right[0, u - 4])
    half = np.full_like(left, 2.5)
    assert warp_right_to_left(right, half)[0, u] == pytest.approx(0.5 * (right[0, 47] + right[0, 48]))
    assert np.all(np.isnan(warped[:, :4]))          # lands left of the right image


def test_lr_confidence_is_one_where_visible_and_zero_where_occluded():
    left, right = _layered_disparities()
    confidence = lr_confidence(left, right)
    occluded = occlusion_mask(left)
    # Background columns just left of the strip (22..29 land on 18..25, covered by the strip at 18..27).
    assert occluded[0, 22:30].sum() >= 6 and occluded[0, :4].all()
    assert np.all(confidence[~occluded] == 1.0)
    assert np.all(confidence[occluded] < 1e-6)
    assert lr_confidence(left, right + 1.0)[0, 50] == pytest.approx(0.5)    # 1 px off = tolerance
    assert lr_confidence(left, right + 2.0)[0, 50] == pytest.approx(1 / 16)
    with pytest.raises(ValueError):
        lr_confidence(left, right, tolerance_px=0.0)


def test_right_view_disparity_from_the_mirrored_swapped_pair():
    rng = np.random.default_rng(3)
    texture = rng.integers(0, 256, size=(48, 160, 3), dtype=np.uint8)
    left, right = texture, np.ascontiguousarray(np.roll(texture, -10, axis=1))   # right[x] = left[x + 10]
    sgbm = SgbmMatcher(SgbmConfig(disparity_range=32, correlation_window_size=5))
    right_disparity = right_view_disparity(sgbm.compute, left, right)
    # Right pixels whose match lies in the left image (x + 10 < W), away from the wrapped columns.
    inner = right_disparity[:, 10:130]
    assert np.nanmedian(inner) == pytest.approx(10.0, abs=0.25)
    assert np.isfinite(inner).mean() > 0.9


def test_mirrored_prediction_undoes_its_mirror():
    left = np.arange(24, dtype=np.uint8).reshape(2, 12)
    right = left[::-1].copy()
    seen = []

    def matcher(a, b):
        seen.append((a, b))
        return a.astype(np.float32)

    assert np.array_equal(mirrored_prediction(matcher, left, right), left)
    assert np.array_equal(seen[0][0], mirror(left)) and np.array_equal(seen[0][1], mirror(right))


def test_post_process_takes_the_mirrored_prediction_at_the_left_border():
    width = 100
    plain, flipped = np.full((3, width), 10.0), np.full((3, width), 20.0)
    out = post_process_disparity(plain, flipped)
    assert np.allclose(out[:, :5], 20.0)       # left 5 %: mirrored only
    assert np.allclose(out[:, -5:], 10.0)      # right 5 %: plain only
    assert np.allclose(out[:, 20:80], 15.0)    # middle: mean
    plain[0, 50] = np.nan
    assert post_process_disparity(plain, flipped)[0, 50] == 20.0


@pytest.fixture(scope="module")
def rendered():
    """One frame of the generated street scene at half size with exact depth (about 1 s)."""
    config = SceneConfig(width=320, height=96, fx=180.385, fy=180.385, cx=158.25, cy=45.5, supersample=1)
    frame = render_frame(config, 6)
    return config, frame


def test_confidence_is_low_in_occlusions_and_masking_lowers_abs_rel(rendered):
    config, frame = rendered
    gt_disparity = config.fx * config.baseline / frame.depth.astype(np.float64)
    in_view = np.arange(config.width)[None, :] - gt_disparity >= 0
    hidden = occlusion_mask(gt_disparity, margin_px=1.0) & in_view    # covered by >= 1 px
    visible = ~occlusion_mask(gt_disparity)                           # edge pixels in neither set
    # sgbm with its own filters relaxed, so occlusions come back as (wrong) matches.
    sgbm = SgbmConfig(disparity_range=64, correlation_window_size=5, uniqueness_ratio=0.0, speckle_size=0,
                      disp12_max_diff=1000)
    raw = SgbmMatcher(sgbm)
    disparity = raw.compute(frame.left, frame.right)
    searched = np.isfinite(disparity)          # sgbm's unsearched left margin is NaN already
    assert (hidden & searched).sum() >= 50
    confidence = matcher_lr_confidence(raw.compute, frame.left, frame.right, disparity,
                                       pad_px=sgbm.min_disparity + sgbm.disparity_range)
    assert confidence.min() >= 0.0 and confidence.max() <= 1.0
    assert confidence[hidden & searched].mean() < 0.4
    assert confidence[visible & searched].mean() > 0.9

    depth = config.fx * config.baseline / disparity
    gt = frame.depth.astype(np.float64)
    valid = searched & (depth > 0)
    kept = valid & (confidence >= 0.5)
    everything = depth_metrics(gt[valid], depth[valid])["abs_rel"]
    masked = depth_metrics(gt[kept], depth[kept])["abs_rel"]
    assert masked < 0.8 * everything
    assert kept.sum() > 0.9 * valid.sum()      # not bought by throwing most pixels away
    # Without the padding the right view's last columns have no match: confidence 0 there.
    unpadded = matcher_lr_confidence(raw.compute, frame.left, frame.right, disparity)
    assert unpadded[visible & searched].mean() < confidence[visible & searched].mean() - 0.1


def test_validity_confidence_marks_what_the_matcher_kept():
    disparity = np.array([[np.nan, 3.0], [0.5, np.nan]], np.float32)
    assert validity_confidence(disparity).tolist() == [[0.0, 1.0], [1.0, 0.0]]


@pytest.mark.slow
def test_masking_low_confidence_lowers_sgbm_errors_on_real_kitti(shared_dir):
    """KITTI Stereo 2015 frame 000005 (sparse LiDAR disparity ground truth), sgbm at its defaults."""
    from ccnext_core.evaluation.evaluate import read_ground_truth
    from ccnext_core.stereo.images import read_rgb

    data = shared_dir / "data" / "kitti_stereo2015_000005"
    left, right = read_rgb(data / "stereo_left.png"), read_rgb(data / "stereo_right.png")
    gt = read_ground_truth(data / "gt_disparity.png")
    config = SgbmConfig(disparity_range=128, correlation_window_size=5)
    sgbm = SgbmMatcher(config)
    disparity = sgbm.compute(left, right)
    confidence = matcher_lr_confidence(sgbm.compute, left, right, disparity,
                                       pad_px=config.min_disparity + config.disparity_range)
    valid = np.isfinite(disparity) & np.isfinite(gt)
    kept = valid & (confidence >= 0.5)
    error = np.abs(disparity - gt)

    def d1(mask):
        return np.mean((error[mask] > 3.0) & (error[mask] > 0.05 * gt[mask]))

    print(f"KITTI 000005 sgbm: D1 {d1(valid):.4f} -> {d1(kept):.4f} keeping {kept.sum() / valid.sum():.3f}")
    assert d1(kept) < 0.75 * d1(valid)
    assert error[kept].mean() < 0.9 * error[valid].mean()
    assert kept.sum() > 0.8 * valid.sum()
