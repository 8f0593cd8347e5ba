"""DepthProcessor without any rclpy node: pairing, validation, depth and output messages."""

import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402

from ccnext_ros.conversions import cloud_to_arrays, image_to_array, stamp_to_ns, unpack_rgb  # noqa: E402
from ccnext_ros.params import build_config  # noqa: E402
from ccnext_ros.processor import DepthProcessor, InputError, OutputSelection  # noqa: E402

SECOND = 1_000_000_000


class ConstantDisparity:
    """A backend returning one disparity everywhere (NaN in the first `invalid_columns`), counting calls."""

    name = "constant"

    def __init__(self, disparity=float(scene.DISPARITY), invalid_columns=10):
        self.disparity, self.invalid_columns, self.calls = disparity, invalid_columns, 0

    def compute(self, left, right):
        self.calls += 1
        out = np.full(left.shape[:2], self.disparity, dtype=np.float32)
        out[:, : self.invalid_columns] = np.nan
        return out


def _processor(backend=None, **values):
    values.setdefault("disparity_range", scene.SGBM_RANGE)
    values.setdefault("correlation_window_size", 5)
    return DepthProcessor(build_config(values), backend)


def _feed(processor, stamp_ns, seed=0, infos=True, **kwargs):
    if infos:
        for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp_ns), strict=True):
            processor.add_info(side, info)
    left, right = scene.pair_msgs(stamp_ns, seed, **kwargs)
    assert processor.add_image("left", left, 10) is None
    return processor.add_image("right", right, 20)


def test_sgbm_depth_on_known_scene():
    processor = _processor()
    pair = _feed(processor, 5 * SECOND + 7)
    assert pair is not None and pair.left_stamp == pair.right_stamp == 5 * SECOND + 7
    out = processor.process(pair)
    depth = image_to_array(out.depth)
    assert out.depth.encoding == "32FC1" and depth.shape == (scene.HEIGHT, scene.WIDTH)
    assert scene.depth_accuracy(depth) >= 0.9
    assert np.isnan(depth[:, :scene.SGBM_RANGE - 1]).all()  # sgbm cannot search the left border
    for msg in (out.depth, out.depth_info, out.disparity, out.points):
        assert stamp_to_ns(msg.header.stamp) == 5 * SECOND + 7 and msg.header.frame_id == scene.FRAME
    assert out.receive_time_ns == 20 and out.compute_s > 0
    assert out.depth_info.width == scene.WIDTH and out.depth_info.k[0] == scene.FX


