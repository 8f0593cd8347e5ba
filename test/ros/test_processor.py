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
    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt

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
    # DisparityImage reports the range the trained convention can produce at this image width.
    convention = processor.backend.model.convention
    assert (out.disparity.min_disparity, out.disparity.max_disparity) == pytest.approx(
        convention.disparity_range(scene.WIDTH))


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


# camera_info by stamp --------------------------------------------------------------------------

def _infos_at(processor, stamp_ns, fx=scene.FX):
    for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp_ns, fx=fx), strict=True):
        processor.add_info(side, info)


def _pair_at(processor, stamp_ns):
    left, right = scene.pair_msgs(stamp_ns)
    assert processor.add_image("left", left, 1) is None
    return processor.add_image("right", right, 2)


def test_each_image_uses_the_camera_info_of_its_stamp():
    processor = _processor(ConstantDisparity())
    # Three calibrations told apart by fx, all received before the images.
    for n, fx in enumerate((100.0, 110.0, 120.0), start=1):
        _infos_at(processor, n * SECOND, fx)
    for n, fx in enumerate((100.0, 110.0, 120.0), start=1):
        out = processor.process(_pair_at(processor, n * SECOND))
        assert out.depth_info.k[0] == fx and out.disparity.f == fx
        assert stamp_to_ns(out.depth_info.header.stamp) == n * SECOND
    assert not processor.notices


def test_late_camera_info_is_waited_for():
    import threading

    processor = _processor(ConstantDisparity())
    _infos_at(processor, SECOND, fx=100.0)
    assert processor.process(_pair_at(processor, SECOND)).depth_info.k[0] == 100.0  # stamps match
    pair = _pair_at(processor, 3 * SECOND)
    assert not processor.calibration_ready(pair)              # its camera_info may still come
    late = threading.Timer(0.2, _infos_at, (processor, 3 * SECOND, 130.0))
    late.start()
    try:
        out = processor.process(pair, info_wait_s=5.0)
    finally:
        late.join()
    assert out.depth_info.k[0] == 130.0
    # A camera_info that never comes: the wait is bounded and the newest one is used.
    pair = _pair_at(processor, 4 * SECOND)
    out = processor.process(pair, info_wait_s=0.05)
    assert out.depth_info.k[0] == 130.0


def test_newer_camera_info_means_the_right_one_will_not_come():
    processor = _processor(ConstantDisparity())
    _infos_at(processor, SECOND)
    processor.process(_pair_at(processor, SECOND))
    pair = _pair_at(processor, 2 * SECOND)     # its camera_info got lost
    _infos_at(processor, 3 * SECOND, fx=140.0)
    assert processor.calibration_ready(pair)
    assert processor.process(pair).depth_info.k[0] == 140.0
    assert not processor.notices          # the stamps did match before: not a driver quirk


def test_camera_info_stamped_differently_is_detected_and_said_once():
    processor = _processor(ConstantDisparity())
    for n in range(1, 5):
        _infos_at(processor, n * SECOND - 3_000_000)  # the driver stamps camera_info 3 ms earlier
        pair = _pair_at(processor, n * SECOND)
        if n == 1:
            assert not processor.calibration_ready(pair)  # could still be coming
            processor.add_info("left", scene.camera_info_msgs(n * SECOND + 7)[0])
            processor.add_info("right", scene.camera_info_msgs(n * SECOND + 7)[1])
        assert processor.calibration_ready(pair)
        assert processor.process(pair).depth is not None
    stamp_notes = [text for text in processor.notices if "stamps do not match" in text]
    assert len(stamp_notes) == 2 and "left/camera_info" in stamp_notes[0]  # once per camera
    assert "right/camera_info" in stamp_notes[1]
    # The driver is fixed: stamps match again, so a late camera_info is waited for again.
    _infos_at(processor, 10 * SECOND)
    processor.process(_pair_at(processor, 10 * SECOND))
    assert not processor.calibration_ready(_pair_at(processor, 11 * SECOND))


def test_no_camera_info_after_the_wait():
    processor = _processor(ConstantDisparity())
    pair = _pair_at(processor, SECOND)
    assert not processor.calibration_ready(pair)
    with pytest.raises(InputError, match="left/camera_info: no camera_info received yet"):
        processor.process(pair, info_wait_s=0.01)


def test_camera_infos_kept_are_bounded_and_a_loop_starts_afresh():
    processor = _processor(ConstantDisparity(), queue_size=2)
    for n in range(1, 40):
        _infos_at(processor, n * SECOND, fx=float(100 + n))
    assert processor.process(_pair_at(processor, 39 * SECOND)).depth_info.k[0] == 139.0
    _infos_at(processor, SECOND, fx=90.0)      # bag loop: the camera_info stamps start again
    _infos_at(processor, 2 * SECOND, fx=91.0)
    left, right = scene.pair_msgs(2 * SECOND)
    with pytest.raises(InputError, match="stamp went back"):
        processor.add_image("left", left, 1)
    assert processor.add_image("right", right, 2) is None
    out = processor.process(_pair_at(processor, 3 * SECOND), info_wait_s=0.01)
    assert out.depth_info.k[0] == 91.0         # the newest of the new timeline, not 139 from before


