"""Calibration health checks (ccnext_core.stereo.calibration_health): shared KITTI pairs pass; the same pair
with the right image shifted down 3 px, and broken camera_infos, fail with the figure and the cause."""

import numpy as np
import pytest

from ccnext_core.stereo.calibration import parse_kitti_cam_to_cam, read_kitti_odometry_calib
from ccnext_core.stereo.calibration_health import check_calibration, row_offset
from ccnext_core.stereo.geometry import StereoCamera


def _shifted_down(image, px):
    """The image moved down by `px` rows (top rows repeated): content at row y appears at y + px."""
    return np.ascontiguousarray(np.concatenate([np.repeat(image[:1], px, axis=0), image[:-px]], axis=0))


def _kitti_2015(shared_dir):
    from ccnext_core.evaluation.evaluate import read_rgb

    data = shared_dir / "data" / "kitti_stereo2015_000005"
    left, right = read_rgb(data / "stereo_left.png"), read_rgb(data / "stereo_right.png")
    infos = parse_kitti_cam_to_cam((data / "Calib.txt").read_text(), width=left.shape[1],
                                   height=left.shape[0])
    return left, right, infos


def _kitti_odometry(shared_dir):
    from ccnext_core.evaluation.evaluate import read_rgb

    data = shared_dir / "data" / "kitti_odometry_07"
    left, right = read_rgb(data / "image_2" / "000168.png"), read_rgb(data / "image_3" / "000168.png")
    infos = read_kitti_odometry_calib(data / "calib.txt", left.shape[1], left.shape[0])
    return left, right, infos


@pytest.mark.parametrize("load", [_kitti_2015, _kitti_odometry])
def test_kitti_pairs_are_healthy_and_a_3px_shift_is_warned(shared_dir, load):
    left, right, (left_info, right_info) = load(shared_dir)
    size = (left.shape[1], left.shape[0])
    health = check_calibration(left_info, right_info, size, left, right)
    assert health.ok, health.summary()
    assert health.check("baseline").figure.startswith(("0.5327", "0.5379"))
    assert abs(row_offset(left, right).median_px) < 0.5

    shifted = check_calibration(left_info, right_info, size, left, _shifted_down(right, 3))
    assert not shifted.ok and [c.name for c in shifted.checks if not c.ok] == ["rows"]
    offset = row_offset(left, _shifted_down(right, 3))
    assert 2.5 < offset.median_px < 3.5 and offset.matches >= 50
    assert shifted.problems[0].startswith("rows differ by 3.")
    assert "the pair is not rectified or the calibration is stale" in shifted.problems[0]


def _rig(**changes):
    camera = StereoCamera(fx=700.0, fy=700.0, cx=620.0, cy=180.0, baseline=0.12, doffs=0.0,
                          width=1240, height=370)
    return camera.left_info(), camera.right_info()


def _with_p(info, **entries):
    from dataclasses import replace

    p = info.p.copy()
    for name, value in entries.items():
        p[{"tx": (0, 3), "fx": (0, 0), "fy": (1, 1), "cy": (1, 2)}[name]] = value
    return replace(info, p=p)


def test_baseline_sign_range_and_zero():
    left, right = _rig()
    assert check_calibration(left, right, (1240, 370)).ok
    cases = {
        0.0: "baseline 0 m",                       # rtabmap_ros #404: Tx left unset
        +700.0 * 0.12: "wrong sign",               # P_right[0,3] = +fx * B: swapped
        -0.12: "looks like -B in metres",          # Tx without fx
        -700.0 * 120.0: "millimetres",             # B in mm
    }
    for tx, cause in cases.items():
        health = check_calibration(left, _with_p(right, tx=tx), (1240, 370))
        assert not health.ok and health.check("baseline").problem, tx
        assert cause in health.check("baseline").problem, health.summary()
    # the baseline parameter replaces the P matrices' baseline
    assert check_calibration(left, _with_p(right, tx=0.0), (1240, 370), baseline=0.12).ok
    assert not check_calibration(left, right, (1240, 370), baseline=12.0).ok


def test_intrinsics_within_half_a_percent_and_sizes():
    left, right = _rig()
    assert check_calibration(left, _with_p(right, fx=700.0 * 1.004), (1240, 370)).check("intrinsics").ok
    for name, value in (("fx", 700.0 * 1.01), ("fy", 690.0), ("cy", 181.0)):
        health = check_calibration(left, _with_p(right, **{name: value}), (1240, 370))
        problem = health.check("intrinsics").problem
        assert not health.ok and f"differ in {name} by" in problem, health.summary()
    health = check_calibration(left, right, (620, 185))
    assert not health.ok and "left camera_info is 1240x370 and right camera_info is 1240x370 but the " \
        "images are 620x185" in health.check("size").problem


def test_rows_check_without_texture_is_not_a_failure():
    left, right = _rig()
    blank = np.full((370, 1240, 3), 128, np.uint8)
    health = check_calibration(left, right, (1240, 370), blank, blank)
    assert health.ok and health.check("rows").figure.startswith("not checked")
