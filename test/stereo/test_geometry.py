"""Rectified stereo geometry: baselines from real calibrations, validation, resizing, round trips."""

import math

import numpy as np
import pytest
import torch

from ccnext_core.errors import CalibrationError
from ccnext_core.stereo.geometry import (
    CameraInfoData,
    StereoCamera,
    depth_to_disparity,
    depth_to_points,
    disparity_to_depth,
    project_points,
    resize_disparity,
)

# KITTI raw 2011_09_26 calib_cam_to_cam.txt, colour cameras 2 and 3 (rectified, both relative to cam 0).
KITTI_P_RECT_02 = (
    "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
    "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03"
)
KITTI_P_RECT_03 = (
    "7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 "
    "2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03"
)


def info_from_p(p, width=1242, height=375, frame_id=""):
    p = np.array(p, dtype=np.float64).reshape(3, 4)
    return CameraInfoData(width=width, height=height, k=p[:, :3], p=p, frame_id=frame_id)


def kitti_infos():
    return (info_from_p([float(x) for x in KITTI_P_RECT_02.split()]),
            info_from_p([float(x) for x in KITTI_P_RECT_03.split()]))


def simple_rig(fx=500.0, fy=480.0, cx=319.5, cy=239.5, baseline=0.12, doffs=0.0, width=640, height=480):
    return StereoCamera(fx=fx, fy=fy, cx=cx, cy=cy, baseline=baseline, doffs=doffs,
                        width=width, height=height)


def pair_infos(fx=500.0, fy=500.0, cx=320.0, cy=240.0, baseline=0.1, width=640, height=480, cx_right=None):
    k_l = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    k_r = k_l.copy()
    if cx_right is not None:
        k_r[0, 2] = cx_right
    p_l = np.hstack([k_l, np.zeros((3, 1))])
    p_r = np.hstack([k_r, [[-fx * baseline], [0], [0]]])
    return (CameraInfoData(width, height, k_l, p_l), CameraInfoData(width, height, k_r, p_r))


def test_kitti_baseline_uses_both_projection_matrices():
    left, right = kitti_infos()
    cam = StereoCamera.from_camera_infos(left, right)
    assert cam.fx == pytest.approx(721.5377)
    assert cam.cx == pytest.approx(609.5593) and cam.cy == pytest.approx(172.854)
    assert cam.baseline == pytest.approx((44.85728 + 339.5242) / 721.5377, rel=1e-9)
    assert cam.baseline == pytest.approx(0.5327, abs=1e-4)
    # The shortcut -P_right[0,3]/fx is 0.4706 m: make sure that is not what we computed.
    assert abs(cam.baseline - 339.5242 / 721.5377) > 0.05
    assert cam.doffs == 0.0
    assert (cam.width, cam.height) == (1242, 375)
    # 10 m away -> disparity fx*B/Z = 38.44 px
    assert float(cam.depth_to_disparity(np.float64(10.0))) == pytest.approx(721.5377 * 0.53272 / 10, rel=1e-4)


def test_middlebury_doffs():
    fx, b = 3997.684, 0.193001
    left, right = pair_infos(fx=fx, fy=fx, cx=1176.728, cy=1011.728, baseline=b, width=2964, height=1988,
                             cx_right=1307.839)
    cam = StereoCamera.from_camera_infos(left, right)
    assert cam.doffs == pytest.approx(131.111, abs=1e-9)
    assert cam.baseline == pytest.approx(b, rel=1e-12)
    d = np.array([100.0, 200.0], dtype=np.float32)
    z = cam.disparity_to_depth(d)
    np.testing.assert_allclose(z, fx * b / (d + 131.111), rtol=1e-6)
    # disparity 0 is still in front of the rig when doffs > 0; -doffs is at infinity -> invalid
    assert np.isfinite(cam.disparity_to_depth(np.array([0.0]))[0])
    assert np.isnan(cam.disparity_to_depth(np.array([-131.111]))[0])


