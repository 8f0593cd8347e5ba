"""ccnext_core.stereo.rectify: maps from K, D, R, P; round trip raw -> rectified; caching; refusals."""

import cv2
import numpy as np
import pytest

from ccnext_core.errors import CalibrationError
from ccnext_core.stereo.geometry import CameraInfoData
from ccnext_core.stereo.rectify import Rectifier, rectification_maps, rectified_info, unrectified_reasons

W, H = 320, 240
K = np.array([[300.0, 0.0, 161.3], [0.0, 298.0, 118.7], [0.0, 0.0, 1.0]])
D = (-0.28, 0.09, 0.0008, -0.0005, -0.012)   # KITTI-like barrel distortion
ANGLE = 0.03                                  # rad, raw -> rectified rotation about y


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _raw_info(model: str = "plumb_bob", d: tuple = D) -> CameraInfoData:
    p = np.array([[280.0, 0.0, 160.0, -280.0 * 0.12], [0.0, 280.0, 120.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    return CameraInfoData(W, H, K, p, _rotation_y(ANGLE), d, model)


def _smooth_texture() -> np.ndarray:
    """(H, W, 3) uint8: low-frequency pattern, so two bilinear resamplings change it little."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    grey = 128 + 60 * np.sin(x / 9.0) * np.cos(y / 11.0) + 40 * np.sin((x + y) / 23.0)
    return np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _distort(rectified: np.ndarray, info: CameraInfoData) -> np.ndarray:
    """The raw image a camera with `info` would take of the scene `rectified` shows (the inverse map)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    raw_px = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
    where = cv2.undistortPoints(raw_px, info.k, np.array(info.d), R=info.r, P=info.p[:, :3],
                                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9))
    where = where.reshape(H, W, 2).astype(np.float32)
    return cv2.remap(rectified, where[..., 0], where[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def test_round_trip_recovers_the_rectified_image():
    info = _raw_info()
    scene = _smooth_texture()
    raw = _distort(scene, info)
    assert np.abs(raw.astype(int) - scene.astype(int)).mean() > 10   # the distortion is not negligible
    back = Rectifier().rectify(raw, info)
    assert back.shape == scene.shape and back.dtype == np.uint8
    inner = (slice(30, H - 30), slice(30, W - 30))    # away from the black borders of both resamplings
    error = np.abs(back[inner].astype(int) - scene[inner].astype(int))
    assert error.mean() < 1.5 and np.percentile(error, 99) < 6


def test_maps_send_a_known_point_to_its_raw_pixel():
    info = _raw_info()
    map_x, map_y = rectification_maps(info)
    assert map_x.shape == map_y.shape == (H, W) and map_x.dtype == np.float32
    # Rectified pixel (200, 90) -> ray -> R^T into the raw camera -> distort with K, D.
    ray = np.linalg.inv(info.p[:, :3]) @ np.array([200.0, 90.0, 1.0])
    raw_ray = info.r.T @ ray
    expected, _ = cv2.projectPoints(raw_ray[None], np.zeros(3), np.zeros(3), info.k, np.array(info.d))
    assert (map_x[90, 200], map_y[90, 200]) == pytest.approx(tuple(expected.ravel()), abs=1e-3)


def test_rectified_camera_is_identity():
    info = _raw_info()
    rect = rectified_info(info)
    assert unrectified_reasons(rect) == []
    assert np.array_equal(rect.k, info.p[:, :3]) and np.array_equal(rect.p, info.p)
    map_x, map_y = rectification_maps(rect)
    v, u = np.mgrid[0:H, 0:W]
    assert np.abs(map_x - u).max() < 1e-3 and np.abs(map_y - v).max() < 1e-3


def test_unrectified_reasons_name_distortion_and_rotation():
    reasons = unrectified_reasons(_raw_info())
    assert len(reasons) == 2 and "distortion" in reasons[0] and "R is not the identity" in reasons[1]
    no_distortion = CameraInfoData(W, H, K, _raw_info().p, _rotation_y(ANGLE), (0.0,) * 5)
    assert unrectified_reasons(no_distortion) == ["R is not the identity"]


def test_fisheye_model_round_trip_point():
    d = (0.05, -0.01, 0.002, -0.0003)
    info = _raw_info("equidistant", d)
    map_x, map_y = rectification_maps(info)
    ray = info.r.T @ np.linalg.inv(info.p[:, :3]) @ np.array([100.0, 150.0, 1.0])
    expected, _ = cv2.fisheye.projectPoints(ray[None, None], np.zeros(3), np.zeros(3), info.k, np.array(d))
    assert (map_x[150, 100], map_y[150, 100]) == pytest.approx(tuple(expected.ravel()), abs=1e-2)


def test_maps_are_cached_per_calibration():
    rectifier = Rectifier(kept=2)
    info = _raw_info()
    first = rectifier.maps(info)
    assert rectifier.maps(_raw_info()) is first   # equal calibration, new object: same maps
    other = CameraInfoData(W, H, K, info.p, np.eye(3), D)
    assert rectifier.maps(other) is not first and rectifier.cached == 2
    rectifier.maps(CameraInfoData(W, H, K, info.p, np.eye(3), ()))
    assert rectifier.cached == 2


@pytest.mark.parametrize(("info", "message"), [
    (_raw_info("unknown_model"), "not supported"),
    (_raw_info("plumb_bob", (0.1, 0.2, 0.3)), "needs 4, 5, 8, 12 or 14"),
    (_raw_info("equidistant", D), "needs 4 coefficients"),
    (CameraInfoData(W, H, K, np.zeros((3, 4)), np.eye(3), D), "P has no rectified camera matrix"),
])
def test_unusable_calibrations_are_refused(info, message):
    with pytest.raises(CalibrationError, match=message):
        rectification_maps(info)


def test_image_size_must_match_the_calibration():
    with pytest.raises(CalibrationError, match="camera_info is 320x240 but the image is 100x50"):
        Rectifier().rectify(np.zeros((50, 100, 3), np.uint8), _raw_info())


def _kitti_raw_camera(text: str, camera: int) -> CameraInfoData:
    """Raw camera `camera` of a KITTI calib_cam_to_cam.txt, as a ROS driver would publish it."""
    records = {}
    for line in text.splitlines():
        key, _, values = line.partition(":")
        try:
            records[key.strip()] = [float(v) for v in values.split()]
        except ValueError:
            continue
    width, height = (int(v) for v in records[f"S_{camera:02d}"])
    return CameraInfoData(width, height, records[f"K_{camera:02d}"], records[f"P_rect_{camera:02d}"],
                          records[f"R_rect_{camera:02d}"], tuple(records[f"D_{camera:02d}"]))


def test_kitti_raw_calibration_round_trip_and_baseline(shared_dir):
    from ccnext_core.stereo.geometry import StereoCamera

    text = (shared_dir / "data" / "kitti_calib" / "2011_09_26" / "calib_cam_to_cam.txt").read_text()
    left, right = _kitti_raw_camera(text, 2), _kitti_raw_camera(text, 3)
    assert (left.width, left.height) == (1392, 512) and len(unrectified_reasons(left)) == 2
    rectifier = Rectifier()
    y, x = np.mgrid[0:512, 0:1392].astype(np.float64)
    grey = 128 + 60 * np.sin(x / 13.0) * np.cos(y / 17.0) + 40 * np.sin((x + y) / 29.0)
    scene = np.repeat(np.clip(grey, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    for info in (left, right):
        v, u = np.mgrid[0:512, 0:1392].astype(np.float64)
        raw_px = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
        where = cv2.undistortPoints(raw_px, info.k, np.array(info.d), R=info.r, P=info.p[:, :3],
                                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9))
        where = where.reshape(512, 1392, 2).astype(np.float32)
        raw = cv2.remap(scene, where[..., 0], where[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        back = rectifier.rectify(raw, info)
        # KITTI's rectified crop (1242x375 from the top left), away from its border.
        error = np.abs(back[40:335, 40:1200].astype(int) - scene[40:335, 40:1200].astype(int))
        assert error.mean() < 1.5 and np.percentile(error, 99) < 6
    camera = StereoCamera.from_camera_infos(rectified_info(left), rectified_info(right))
    expected = (44.85728 + 339.5242) / 721.5377           # P_rect_02 / P_rect_03 x-offsets
    assert camera.baseline == pytest.approx(expected, rel=1e-4) and camera.fx == pytest.approx(721.5377)
