"""Issue 19 outputs of DepthProcessor: voxel-grid clouds, points_period_s, depth/color, calibration
health, robot mask; and the defaults leave today's outputs bit-identical."""

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402

from ccnext_core.evaluation.pictures import depth_colour_rgb  # noqa: E402
from ccnext_core.stereo.geometry import StereoCamera  # noqa: E402
from ccnext_core.stereo.voxel import voxel_grid  # noqa: E402
from ccnext_ros.conversions import (
    array_to_image,
    cloud_to_arrays,
    image_to_array,
    make_disparity_image,
    points_to_cloud,
    unpack_rgb,
)
from ccnext_ros.params import ParameterError, build_config  # noqa: E402
from ccnext_ros.processor import DepthProcessor, InputError, MaskSizeError, OutputSelection  # noqa: E402

SECOND = 1_000_000_000
EVERYTHING = OutputSelection(depth=True, disparity=True, points=True, confidence=True, color=True)


class RampDisparity:
    """Disparity growing down the image (depth from 2 m to 0.5 m), NaN in the first 10 columns."""

    name = "ramp"
    delta_d = 1.0 / 16.0

    def compute(self, left, right):
        height, width = left.shape[:2]
        out = np.tile(np.linspace(6.0, 24.0, height, dtype=np.float32)[:, None], (1, width))
        out[:, :10] = np.nan
        return out


def _processor(backend=None, **values):
    values.setdefault("disparity_range", scene.SGBM_RANGE)
    values.setdefault("correlation_window_size", 5)
    return DepthProcessor(build_config(values), backend if backend is not None else RampDisparity())


def _pair(processor, stamp_ns, right=None, infos=None):
    for side, info in zip(("left", "right"), infos or scene.camera_info_msgs(stamp_ns), strict=True):
        info.header = scene.header(stamp_ns)
        processor.add_info(side, info)
    left_array, right_array = scene.stereo_arrays()
    right_array = right_array if right is None else right
    processor.add_image("left", scene.image_msg(left_array, stamp_ns), 1)
    return processor.add_image("right", scene.image_msg(right_array, stamp_ns), 2)


def _camera():
    left, right = (scene.camera_info_msgs()[i] for i in (0, 1))
    from ccnext_ros.conversions import camera_info_to_data

    return StereoCamera.from_camera_infos(camera_info_to_data(left), camera_info_to_data(right))


def test_defaults_leave_the_outputs_as_the_building_blocks_make_them():
    """At the defaults the new parameters change nothing: each message is byte for byte what the
    geometry and conversion functions give for the backend's disparity (and no depth/color)."""
    processor = _processor()
    pair = _pair(processor, SECOND)
    out = processor.process(pair)
    camera = _camera()
    left_rgb = pair.left.rgb
    disparity = RampDisparity().compute(left_rgb, left_rgb)
    depth = camera.disparity_to_depth(disparity, 0.1, 100.0).astype(np.float32)
    points, colours = camera.depth_to_points(depth, left_rgb, 1)
    header = pair.left.header
    assert bytes(out.depth.data) == bytes(array_to_image(depth, "32FC1", header).data)
    expected_cloud = points_to_cloud(points, colours, header)
    assert bytes(out.points.data) == bytes(expected_cloud.data)
    assert (out.points.height, out.points.width, out.points.is_dense) == (scene.HEIGHT, scene.WIDTH, False)
    shown = np.where(np.isfinite(depth), disparity, np.float32(np.nan))
    expected_disparity = make_disparity_image(shown, camera.fx, camera.baseline, out.disparity.min_disparity,
                                              out.disparity.max_disparity, 1 / 16, header)
    assert bytes(out.disparity.image.data) == bytes(expected_disparity.image.data)
    assert out.color is None


def test_voxel_cloud_is_unorganised_with_centroids_and_mean_colours():
    processor = _processor(points_voxel_size=0.05)
    pair = _pair(processor, SECOND)
    out = processor.process(pair)
    camera = _camera()
    depth = image_to_array(out.depth)
    points, colours = camera.depth_to_points(depth, pair.left.rgb, 1)
    centroids, mean_rgb = voxel_grid(points, colours, 0.05)
    cloud = out.points
    assert cloud.height == 1 and cloud.width == len(centroids) < np.isfinite(depth).sum() // 4
    assert cloud.is_dense and [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]
    arrays = cloud_to_arrays(cloud)
    np.testing.assert_array_equal(np.stack([arrays[a][0] for a in "xyz"], axis=1), centroids)
    np.testing.assert_array_equal(unpack_rgb(arrays["rgb"][0]), mean_rgb)
    # the organised outputs keep their resolution
    assert depth.shape == (scene.HEIGHT, scene.WIDTH)