def test_baseline_override():
    left, right = kitti_infos()
    assert StereoCamera.from_camera_infos(left, right, baseline=0.3).baseline == 0.3
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(CalibrationError, match="baseline override"):
            StereoCamera.from_camera_infos(left, right, baseline=bad)


def test_fallback_to_k_when_p_is_zero_needs_explicit_baseline():
    left, right = pair_infos()
    left = CameraInfoData(left.width, left.height, left.k, np.zeros((3, 4)))
    cam = StereoCamera.from_camera_infos(left, right)
    assert cam.fx == 500.0 and cam.baseline == pytest.approx(0.1)
    right0 = CameraInfoData(right.width, right.height, right.k, np.zeros((3, 4)))
    with pytest.raises(CalibrationError, match="right camera_info: P is all zero"):
        StereoCamera.from_camera_infos(left, right0)
    assert StereoCamera.from_camera_infos(left, right0, baseline=0.2).baseline == 0.2


def _with(info, **changes):
    fields = dict(width=info.width, height=info.height, k=info.k.copy(), p=info.p.copy())
    fields.update(changes)
    return CameraInfoData(**fields)


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda l, r: (_with(l, p=np.where(np.eye(3, 4) * [[1], [0], [0]] > 0, 0.0, l.p)), r),
         r"left camera_info: fx must be > 0, got 0\.0"),
        (lambda l, r: (l, _with(r, p=np.where(np.eye(3, 4) * [[0], [1], [0]] > 0, -3.0, r.p))),
         r"right camera_info: fy must be > 0, got -3\.0"),
        (lambda l, r: (l, _with(r, p=r.p + np.eye(3, 4) * [[0.5], [0], [0]])), r"differ in fx"),
        (lambda l, r: (l, _with(r, p=r.p + np.eye(3, 4) * [[0], [0.5], [0]])), r"differ in fy"),
        (lambda l, r: (l, _with(r, p=r.p + np.array([[0, 0, 0, 0], [0, 0, 0.5, 0], [0, 0, 0, 0]]))),
         r"differ in cy"),
        (lambda l, r: (l, _with(r, width=320)), r"differ in image size: 640x480 vs 320x480"),
        (lambda l, r: (_with(l, height=0), _with(r, height=0)), r"left camera_info: image size must be > 0"),
        (lambda l, r: (l, _with(r, p=np.full((3, 4), np.nan))), r"right camera_info: P has non-finite"),
        (lambda l, r: (_with(l, k=np.full((3, 3), np.inf)), r), r"left camera_info: K has non-finite"),
        (lambda l, r: (r, l), r"look swapped"),
        (lambda l, r: (l, _with(r, p=l.p)), r"baseline is 0"),
    ],
    ids=["fx0", "fy-neg", "fx-differs", "fy-differs", "cy-differs", "size", "zero-size", "nan-p", "inf-k",
         "swapped", "zero-baseline"],
)
def test_calibration_errors_name_the_problem(make, pattern):
    left, right = pair_infos()
    bad_left, bad_right = make(left, right)
    with pytest.raises(CalibrationError, match=pattern):
        StereoCamera.from_camera_infos(bad_left, bad_right)


def test_small_cy_rounding_is_tolerated():
    left, right = pair_infos()
    right = _with(right, p=right.p + np.array([[0, 0, 0, 0], [0, 0, 1e-4, 0], [0, 0, 0, 0]]))
    assert StereoCamera.from_camera_infos(left, right).cy == 240.0


def test_stereo_camera_rejects_bad_numbers_directly():
    with pytest.raises(CalibrationError, match="fx"):
        simple_rig(fx=0.0)
    with pytest.raises(CalibrationError, match="baseline"):
        simple_rig(baseline=float("nan"))
    with pytest.raises(CalibrationError, match="cx"):
        simple_rig(cx=float("inf"))
    with pytest.raises(CalibrationError, match="width"):
        simple_rig(width=0)