# unrectified input -----------------------------------------------------------------------------

def _raw_info_msgs(stamp_ns=0):
    """The scene's camera_infos with a distortion and a small rotation: a raw camera's calibration."""
    left, right = scene.camera_info_msgs(stamp_ns)
    c, s = np.cos(0.02), np.sin(0.02)
    for msg in (left, right):
        msg.d = [-0.2, 0.05, 0.0, 0.0, 0.0]
        msg.r = [c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c]
    return left, right


def test_unrectified_calibration_is_said_once_per_calibration():
    processor = _processor(ConstantDisparity())
    for stamp in (SECOND, 2 * SECOND, 3 * SECOND):
        for side, info in zip(("left", "right"), _raw_info_msgs(stamp), strict=True):
            processor.add_info(side, info)
    notes = [text for text in processor.notices if "unrectified camera" in text]
    assert len(notes) == 2 and "non-zero distortion" in notes[0] and "R is not the identity" in notes[0]
    assert "rectify: true" in notes[0]
    _infos_at(processor, 4 * SECOND)            # rectified calibration: nothing to say
    assert len(processor.notices) == 2


def test_image_raw_topics_are_questioned():
    config = build_config({})
    processor = DepthProcessor(config, ConstantDisparity(), {"left": "/cam/left/image_raw",
                                                             "right": "/cam/right/image_raw"})
    assert len(processor.notices) == 2 and "named image_raw" in processor.notices[0]
    seen = []
    DepthProcessor(config, ConstantDisparity(), {"left": "/cam/left/image_raw"}, notify=seen.append)
    assert len(seen) == 1 and seen[0].startswith("/cam/left/image_raw: the node needs rectified images")
    quiet = DepthProcessor(build_config({"rectify": True}), ConstantDisparity(),
                           {"left": "/cam/left/image_raw", "right": "/cam/right/image_raw"})
    assert not quiet.notices


