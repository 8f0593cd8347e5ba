"""KITTI calibration readers: embedded snippets with the real numbers, the real files in ../shared, errors."""

import numpy as np
import pytest

from ccnext_core.errors import CalibrationError
from ccnext_core.stereo.calibration import (
    parse_kitti_cam_to_cam,
    parse_kitti_odometry_calib,
    read_kitti_cam_to_cam,
    read_kitti_odometry_calib,
)
from ccnext_core.stereo.geometry import StereoCamera

# Cameras 0, 2, 3 of KITTI raw 2011_09_26 (rectified records only, plus a non-numeric header line).
RAW = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_00: 1.242000e+03 3.750000e+02
P_rect_00: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 \
2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 2.163791e-01 \
0 0 1 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 \
-1.683901e-02 2.415116e-03 9.998553e-01
P_rect_03: 7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 \
0 0 1 2.729905e-03
""".replace("\\\n", "")

# KITTI odometry sequence 07 calib.txt, shortened numbers.
ODOMETRY = """P0: 7.070912e+02 0 6.018873e+02 0 0 7.070912e+02 1.831104e+02 0 0 0 1 0
P1: 7.070912e+02 0 6.018873e+02 -3.798145e+02 0 7.070912e+02 1.831104e+02 0 0 0 1 0
P2: 7.070912e+02 0 6.018873e+02 4.688783e+01 0 7.070912e+02 1.831104e+02 1.178601e-01 0 0 1 6.203223e-03
P3: 7.070912e+02 0 6.018873e+02 -3.334597e+02 0 7.070912e+02 1.831104e+02 1.930130e+00 0 0 1 3.318498e-03
Tr: 1 0 0 0 0 1 0 0 0 0 1 0
"""


def test_raw_colour_pair():
    left, right = parse_kitti_cam_to_cam(RAW)
    assert (left.width, left.height) == (1242, 375)
    assert left.p[0, 3] == pytest.approx(44.85728) and right.p[0, 3] == pytest.approx(-339.5242)
    np.testing.assert_array_equal(left.k, left.p[:, :3])
    assert left.r[0, 1] == pytest.approx(1.511453e-02)
    assert left.d == (0.0,) * 5
    cam = StereoCamera.from_camera_infos(left, right)
    assert cam.fx == pytest.approx(721.5377)
    assert cam.baseline == pytest.approx(0.5327, abs=1e-4)
    assert cam.doffs == 0.0


def test_raw_other_pair_and_size_override():
    left, right = parse_kitti_cam_to_cam(RAW, left=0, right=2, width=621, height=188)
    assert (left.width, left.height) == (621, 188)
    np.testing.assert_array_equal(left.r, np.eye(3))  # R_rect_00 not in the snippet
    # camera 2 sits 6.2 cm to the left of camera 0 (P_rect_02[0,3] > 0), so 0 -> 2 is not a left/right pair
    with pytest.raises(CalibrationError, match="swapped"):
        StereoCamera.from_camera_infos(left, right)


def test_odometry_colour_pair():
    left, right = parse_kitti_odometry_calib(ODOMETRY, width=1226, height=370)
    cam = StereoCamera.from_camera_infos(left, right)
    assert cam.fx == pytest.approx(707.0912)
    assert cam.baseline == pytest.approx((46.88783 + 333.4597) / 707.0912, rel=1e-9)
    assert cam.baseline == pytest.approx(0.5379, abs=1e-4)
    grey = StereoCamera.from_camera_infos(*parse_kitti_odometry_calib(ODOMETRY, 1226, 370, left=0, right=1))
    assert grey.baseline == pytest.approx(379.8145 / 707.0912)


def test_multi_line_records():
    text = """KITTI 2015 0005_10.

P_rect_02:
7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01
0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01
0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03

P_rect_03:
7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02
0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00
0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""
    left, right = parse_kitti_cam_to_cam(text, width=1242, height=375)
    assert left.p[2, 3] == pytest.approx(2.745884e-03)
    assert StereoCamera.from_camera_infos(left, right).baseline == pytest.approx(0.5327, abs=1e-4)
    # free text after a record ends it instead of being read as numbers
    with pytest.raises(CalibrationError, match="P_rect_02 has 4 values"):
        parse_kitti_cam_to_cam(text.replace("0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01", "note", 1),
                               width=1242, height=375)