def test_camera_info_shapes():
    info = CameraInfoData(10, 5, k=list(range(9)), p=list(range(12)))
    assert info.k.shape == (3, 3) and info.p.shape == (3, 4) and info.k[1, 0] == 3
    assert not info.k.flags.writeable
    np.testing.assert_array_equal(info.r, np.eye(3))
    assert info == CameraInfoData(10, 5, k=list(range(9)), p=list(range(12)))
    assert info != CameraInfoData(10, 5, k=list(range(9)), p=[0] * 12)
    with pytest.raises(CalibrationError, match="k must be 3x3"):
        CameraInfoData(10, 5, k=np.zeros(8), p=np.zeros(12))


def test_disparity_depth_round_trip_numpy():
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 190.0, size=(40, 60)).astype(np.float32)
    cam = simple_rig(doffs=3.5)
    z = cam.disparity_to_depth(d)
    assert z.dtype == np.float32 and z.shape == d.shape
    np.testing.assert_allclose(z, 500.0 * 0.12 / (d.astype(np.float64) + 3.5), rtol=1e-6)
    np.testing.assert_allclose(cam.depth_to_disparity(z), d, rtol=1e-5, atol=1e-4)
    assert disparity_to_depth(d.astype(np.float64), 500.0, 0.12).dtype == np.float64
    assert disparity_to_depth(np.array([4, 8]), 500.0, 0.12).dtype == np.float64


def test_invalid_disparity_and_depth_become_nan():
    d = np.array([np.nan, np.inf, -np.inf, 0.0, -2.0, 1.0, 60.0, 600.0], dtype=np.float32)
    z = disparity_to_depth(d, 600.0, 0.1, min_depth=0.5, max_depth=30.0)
    # Z: -, -, -, -, -, 60 (> max), 1.0, 0.1 (< min)
    expected = [np.nan] * 6 + [1.0, np.nan]
    np.testing.assert_array_equal(np.isnan(z), np.isnan(expected))
    assert z[6] == pytest.approx(1.0)
    zd = depth_to_disparity(np.array([np.nan, 0.0, -1.0, np.inf, 2.0]), 600.0, 0.1)
    np.testing.assert_array_equal(np.isnan(zd), [True, True, True, True, False])
    assert zd[4] == pytest.approx(30.0)
    with pytest.raises(CalibrationError):
        disparity_to_depth(d, 0.0, 0.1)


def test_torch_and_numpy_agree():
    rng = np.random.default_rng(1)
    d = rng.uniform(-5, 100, size=(2, 1, 8, 16)).astype(np.float32)
    d[0, 0, 0, :4] = np.nan
    z_np = disparity_to_depth(d, 721.5, 0.54, doffs=1.5, min_depth=1.0, max_depth=80.0)
    z_t = disparity_to_depth(torch.from_numpy(d), 721.5, 0.54, doffs=1.5, min_depth=1.0, max_depth=80.0)
    assert isinstance(z_t, torch.Tensor) and z_t.dtype == torch.float32
    np.testing.assert_allclose(z_t.numpy(), z_np, rtol=1e-6, equal_nan=True)
    assert np.isnan(z_np).any() and np.isfinite(z_np).any()
    back_np = depth_to_disparity(z_np, 721.5, 0.54, doffs=1.5)
    back_t = depth_to_disparity(z_t, 721.5, 0.54, doffs=1.5)
    np.testing.assert_allclose(back_t.numpy(), back_np, rtol=1e-6, equal_nan=True)
    # gradients flow through the valid entries
    dt = torch.tensor([10.0, 20.0], dtype=torch.float64, requires_grad=True)
    disparity_to_depth(dt, 100.0, 1.0).sum().backward()
    np.testing.assert_allclose(dt.grad.numpy(), [-100.0 / 100, -100.0 / 400])


