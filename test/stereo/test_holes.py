"""Hole filling along rows: the farther side wins, run length and searched-area limits, confidence cap."""

import numpy as np
import pytest

from ccnext_core.stereo.holes import (
    AGREE_PX,
    AGREE_RELATIVE,
    FILLED_CONFIDENCE_MAX,
    OCCLUSION_SLACK_PX,
    fill_holes,
    filled_confidence,
)

NAN = np.nan


def _row(*values):
    return np.array([values], dtype=np.float32)


def test_an_occlusion_shaped_hole_takes_the_farther_left_side():
    # far surface (5 px) on the left, nearer object (9 px) on the right, run 4 px = the jump: the band
    # the right camera cannot see, background.
    far, near = 5.0, 9.0
    out = fill_holes(_row(far, far, NAN, NAN, NAN, NAN, near, near), max_px=8)
    assert np.array_equal(out.disparity[0, 2:6], [far] * 4)          # never the nearer (larger) one
    assert out.filled[0].tolist() == [False, False, True, True, True, True, False, False]
    assert out.source_column[0, 2:6].tolist() == [1] * 4             # the far side's adjacent column
    assert not out.interpolated.any()
    assert np.allclose(out.jump[0, 2:6], near - far) and np.isnan(out.jump[0, 0])


def test_an_occlusion_band_may_be_longer_than_the_jump_by_the_slack_only():
    jump = 4.0
    within = _row(5.0, *([NAN] * (4 + OCCLUSION_SLACK_PX)), 5.0 + jump)
    assert fill_holes(within, max_px=16).filled[0, 1:-1].all()
    beyond = _row(5.0, *([NAN] * (5 + OCCLUSION_SLACK_PX)), 5.0 + jump)
    assert not fill_holes(beyond, max_px=16).filled.any()


def test_a_hole_much_longer_than_the_jump_stays_invalid():
    # 12 px between 5 and 9 px: far more than a 4 px occlusion band; part of it is the nearer object
    row = _row(5.0, *([NAN] * 12), 9.0)
    out = fill_holes(row, max_px=16)
    assert not out.filled.any() and np.isnan(out.disparity[0, 1:13]).all()


def test_a_hole_with_the_nearer_side_on_the_left_stays_invalid():
    # a nearer object's right edge hides nothing from the right camera: no occlusion, unknown surface
    out = fill_holes(_row(9.0, NAN, NAN, NAN, NAN, 5.0), max_px=8)
    assert not out.filled.any() and np.isnan(out.disparity[0, 1:5]).all()


@pytest.mark.parametrize("sides", [(10.0, 12.0), (12.0, 10.0), (2.0, 2.8)])
def test_agreeing_sides_are_interpolated_linearly(sides):
    a, b = sides          # within max(AGREE_PX, AGREE_RELATIVE * farther): one (slanted) surface
    assert abs(a - b) <= max(AGREE_PX, AGREE_RELATIVE * min(a, b))
    out = fill_holes(_row(a, NAN, NAN, NAN, b), max_px=3)
    assert np.allclose(out.disparity[0, 1:4], [a + (b - a) * t for t in (0.25, 0.5, 0.75)])
    assert out.interpolated[0].tolist() == [False, True, True, True, False]
    assert out.source_column[0, 1:4].tolist() == [0 if a <= b else 4] * 3   # the farther side


def test_sides_just_outside_the_agreement_tolerance_are_not_interpolated():
    out = fill_holes(_row(10.0, NAN, NAN, 13.5), max_px=3)          # 3.5 px > 0.3 * 10: two surfaces
    assert out.filled[0, 1:3].all() and not out.interpolated.any()  # occlusion-shaped: far side
    assert np.array_equal(out.disparity[0, 1:3], [10.0, 10.0])
    reverse = fill_holes(_row(13.5, NAN, NAN, 10.0), max_px=3)
    assert not reverse.filled.any()


def test_only_runs_up_to_max_px_with_both_sides_are_filled():
    row = _row(NAN, 4.0, NAN, NAN, 4.0, NAN, NAN, NAN, 6.0, NAN)
    out = fill_holes(row, max_px=2)
    assert out.filled[0].tolist() == [False, False, True, True, False, False, False, False, False, False]
    assert np.isnan(out.disparity[0, [0, 5, 6, 7, 9]]).all()          # open ends and the 3-px run stay
    assert fill_holes(row, max_px=3).filled[0, 5:8].all()
    off = fill_holes(row, max_px=0)
    assert not off.filled.any() and np.array_equal(off.disparity, row, equal_nan=True)