@pytest.mark.parametrize(
    "text, kwargs, pattern",
    [
        (RAW.replace("P_rect_03", "P_rect_09"), {}, r"missing key P_rect_03 \(right camera 3\)"),
        (RAW.replace("S_rect_02", "X_rect_02"), {}, r"missing key S_rect_02 \(left camera 2 image size\)"),
        (RAW.replace("4.485728e+01 ", ""), {}, r"P_rect_02 has 11 values, expected 12 numbers"),
        (RAW.replace("S_rect_03: 1.242000e+03", "S_rect_03: wide"), {}, r"S_rect_03 has non-numeric values"),
        (RAW.replace("S_rect_02: 1.242000e+03", "S_rect_02: 0"), {}, r"S_rect_02: image size must be > 0"),
        (RAW, {"left": 2, "right": 2}, "left and right camera must differ"),
        (RAW, {"left": 4}, "KITTI camera index must be 0..3, got 4"),
        (RAW, {"width": 100}, "give both width and height"),
    ],
)
def test_raw_errors_name_file_and_key(text, kwargs, pattern):
    with pytest.raises(CalibrationError, match=f"my_calib.txt: {pattern}"):
        parse_kitti_cam_to_cam(text, source="my_calib.txt", **kwargs)


def test_odometry_errors():
    with pytest.raises(CalibrationError, match=r"calib.txt: missing key P3 \(right camera 3\)"):
        parse_kitti_odometry_calib(ODOMETRY.replace("P3:", "Q3:"), 1226, 370)
    with pytest.raises(CalibrationError, match="image size must be > 0"):
        parse_kitti_odometry_calib(ODOMETRY, 0, 370)


def test_unreadable_file(tmp_path):
    with pytest.raises(CalibrationError, match="nope.txt: cannot read calibration file"):
        read_kitti_cam_to_cam(tmp_path / "nope.txt")
    path = tmp_path / "calib.txt"
    path.write_text(ODOMETRY.replace("P2:", "P7:"))
    with pytest.raises(CalibrationError, match=f"{path}: missing key P2"):
        read_kitti_odometry_calib(path, 1226, 370)


def test_real_raw_calibration(shared_dir):
    path = shared_dir / "data/kitti_calib/2011_09_26/calib_cam_to_cam.txt"
    left, right = read_kitti_cam_to_cam(path)
    cam = StereoCamera.from_camera_infos(left, right)
    assert (cam.width, cam.height) == (1242, 375)
    assert cam.baseline == pytest.approx(0.5327, abs=1e-3)
    assert cam.fx == pytest.approx(721.5377)
    grey = StereoCamera.from_camera_infos(*read_kitti_cam_to_cam(path, left=0, right=1))
    assert grey.baseline == pytest.approx(0.5372, abs=1e-3)
    other = StereoCamera.from_camera_infos(
        *read_kitti_cam_to_cam(shared_dir / "data/kitti_calib/2011_09_28/calib_cam_to_cam.txt"))
    assert 0.5 < other.baseline < 0.56


def test_real_odometry_calibration(shared_dir):
    left, right = read_kitti_odometry_calib(shared_dir / "data/kitti_odometry_07/calib.txt", 1226, 370)
    cam = StereoCamera.from_camera_infos(left, right)
    assert cam.baseline == pytest.approx(0.5379, abs=1e-3)
    assert cam.fx == pytest.approx(707.0912)


def test_real_stereo2015_calibration(shared_dir):
    """Calib.txt of the KITTI 2015 sample has multi-line P_rect records and no S_rect."""
    path = shared_dir / "data/kitti_stereo2015_000005/Calib.txt"
    with pytest.raises(CalibrationError, match="missing key S_rect_02"):
        read_kitti_cam_to_cam(path)
    cam = StereoCamera.from_camera_infos(*read_kitti_cam_to_cam(path, width=1242, height=375))
    assert cam.baseline == pytest.approx(0.5327, abs=1e-3)