def test_pixel_to_point_to_pixel_round_trip_with_stride():
    cam = simple_rig(width=64, height=48, cx=31.7, cy=22.1)
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 40.0, size=(48, 64)).astype(np.float32)
    depth[5, 7] = np.nan
    depth[6, 9] = 0.0
    points, colours = cam.depth_to_points(depth)
    assert points.shape == (48, 64, 3) and points.dtype == np.float32 and colours is None
    assert np.isnan(points[5, 7]).all() and np.isnan(points[6, 9]).all()
    u, v = project_points(points, cam.fx, cam.fy, cam.cx, cam.cy)
    uu, vv = np.meshgrid(np.arange(64), np.arange(48))
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_allclose(u[valid], uu[valid], atol=1e-3)
    np.testing.assert_allclose(v[valid], vv[valid], atol=1e-3)
    assert np.isnan(u[~valid]).all()
    # x right, y down: a pixel right of / below the principal point has x > 0 / y > 0
    assert points[40, 60, 0] > 0 and points[40, 60, 1] > 0 and points[0, 0, 0] < 0 and points[0, 0, 1] < 0
    np.testing.assert_allclose(points[..., 2][valid], depth[valid])

    colour = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    sub, sub_colours = depth_to_points(depth, cam.fx, cam.fy, cam.cx, cam.cy, colour=colour, stride=5)
    assert sub.shape == (10, 13, 3) and sub_colours.shape == (10, 13, 3)
    np.testing.assert_array_equal(sub_colours, colour[::5, ::5])
    np.testing.assert_allclose(sub, points[::5, ::5], rtol=1e-6, equal_nan=True)
    u, v = project_points(sub, cam.fx, cam.fy, cam.cx, cam.cy)
    assert u[2, 3] == pytest.approx(15.0, abs=1e-3) and v[2, 3] == pytest.approx(10.0, abs=1e-3)
    with pytest.raises(ValueError, match="stride"):
        depth_to_points(depth, 1.0, 1.0, 0, 0, stride=0)
    with pytest.raises(ValueError, match="colour"):
        depth_to_points(depth, 1.0, 1.0, 0, 0, colour=colour[:10])


def test_project_points_behind_camera_is_nan():
    u, v = project_points(np.array([[1.0, 1.0, -1.0], [1.0, 2.0, 2.0]]), 100.0, 100.0, 10.0, 20.0)
    assert np.isnan(u[0]) and np.isnan(v[0])
    assert (u[1], v[1]) == (pytest.approx(60.0), pytest.approx(120.0))