def test_unsearched_margin_is_neither_filled_nor_a_side():
    row = _row(3.0, NAN, NAN, 3.0, NAN, 3.0)
    out = fill_holes(row, max_px=4, first_column=2)
    # column 0 lies in the margin: the run 1-2 has no side there; column 4 is filled from 3 and 5.
    assert out.filled[0].tolist() == [False, False, False, False, True, False]
    assert out.disparity[0, 0] == 3.0 and np.isnan(out.disparity[0, 1:3]).all()


def test_rows_are_independent_and_the_input_is_not_changed():
    disparity = np.array([[2.0, NAN, 2.0], [NAN, NAN, NAN]], dtype=np.float32)
    before = disparity.copy()
    out = fill_holes(disparity, max_px=5)
    assert out.filled.tolist() == [[False, True, False], [False, False, False]]
    assert np.array_equal(disparity, before, equal_nan=True)


def test_filled_confidence_is_capped_and_follows_the_farther_side():
    # column 1: sides 2.0 / 2.5 agree (interpolated); columns 3-4: an occlusion band left of 6.0
    out = fill_holes(_row(2.0, NAN, 2.5, NAN, NAN, 6.0), max_px=2)
    assert out.source_column[0].tolist() == [-1, 0, -1, 2, 2, -1]
    confidence = filled_confidence(np.array([[1.0, 0.0, 0.2, 0.0, 0.0, 0.9]], np.float32), out)
    assert confidence[0, 1] == pytest.approx(FILLED_CONFIDENCE_MAX)   # source 1.0, capped at 0.5
    assert confidence[0, 3:5].tolist() == pytest.approx([0.2, 0.2])   # source 0.2 stays 0.2
    assert confidence[0, [0, 2, 5]].tolist() == pytest.approx([1.0, 0.2, 0.9])   # matched ones unchanged


def test_kitti_2015_000005_meets_the_filling_goals(shared_dir):
    """Issue 19's goal at fill_holes_max_px 64 on KITTI 2015 000005 (sgbm, config/kitti.yaml): at least
    half of the holes in the searched area filled, AbsRel on filled pixels <= 2x that on matched ones.
    Measured (as scripts/bench_depth_filters.py): 51.3 % filled, 0.0789 vs 0.0455 = 1.74x."""
    cv2 = pytest.importorskip("cv2")
    from pathlib import Path

    from ccnext_core.stereo.calibration import read_kitti_cam_to_cam
    from ccnext_core.stereo.geometry import StereoCamera
    from ccnext_core.stereo.sgbm import SgbmMatcher
    from ccnext_ros.params import load_params_file

    root = shared_dir / "data" / "kitti_stereo2015_000005"
    left, right = (cv2.cvtColor(cv2.imread(str(root / f"stereo_{s}.png")), cv2.COLOR_BGR2RGB)
                   for s in ("left", "right"))
    gt = cv2.imread(str(root / "gt_disparity.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
    config = load_params_file(Path(__file__).resolve().parents[2] / "config" / "kitti.yaml")
    matcher = SgbmMatcher(config.backend.sgbm)
    first = matcher.config.min_disparity + matcher.config.disparity_range
    disparity = matcher.compute(left, right)
    filled = fill_holes(disparity, 64, first)
    infos = read_kitti_cam_to_cam(root / "Calib.txt", width=gt.shape[1], height=gt.shape[0])
    camera = StereoCamera.from_camera_infos(*infos)
    before, after = (camera.disparity_to_depth(d, config.min_depth, config.max_depth)
                     for d in (disparity, filled.disparity))
    searched = np.zeros(gt.shape, dtype=bool)
    searched[:, first:] = True
    hole = searched & ~np.isfinite(before)
    new = hole & np.isfinite(after)
    share = new.sum() / hole.sum()
    truth = np.where(gt > 0, camera.fx * camera.baseline / np.maximum(gt, 1e-6), np.nan)

    def abs_rel(mask):
        m = mask & np.isfinite(truth) & np.isfinite(after)
        return np.mean(np.abs(after[m] - truth[m]) / truth[m])

    ratio = abs_rel(new) / abs_rel(searched & ~hole)
    print(f"KITTI 2015 000005 fill 64: {share:.1%} of holes filled, AbsRel filled/matched {ratio:.2f}x")
    assert share >= 0.5 and ratio <= 2.0