def test_outputs_from_known_disparity():
    backend = ConstantDisparity()
    processor = _processor(backend, point_stride=3)
    out = processor.process(_feed(processor, SECOND))
    depth = image_to_array(out.depth)
    assert np.isnan(depth[:, :10]).all()
    np.testing.assert_allclose(depth[:, 10:], scene.DEPTH, rtol=1e-6)
    # DisparityImage: f, T, limits from [min_depth, max_depth], valid window
    d = out.disparity
    assert (d.f, d.t) == pytest.approx((scene.FX, scene.BASELINE))
    assert d.min_disparity == pytest.approx(scene.FX * scene.BASELINE / 100.0)
    assert d.max_disparity == pytest.approx(scene.FX * scene.BASELINE / 0.1)
    assert d.delta_d > 0
    assert (d.valid_window.x_offset, d.valid_window.width) == (10, scene.WIDTH - 10)
    np.testing.assert_allclose(image_to_array(d.image)[:, 10:], scene.DISPARITY)
    # Organised, decimated cloud: ceil(H/3) x ceil(W/3), NaN where depth is invalid, rgb of the left image
    cloud = cloud_to_arrays(out.points)
    rows, cols = -(-scene.HEIGHT // 3), -(-scene.WIDTH // 3)
    assert (out.points.height, out.points.width) == (rows, cols)
    assert [f.name for f in out.points.fields] == ["x", "y", "z", "rgb"]
    z = cloud["z"]
    assert np.isnan(z[:, :4]).all() and np.isnan(cloud["x"][:, :4]).all()  # columns 0, 3, 6, 9
    np.testing.assert_allclose(z[:, 4:], scene.DEPTH, rtol=1e-6)
    cx = (scene.WIDTH - 1) / 2
    expected_x = (np.arange(12, scene.WIDTH, 3) - cx) / scene.FX * scene.DEPTH
    np.testing.assert_allclose(cloud["x"][0, 4:], expected_x, rtol=1e-5)
    left, _ = scene.stereo_arrays()
    np.testing.assert_array_equal(unpack_rgb(cloud["rgb"]), left[::3, ::3])


def test_16uc1_millimetres_and_depth_limits():
    processor = _processor(ConstantDisparity(), depth_encoding="16UC1", max_depth=0.9)
    out = processor.process(_feed(processor, SECOND))
    depth = image_to_array(out.depth)
    assert out.depth.encoding == "16UC1" and depth.dtype == np.uint16
    assert (depth == 0).all()  # 1.0 m is beyond max_depth 0.9: invalid everywhere
    processor = _processor(ConstantDisparity(), depth_encoding="16UC1")
    depth = image_to_array(processor.process(_feed(processor, SECOND)).depth)
    assert (depth[:, :10] == 0).all() and (depth[:, 10:] == 1000).all()


def test_baseline_override_and_no_colour():
    processor = _processor(ConstantDisparity(), baseline=0.24, publish_colour_cloud=False)
    out = processor.process(_feed(processor, SECOND))
    np.testing.assert_allclose(image_to_array(out.depth)[:, 10:], 2 * scene.DEPTH, rtol=1e-6)
    assert [f.name for f in out.points.fields] == ["x", "y", "z"]


def test_only_selected_outputs_are_built():
    backend = ConstantDisparity()
    processor = _processor(backend)
    pair = _feed(processor, SECOND)
    out = processor.process(pair, OutputSelection(depth=False, disparity=False, points=True))
    assert out.depth is None and out.depth_info is None and out.disparity is None and out.points is not None
    out = processor.process(pair, OutputSelection(depth=False, disparity=False, points=False))
    assert out.points is None and backend.calls == 1  # nothing wanted: no inference


@pytest.mark.parametrize("encoding", ["mono8", "bgr8", "rgba8", "bgra8", "mono16"])
def test_other_encodings(encoding):
    rgb_left, rgb_right = scene.stereo_arrays()
    convert = {
        "mono8": lambda a: a[..., 0], "bgr8": lambda a: a[..., ::-1],
        "rgba8": lambda a: np.dstack([a, np.full(a.shape[:2], 255, np.uint8)]),
        "bgra8": lambda a: np.dstack([a[..., ::-1], np.zeros(a.shape[:2], np.uint8)]),
        "mono16": lambda a: a[..., 0].astype(np.uint16) << 8,
    }[encoding]
    processor = _processor()
    for side, info in zip(("left", "right"), scene.camera_info_msgs(), strict=True):
        processor.add_info(side, info)
    left, right = (scene.image_msg(np.ascontiguousarray(convert(a)), SECOND, encoding)
                   for a in (rgb_left, rgb_right))
    processor.add_image("left", left)
    pair = processor.add_image("right", right)
    out = processor.process(pair)
    assert scene.depth_accuracy(image_to_array(out.depth)) >= 0.9


def test_approximate_pairing_within_slop():
    processor = _processor(ConstantDisparity(), approximate_sync=True, sync_slop=0.01)
    left, right = scene.pair_msgs(SECOND)
    right.header.stamp.nanosec = 4_000_000  # 4 ms later
    assert processor.add_image("left", left, 1) is None
    pair = processor.add_image("right", right, 2)
    assert pair is not None and pair.right_stamp - pair.left_stamp == 4_000_000
    exact = _processor(ConstantDisparity())
    exact.add_image("left", left, 1)
    assert exact.add_image("right", right, 2) is None


def _good_pair_still_works(processor, stamp_ns):
    out = processor.process(_feed(processor, stamp_ns))
    assert np.isfinite(image_to_array(out.depth)).any()


def test_unsupported_encoding_and_short_data():
    processor = _processor(ConstantDisparity())
    left, _ = scene.pair_msgs(SECOND)
    left.encoding = "yuv422"
    with pytest.raises(InputError, match="left/image_rect: unsupported image encoding 'yuv422'") as info:
        processor.add_image("left", left, 1)
    assert info.value.kind == "encoding" and info.value.topic == "left/image_rect"
    _, right = scene.pair_msgs(2 * SECOND)
    right.data = bytes(right.data)[: right.step * right.height - 1]
    with pytest.raises(InputError, match="right/image_rect: .*data has .* bytes, expected step"):
        processor.add_image("right", right, 1)
    _, right = scene.pair_msgs(3 * SECOND)
    right.encoding = "32FC1"  # a depth image on the camera topic
    right.step = right.width * 4
    right.data = bytes(right.step * right.height)
    with pytest.raises(InputError, match="32FC1"):
        processor.add_image("right", right, 1)
    _good_pair_still_works(processor, 4 * SECOND)


def test_left_right_size_mismatch():
    processor = _processor(ConstantDisparity())
    for side, info in zip(("left", "right"), scene.camera_info_msgs(), strict=True):
        processor.add_info(side, info)
    left, _ = scene.pair_msgs(SECOND)
    small = scene.image_msg(scene.texture(height=32, width=80), SECOND)
    processor.add_image("left", left, 1)
    pair = processor.add_image("right", small, 2)
    with pytest.raises(InputError, match="left/right size mismatch: 160x64 vs 80x32") as info:
        processor.process(pair)
    assert "left/image_rect" in info.value.topic and "right/image_rect" in info.value.topic
    _good_pair_still_works(processor, 2 * SECOND)


def test_camera_info_of_another_size():
    processor = _processor(ConstantDisparity())
    for side, info in zip(("left", "right"), scene.camera_info_msgs(width=320, height=128), strict=True):
        processor.add_info(side, info)
    with pytest.raises(InputError, match="camera_info is 320x128 but the images are 160x64"):
        processor.process(_feed(processor, SECOND, infos=False))
    _good_pair_still_works(processor, 2 * SECOND)


def test_missing_camera_info():
    processor = _processor(ConstantDisparity())
    processor.add_info("left", scene.camera_info_msgs()[0])
    with pytest.raises(InputError, match="right/camera_info: no camera_info received yet"):
        processor.process(_feed(processor, SECOND, infos=False))
    _good_pair_still_works(processor, 2 * SECOND)


def _broken_infos(problem):
    left, right = scene.camera_info_msgs()
    if problem == "zero K":
        left.k = [0.0] * 9
        left.p = [0.0] * 12
    elif problem == "nan":
        right.k[0] = float("nan")
    elif problem == "negative baseline":
        left.p, right.p = right.p, left.p  # swapped cameras
    elif problem == "zero baseline":
        right.p[3] = 0.0
    return left, right


@pytest.mark.parametrize("problem, message", [
    ("zero K", "fx must be > 0"), ("nan", "non-finite"),
    ("negative baseline", "swapped"), ("zero baseline", "baseline is 0"),
])
def test_degenerate_camera_info(problem, message):
    processor = _processor(ConstantDisparity())
    for side, info in zip(("left", "right"), _broken_infos(problem), strict=True):
        processor.add_info(side, info)
    with pytest.raises(InputError, match=f"camera_info.*unusable calibration.*{message}") as info:
        processor.process(_feed(processor, SECOND, infos=False))
    assert info.value.kind == "calibration"
    _good_pair_still_works(processor, 2 * SECOND)  # good camera_infos arrive again


def test_non_monotonic_stamps():
    processor = _processor(ConstantDisparity())
    assert _feed(processor, 10 * SECOND) is not None
    left, _ = scene.pair_msgs(10 * SECOND)
    with pytest.raises(InputError, match="left/image_rect: non-monotonic stamps: repeated stamp"):
        processor.add_image("left", left, 1)
    left, _ = scene.pair_msgs(3 * SECOND)
    with pytest.raises(InputError, match="stamp went back by 7.000 s; pairing restarted") as info:
        processor.add_image("left", left, 1)
    assert info.value.kind == "stamp"
    # The new timeline pairs from the next image on (a bag played again from its start).
    _good_pair_still_works(processor, 4 * SECOND)


def test_ccnext_backend_through_the_processor(tmp_path):
    """Untrained random weights: checks the wiring (sizes, finiteness, limits), not accuracy."""
    torch = pytest.importorskip("torch")
    from ccnext_core.checkpoint import save_model
    from ccnext_core.network import CCNeXt

    torch.manual_seed(0)
    torch.set_num_threads(1)
    weights = tmp_path / "random_untrained.pt"
    save_model(CCNeXt(), weights, note="randomly initialised, untrained (test only)")
    processor = DepthProcessor(build_config({"weights": str(weights), "device": "cpu", "input_width": 128,
                                             "input_height": 64, "max_depth": 1000.0}))
    assert processor.backend.name == "ccnext"
    out = processor.process(_feed(processor, SECOND))
    depth = image_to_array(out.depth)
    assert depth.shape == (scene.HEIGHT, scene.WIDTH) and np.isfinite(depth).all() and (depth > 0).all()
    assert out.points.width * out.points.height == scene.HEIGHT * scene.WIDTH


@pytest.mark.parametrize("reader", ["rclpy", "rosbags"])
def test_messages_deserialised_from_a_bag(reader):
    """`ccnext-bag process` feeds messages read back from CDR bytes, with rclpy or rosbags classes."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import CameraInfo, Image

    if reader == "rosbags":
        from rosbags.typesys import Stores, get_typestore

        store = get_typestore(Stores.ROS2_JAZZY)

        def read_back(msg):
            name = "sensor_msgs/msg/Image" if isinstance(msg, Image) else "sensor_msgs/msg/CameraInfo"
            return store.deserialize_cdr(serialize_message(msg), name)
    else:
        def read_back(msg):
            return deserialize_message(serialize_message(msg), type(msg))

    processor = _processor()
    for side, info in zip(("left", "right"), scene.camera_info_msgs(SECOND), strict=True):
        processor.add_info(side, read_back(info))
    left, right = scene.pair_msgs(SECOND)
    processor.add_image("left", read_back(left), 1)
    out = processor.process(processor.add_image("right", read_back(right), 2))
    assert isinstance(out.depth_info, CameraInfo) and out.depth_info.header.frame_id == scene.FRAME
    assert scene.depth_accuracy(image_to_array(out.depth)) >= 0.9