def test_points_period_by_stamp_while_depth_keeps_its_rate():
    processor = _processor(points_period_s=0.25)
    clouds, depths = [], []
    for i in range(10):                        # 10 Hz
        out = processor.process(_pair(processor, SECOND + i * SECOND // 10))
        clouds.append(out.points is not None)
        depths.append(out.depth is not None)
    assert depths == [True] * 10
    assert clouds == [True, False, False, True, False, False, True, False, False, True]  # >= 0.25 s apart
    # a stamp going back (bag loop) starts afresh
    with pytest.raises(InputError, match="stamp went back"):
        _pair(processor, SECOND // 2)
    out = processor.process(_pair(processor, SECOND // 2 + 1))
    assert out.points is not None
    live = _processor()
    assert all(live.process(_pair(live, SECOND + i * SECOND // 10)).points is not None for i in range(3))


def test_depth_color_is_the_demo_scale_with_the_depth_header():
    processor = _processor(min_depth=0.6, max_depth=1.5)
    pair = _pair(processor, SECOND)
    out = processor.process(pair, OutputSelection(depth=True, disparity=False, points=False, color=True))
    assert out.color.encoding == "rgb8" and out.color.header == out.depth.header
    colour = image_to_array(out.color)
    depth = image_to_array(out.depth)
    np.testing.assert_array_equal(colour, depth_colour_rgb(depth, 0.6, 1.5))
    assert (colour[:, :10] == (150, 150, 150)).all()          # invalid grey
    assert (colour[~np.isfinite(depth)] == 150).all()          # beyond max_depth too


def test_depth_colour_scale_clips_percentiles_to_the_depth_limits():
    depth = np.tile(np.linspace(1.0, 50.0, 100, dtype=np.float32), (10, 1))
    depth[:, :5] = np.nan
    near, far = np.percentile(depth[:, 5:], [2, 98])
    rgb = depth_colour_rgb(depth, 0.1, 100.0)
    turbo = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    # the 2nd-percentile depth is the red end, the 98th the blue end, in inverse depth between them
    row = depth[0]
    closest = np.nanargmin(np.abs(row - near)), np.nanargmin(np.abs(row - far))
    np.testing.assert_array_equal(rgb[0, closest[0]], turbo[255])
    np.testing.assert_array_equal(rgb[0, closest[1]], turbo[0])
    mid = 60
    t = (1 / row[mid] - 1 / far) / (1 / near - 1 / far)
    np.testing.assert_array_equal(rgb[0, mid], turbo[int(np.rint(255 * t))])
    assert (rgb[:, :5] == 150).all()
    # clipped to [min_depth, max_depth]: with max_depth 20 the far end is 20 m
    clipped = depth_colour_rgb(depth, 0.1, 20.0)
    assert (clipped[0][row >= 20.0] == turbo[0]).all()
    assert (clipped[0][(row < 19.0) & (row > 2.0)] != turbo[0]).any(axis=1).all()


def test_calibration_is_checked_on_new_calibrations_and_every_period():
    notes = []
    processor = _processor(calibration_check_period_s=1.0)
    processor._notify = notes.append
    processor.process(_pair(processor, SECOND))
    assert processor.calibration_checks == 1 and processor.calibration_health.ok
    for i in range(1, 5):                      # 10 Hz, same calibration: not due before 1 s
        processor.process(_pair(processor, SECOND + i * SECOND // 10))
    assert processor.calibration_checks == 1
    # the right camera sags 3 px: found at the next periodic check, said once
    left, right = scene.stereo_arrays()
    sagged = np.ascontiguousarray(np.concatenate([right[:3], right[:-3]], axis=0))
    for i in range(5, 31):
        processor.process(_pair(processor, SECOND + i * SECOND // 10, right=sagged))
    assert processor.calibration_checks == 4      # at 2.0, 3.0 and 4.0 s
    assert not processor.calibration_health.ok
    said = [n for n in notes if "calibration health" in n]
    assert len(said) == 1 and "rows differ by 3." in said[0], notes
    # a new calibration is checked at once (and said again), with the period off
    processor.reconfigure(build_config({**processor.config.values, "calibration_check_period_s": 0.0}))
    infos = scene.camera_info_msgs(fx=110.0)
    processor.process(_pair(processor, 5 * SECOND, right=sagged, infos=infos))
    assert processor.calibration_checks == 5
    processor.process(_pair(processor, 50 * SECOND, right=sagged, infos=scene.camera_info_msgs(fx=110.0)))
    assert processor.calibration_checks == 5
    assert len([n for n in notes if "rows differ" in n]) == 2


def test_baseline_of_zero_is_warned_before_the_calibration_is_refused():
    notes = []
    processor = _processor()
    processor._notify = notes.append
    left, right = scene.camera_info_msgs()
    right.p = [scene.FX, 0.0, (scene.WIDTH - 1) / 2, 0.0, 0.0, scene.FX, (scene.HEIGHT - 1) / 2, 0.0,
               0.0, 0.0, 1.0, 0.0]
    with pytest.raises(InputError, match="baseline is 0"):
        processor.process(_pair(processor, SECOND, infos=(left, right)))
    assert not processor.calibration_health.ok
    assert any("calibration health: baseline 0 m" in n for n in notes)


def _mask_png(tmp_path, width=scene.WIDTH, height=scene.HEIGHT, name="mask.png"):
    mask = np.full((height, width), 255, np.uint8)
    mask[40:, 60:120] = 0                     # the robot's bumper
    path = tmp_path / name
    cv2.imwrite(str(path), mask)
    return path, mask > 0


def test_robot_mask_invalidates_every_output(tmp_path):
    path, keep = _mask_png(tmp_path)
    processor = _processor(mask_image=str(path), min_confidence=0.0)
    out = processor.process(_pair(processor, SECOND), EVERYTHING)
    depth = image_to_array(out.depth)
    matched = keep & (np.arange(scene.WIDTH)[None, :] >= 10)
    assert np.isnan(depth[~keep]).all() and np.isfinite(depth[matched]).all()
    assert np.isnan(image_to_array(out.disparity.image)[~keep]).all()
    assert np.isnan(cloud_to_arrays(out.points)["z"][~keep]).all()
    assert (image_to_array(out.confidence)[~keep] == 0).all()
    assert (image_to_array(out.color)[~keep] == 150).all()
    plain = _processor()
    unmasked = plain.process(_pair(plain, SECOND))
    assert np.isfinite(image_to_array(unmasked.depth)[~keep]).all()
    # the voxel cloud is built from the masked points, so no centroid falls in the masked area
    voxels = _processor(mask_image=str(path), points_voxel_size=0.01)
    cloud = cloud_to_arrays(voxels.process(_pair(voxels, SECOND)).points)
    u = cloud["x"][0] / cloud["z"][0] * scene.FX + (scene.WIDTH - 1) / 2
    v = cloud["y"][0] / cloud["z"][0] * scene.FX + (scene.HEIGHT - 1) / 2
    inside = (v > 40.5) & (u > 60.5) & (u < 118.5)
    assert not inside.any()


def test_robot_mask_of_the_wrong_size_or_unreadable(tmp_path):
    path, _ = _mask_png(tmp_path, width=80, height=32)
    processor = _processor(mask_image=str(path))
    with pytest.raises(MaskSizeError, match=r"mask.png is 80x32 but the left images are 160x64"):
        processor.process(_pair(processor, SECOND))
    good, _ = _mask_png(tmp_path, name="good.png")
    fixed = build_config({**processor.config.values, "mask_image": str(good)})
    assert processor.mask_problem(fixed) is None
    assert "80x32" in processor.mask_problem(build_config({**fixed.values, "mask_image": str(path)}))
    processor.reconfigure(fixed)
    assert processor.process(_pair(processor, 2 * SECOND)).depth is not None
    with pytest.raises(ParameterError, match="parameter 'mask_image': .*missing.png: cannot read the mask"):
        build_config({"mask_image": str(tmp_path / "missing.png")})
    (tmp_path / "text.png").write_text("not a png")
    with pytest.raises(ParameterError, match="not an image OpenCV can read"):
        build_config({"mask_image": str(tmp_path / "text.png")})