def _distorted_pair_msgs(stamp_ns, infos):
    """The scene's pair as a raw camera with `infos` would record it (inverse of rectification)."""
    import cv2

    from ccnext_ros.conversions import camera_info_to_data

    images = []
    for rectified, info in zip(scene.stereo_arrays(), infos, strict=True):
        data = camera_info_to_data(info)
        v, u = np.mgrid[0:scene.HEIGHT, 0:scene.WIDTH].astype(np.float64)
        raw_px = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
        where = cv2.undistortPoints(raw_px, data.k, np.array(data.d), R=data.r, P=data.p[:, :3],
                                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9))
        where = where.reshape(scene.HEIGHT, scene.WIDTH, 2).astype(np.float32)
        raw = cv2.remap(rectified, where[..., 0], where[..., 1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        images.append(scene.image_msg(raw, stamp_ns))
    return images


def test_rectify_true_rectifies_raw_images_before_matching():
    infos = _raw_info_msgs(SECOND)
    left, right = _distorted_pair_msgs(SECOND, infos)
    results = {}
    for rectify in (False, True):
        processor = _processor(rectify=rectify)
        for side, info in zip(("left", "right"), infos, strict=True):
            processor.add_info(side, info)
        processor.add_image("left", left, 1)
        out = processor.process(processor.add_image("right", right, 2))
        results[rectify] = scene.depth_accuracy(image_to_array(out.depth)[8:-8])
        if rectify:  # outputs describe the rectified geometry
            assert list(out.depth_info.d) == [] and out.depth_info.r[0] == 1.0
            assert out.depth_info.k[0] == scene.FX
    assert results[True] >= 0.8 and results[True] > results[False] + 0.3


# size guards -------------------------------------------------------------------------------------

def test_images_over_max_image_pixels_are_dropped_before_decoding():
    processor = _processor(ConstantDisparity(), max_image_pixels=1000)
    huge = scene.image_msg(np.zeros((2, 2, 3), np.uint8), SECOND)
    huge.width, huge.height = 8000, 6000          # claims 48 MP; its 12 bytes are never decoded
    # decimals until the bound is not 0 (issue 26: "48.0 MP is over max_image_pixels (0.0 MP)")
    expected = r"8000x6000 = 48.000 MP is over max_image_pixels \(0.001 MP\)"
    with pytest.raises(InputError, match=expected) as err:
        processor.add_image("left", huge, 1)
    assert err.value.kind == "size"


def test_compressed_images_over_max_image_pixels_are_dropped():
    from sensor_msgs.msg import CompressedImage

    from ccnext_core.stereo.image_encoding import compressed_image_size, encode_compressed

    rgb = scene.texture()
    for codec in ("png", "jpeg"):
        fmt, data = encode_compressed(rgb, codec)
        assert compressed_image_size(data) == (scene.WIDTH, scene.HEIGHT)
        msg = CompressedImage(header=scene.header(SECOND), format=fmt, data=data)
        with pytest.raises(InputError, match="max_image_pixels"):
            _processor(ConstantDisparity(), max_image_pixels=5000).add_image("left", msg, 1)
        assert _processor(ConstantDisparity()).add_image("left", msg, 1) is None  # under the default
    assert compressed_image_size(b"not an image") is None


def test_images_too_narrow_for_sgbm_give_one_input_error(capfd):
    width = 40  # OpenCV needs > disparity_range 64 + window 5 // 2
    processor = _processor(disparity_range=64)
    for side, info in zip(("left", "right"), scene.camera_info_msgs(SECOND, width=width), strict=True):
        processor.add_info(side, info)
    left = scene.image_msg(scene.texture(width=width), SECOND)
    right = scene.image_msg(scene.texture(1, width=width), SECOND)
    processor.add_image("left", left, 1)
    pair = processor.add_image("right", right, 2)
    with pytest.raises(InputError, match=r"too narrow .* \(needs at least 67 px\); pair dropped") as err:
        processor.process(pair)
    assert err.value.kind == "size"
    assert "OpenCV" not in capfd.readouterr().err
    # The bound is OpenCV's own: one pixel narrower fails inside OpenCV, the bound itself works.
    import cv2

    from ccnext_core.errors import ModelInputError

    matcher = processor.backend
    grey = scene.texture()[:, :, 0]
    matcher.compute(grey[:, :67], grey[:, :67])
    with pytest.raises(ModelInputError):
        matcher.compute(grey[:, :66], grey[:, :66])
    with pytest.raises(cv2.error):
        matcher._matcher.compute(grey[:, :66], grey[:, :66])


def test_sgbm_disparity_image_reports_the_searched_range():
    processor = _processor(min_disparity=4, disparity_range=32)
    out = processor.process(_feed(processor, SECOND))
    # stereo_image_proc: min_disparity .. min_disparity + disparity_range - 1
    assert (out.disparity.min_disparity, out.disparity.max_disparity) == (4.0, 35.0)


def test_camera_info_that_comes_late_is_told_from_stamps_that_differ():
    processor = _processor(ConstantDisparity())
    frame = SECOND // 10
    _infos_at(processor, SECOND - 2 * frame)
    _infos_at(processor, SECOND - frame)
    for n in range(6):                                  # each camera_info comes one frame after its image
        stamp = SECOND + n * frame
        assert processor.process(_pair_at(processor, stamp)).depth is not None
        if n:
            _infos_at(processor, stamp - frame)
    assert not [text for text in processor.notices if "stamps do not match" in text], list(processor.notices)
    late = [text for text in processor.notices if "camera_info arrives late" in text]
    assert len(late) == 2 and "left/camera_info" in late[0] and "right/camera_info" in late[1]


def test_camera_info_that_becomes_late_after_matching_is_said_once():
    processor = _processor(ConstantDisparity())
    frame = SECOND // 10
    _infos_at(processor, SECOND)
    processor.process(_pair_at(processor, SECOND))      # matched by stamp
    for n in range(1, 25):                              # now each camera_info comes 2 s after its image
        stamp = SECOND + n * frame
        assert processor.process(_pair_at(processor, stamp)).depth is not None
        if n > 20:
            _infos_at(processor, stamp - 20 * frame)
    late = [text for text in processor.notices if "camera_info arrives late" in text]
    assert len(late) == 2, list(processor.notices)


def test_a_stable_calibration_is_not_waited_for():
    """A late camera_info (DDS busy with points2, issue 24) cost the live node its whole wait on most
    pairs; once each camera's last three camera_infos carry one calibration, the newest is used at once."""
    import time

    processor = _processor(ConstantDisparity())
    for n in range(1, 4):
        _infos_at(processor, n * SECOND, fx=100.0)
        processor.process(_pair_at(processor, n * SECOND))
    pair = _pair_at(processor, 4 * SECOND)             # its camera_info is late
    assert not processor.calibration_ready(pair)       # ccnext-bag process still holds it back
    start = time.monotonic()
    out = processor.process(pair, info_wait_s=5.0)
    assert time.monotonic() - start < 2.0
    assert out.depth_info.k[0] == 100.0
    # A calibration that changes is waited for again.
    _infos_at(processor, 5 * SECOND, fx=130.0)
    processor.process(_pair_at(processor, 5 * SECOND))
    pair = _pair_at(processor, 6 * SECOND)
    import threading

    late = threading.Timer(0.2, _infos_at, (processor, 6 * SECOND, 140.0))
    late.start()
    try:
        out = processor.process(pair, info_wait_s=5.0)
    finally:
        late.join()
    assert out.depth_info.k[0] == 140.0