@pytest.mark.parametrize("new_size", [(320, 240), (213, 161), (1000, 700)])
def test_resize_keeps_depth_of_a_scene_point(new_size):
    """A slanted plane: disparity linear in u and v, so bilinear resizing is exact away from borders."""
    width, height = 640, 480
    cam = simple_rig(doffs=2.0)
    uu, vv = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    disparity = (20.0 + 0.05 * uu + 0.02 * vv).astype(np.float32)  # a slanted plane, as dense disparity
    small = cam.resized(*new_size)
    d_small = resize_disparity(disparity, *new_size)
    assert d_small.shape == (new_size[1], new_size[0]) and d_small.dtype == np.float32
    z_small = small.disparity_to_depth(d_small)
    # Where does output pixel (u', v') come from? u = (u' + 0.5) / sx - 0.5, same for v.
    sx, sy = new_size[0] / width, new_size[1] / height
    us, vs = np.meshgrid(np.arange(new_size[0]), np.arange(new_size[1]))
    u_src, v_src = (us + 0.5) / sx - 0.5, (vs + 0.5) / sy - 0.5
    inner = (u_src > 1) & (u_src < width - 2) & (v_src > 1) & (v_src < height - 2)
    z_full = cam.disparity_to_depth(20.0 + 0.05 * u_src + 0.02 * v_src)
    np.testing.assert_allclose(z_small[inner], z_full[inner], rtol=2e-4)
    # and the 3D point of that pixel is the same in both camera models
    p_small, _ = small.depth_to_points(z_small)
    x_full = (u_src - cam.cx) / cam.fx * z_full
    y_full = (v_src - cam.cy) / cam.fy * z_full
    np.testing.assert_allclose(p_small[..., 0][inner], x_full[inner], rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(p_small[..., 1][inner], y_full[inner], rtol=1e-3, atol=1e-5)


def test_resized_camera_numbers():
    cam = simple_rig(fx=720.0, fy=700.0, cx=600.0, cy=170.0, doffs=10.0, width=1242, height=375)
    half = cam.resized(621, 150)
    sx, sy = 0.5, 150 / 375
    assert half.fx == pytest.approx(360.0) and half.fy == pytest.approx(700 * sy)
    assert half.cx == pytest.approx((600.0 + 0.5) * sx - 0.5)
    assert half.cy == pytest.approx((170.0 + 0.5) * sy - 0.5)
    assert half.doffs == pytest.approx(5.0) and half.baseline == cam.baseline
    back = half.resized(1242, 375)
    assert back.cx == pytest.approx(cam.cx) and back.cy == pytest.approx(cam.cy)
    assert back.fx == pytest.approx(720)
    with pytest.raises(ValueError):
        cam.resized(0, 10)


def test_resize_disparity_does_not_bleed_nan():
    d = np.full((40, 60), 30.0, dtype=np.float32)
    d[:, 30:] = np.nan
    out = resize_disparity(d, 90, 40)
    # valid half keeps scaled value, invalid half stays NaN, boundary column nearest-neighbour
    left_part = out[:, :44]
    assert np.isfinite(left_part).all()
    np.testing.assert_allclose(left_part, 45.0, rtol=1e-6)
    assert np.isnan(out[:, 46:]).all()
    # down-scaling a speckled map: every output value equals a scaled valid input value or NaN
    rng = np.random.default_rng(3)
    speckle = np.full((64, 64), 12.0, dtype=np.float32)
    speckle[rng.random((64, 64)) < 0.2] = np.nan
    out = resize_disparity(speckle, 32, 32)
    finite = out[np.isfinite(out)]
    assert finite.size > 0.5 * out.size
    np.testing.assert_allclose(finite, 6.0, rtol=1e-5)
    with pytest.raises(ValueError):
        resize_disparity(np.zeros((3, 3, 3), np.float32), 2, 2)


def test_crop_and_pad_move_the_principal_point():
    cam = simple_rig(cx=319.5, cy=239.5)
    crop = cam.cropped(10, 20, 300, 200)
    assert (crop.cx, crop.cy, crop.width, crop.height) == (309.5, 219.5, 300, 200)
    pad = crop.padded(10, 20, 330, 260)
    assert (pad.cx, pad.cy, pad.width, pad.height) == (cam.cx, cam.cy, cam.width, cam.height)
    # a pixel keeps its 3D ray: pixel (u, v) in the crop is (u + 10, v + 20) in the full image
    depth = np.full((200, 300), 5.0, np.float32)
    full_depth = np.full((480, 640), 5.0, np.float32)
    p_crop, _ = crop.depth_to_points(depth)
    p_full, _ = cam.depth_to_points(full_depth)
    np.testing.assert_allclose(p_crop[7, 11], p_full[27, 21], rtol=1e-6)
    with pytest.raises(ValueError):
        cam.cropped(600, 0, 100, 10)
    with pytest.raises(ValueError):
        cam.padded(-1, 0, 0, 0)


def test_left_and_right_info_rebuild_the_same_rig():
    left, right = kitti_infos()
    cam = StereoCamera.from_camera_infos(left, right).resized(620, 188)
    li, ri = cam.left_info("cam_left"), cam.right_info("cam_left")
    assert li.frame_id == "cam_left" and li.p[0, 3] == 0.0 and li.d == (0.0,) * 5
    np.testing.assert_array_equal(li.r, np.eye(3))
    np.testing.assert_array_equal(li.p[:, :3], li.k)
    assert (li.width, li.height) == (620, 188)
    again = StereoCamera.from_camera_infos(li, ri)
    for name in ("fx", "fy", "cx", "cy", "baseline", "doffs"):
        assert math.isclose(getattr(again, name), getattr(cam, name), rel_tol=1e-12, abs_tol=1e-12), name


def test_geometry_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, ccnext_core.stereo.geometry, ccnext_core.stereo.sync, " \
           "ccnext_core.stereo.image_encoding; " \
           "print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
