"""Message <-> numpy conversions, as plain unit tests (no DDS, no spinning)."""

import numpy as np
import pytest

pytest.importorskip("rclpy")

from sensor_msgs.msg import CameraInfo, Image, PointField  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from ccnext_core.errors import CalibrationError, ImageEncodingError  # noqa: E402
from ccnext_core.stereo.geometry import CameraInfoData  # noqa: E402
from ccnext_ros import conversions as conv  # noqa: E402

RNG = np.random.default_rng(0)
ENCODINGS = {  # encoding -> (dtype, channels)
    "mono8": (np.uint8, 1), "mono16": (np.uint16, 1), "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3),
    "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4), "32FC1": (np.float32, 1), "16UC1": (np.uint16, 1),
}


def _random_image(dtype, channels, height=5, width=7):
    shape = (height, width) if channels == 1 else (height, width, channels)
    if dtype == np.float32:
        return RNG.normal(size=shape).astype(np.float32)
    return RNG.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)


def _header(sec=12, nanosec=345, frame_id="cam_left"):
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = sec, nanosec
    return header


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_image_round_trip_every_encoding(encoding):
    dtype, channels = ENCODINGS[encoding]
    array = _random_image(dtype, channels)
    msg = conv.array_to_image(array, encoding, _header())
    assert (msg.height, msg.width, msg.encoding, msg.is_bigendian) == (5, 7, encoding, 0)
    assert msg.step == 7 * channels * np.dtype(dtype).itemsize
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (12, 345, "cam_left")
    back = conv.image_to_array(msg)
    assert back.dtype == dtype and back.shape == array.shape
    np.testing.assert_array_equal(back, array)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_image_with_row_padding(encoding):
    dtype, channels = ENCODINGS[encoding]
    array = _random_image(dtype, channels)
    row = 7 * channels * np.dtype(dtype).itemsize
    step = row + 5  # odd padding: rows of multi-byte pixels are not aligned
    raw = np.zeros((5, step), dtype=np.uint8)
    raw[:, :row] = np.frombuffer(array.astype(np.dtype(dtype).newbyteorder("<")).tobytes(),
                                 dtype=np.uint8).reshape(5, row)
    raw[:, row:] = 0xAB
    msg = Image(height=5, width=7, encoding=encoding, step=step, is_bigendian=0)
    msg.data = raw.tobytes()
    np.testing.assert_array_equal(conv.image_to_array(msg), array)


def test_big_endian_mono16():
    array = _random_image(np.uint16, 1)
    msg = Image(height=5, width=7, encoding="mono16", step=14, is_bigendian=1)
    msg.data = array.astype(">u2").tobytes()
    np.testing.assert_array_equal(conv.image_to_array(msg), array)


def test_image_errors_name_the_problem():
    msg = conv.array_to_image(_random_image(np.uint8, 3), "rgb8")
    msg.encoding = "yuv422_weird"
    with pytest.raises(ImageEncodingError, match="unsupported image encoding"):
        conv.image_to_array(msg)
    short = conv.array_to_image(_random_image(np.uint8, 3), "rgb8")
    short.data = bytes(short.data)[:-1]
    with pytest.raises(ImageEncodingError, match="expected step"):
        conv.image_to_array(short)


def test_stamp_conversions():
    assert conv.stamp_to_ns(_header(3, 7).stamp) == 3_000_000_007
    stamp = conv.ns_to_stamp(3_000_000_007)
    assert (stamp.sec, stamp.nanosec) == (3, 7)


def _camera_info():
    msg = CameraInfo(width=640, height=192, distortion_model="plumb_bob")
    msg.header = _header(frame_id="left_optical")
    msg.k = [500.0, 0.0, 320.0, 0.0, 510.0, 96.0, 0.0, 0.0, 1.0]
    msg.p = [500.0, 0.0, 321.0, -50.0, 0.0, 510.0, 97.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.d = [0.1, 0.0, 0.0, 0.0, 0.0]
    return msg


def test_camera_info_to_data_and_back():
    msg = _camera_info()
    data = conv.camera_info_to_data(msg)
    assert isinstance(data, CameraInfoData)
    assert (data.width, data.height, data.frame_id) == (640, 192, "left_optical")
    assert data.distortion_model == "plumb_bob"
    assert data.k[1, 1] == 510.0 and data.p[0, 3] == -50.0 and data.p[1, 2] == 97.0
    assert data.d == (0.1, 0.0, 0.0, 0.0, 0.0)
    np.testing.assert_array_equal(data.r, np.eye(3))
    back = conv.camera_info_data_to_msg(data, _header(1, 2, "other"))
    assert back.header.frame_id == "other" and back.header.stamp.sec == 1
    np.testing.assert_array_equal(np.asarray(back.p), np.asarray(msg.p))
    np.testing.assert_array_equal(np.asarray(back.k), np.asarray(msg.k))


def test_camera_info_with_wrong_matrix_size():
    class Info:  # a deserialised message from a broken writer (rclpy would refuse the assignment)
        width, height, d, distortion_model = 4, 4, [], "plumb_bob"
        k, p, r = [1.0] * 9, [1.0] * 11, [0.0] * 9
        header = _header()

    with pytest.raises(CalibrationError):
        conv.camera_info_to_data(Info())


def test_rgb_packing_round_trip_and_layout():
    colours = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [1, 2, 3]]], dtype=np.uint8)
    packed = conv.pack_rgb(colours)
    assert packed.dtype == np.float32
    np.testing.assert_array_equal(packed.view(np.uint32), [[0xFF0000, 0x00FF00, 0x0000FF, 0x010203]])
    np.testing.assert_array_equal(conv.unpack_rgb(packed), colours)


def test_point_cloud_with_colour_and_nan():
    points = RNG.normal(size=(3, 4, 3)).astype(np.float32)
    points[1, 2] = np.nan
    colours = RNG.integers(0, 256, size=(3, 4, 3)).astype(np.uint8)
    msg = conv.points_to_cloud(points, colours, _header())
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (3, 4, 16, 64)
    assert not msg.is_dense and not msg.is_bigendian
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, PointField.FLOAT32, 1), ("y", 4, PointField.FLOAT32, 1),
        ("z", 8, PointField.FLOAT32, 1), ("rgb", 12, PointField.FLOAT32, 1)]
    assert len(msg.data) == 3 * 64
    fields = conv.cloud_to_arrays(msg)
    np.testing.assert_array_equal(np.stack([fields["x"], fields["y"], fields["z"]], axis=-1), points)
    assert np.isnan(fields["z"][1, 2]) and np.isfinite(fields["z"]).sum() == 11
    np.testing.assert_array_equal(conv.unpack_rgb(fields["rgb"]), colours)
    # The first point's bytes, as any PointCloud2 reader sees them.
    first = np.frombuffer(bytes(msg.data)[:16], dtype="<f4")
    np.testing.assert_array_equal(first[:3], points[0, 0])


@pytest.mark.parametrize("with_colour", [True, False])
def test_point_cloud_bytes_equal_a_structured_array_of_the_fields(with_colour):
    # The cloud is written in place as little-endian records; its bytes must be exactly those of
    # the plain per-field layout (x, y, z [, rgb = 0x00RRGGBB]) that readers decode.
    points = RNG.normal(size=(5, 7, 3)).astype(np.float32)
    points[2, 3] = np.nan
    colours = RNG.integers(0, 256, size=(5, 7, 3)).astype(np.uint8) if with_colour else None
    names = ["x", "y", "z"] + (["rgb"] if with_colour else [])
    reference = np.zeros((5, 7), dtype=[(n, "<f4") for n in names])
    for axis, name in enumerate("xyz"):
        reference[name] = points[..., axis]
    if with_colour:
        c = colours.astype(np.uint32)
        reference["rgb"] = ((c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]).view(np.float32)
    assert bytes(conv.points_to_cloud(points, colours).data) == reference.tobytes()


def test_point_cloud_without_colour():
    points = np.zeros((2, 2, 3), dtype=np.float32)
    msg = conv.points_to_cloud(points)
    assert [f.name for f in msg.fields] == ["x", "y", "z"] and msg.point_step == 12 and len(msg.data) == 48


def test_disparity_image_fields():
    disparity = np.full((6, 8), np.nan, dtype=np.float32)
    disparity[1:4, 2:7] = 10.0
    msg = conv.make_disparity_image(disparity, f=500.0, t=0.12, min_disparity=0.6, max_disparity=600.0,
                                    delta_d=1 / 16, header=_header())
    assert (msg.f, msg.t, msg.min_disparity, msg.max_disparity, msg.delta_d) == pytest.approx(
        (500.0, 0.12, 0.6, 600.0, 0.0625))
    assert msg.header.frame_id == "cam_left" and msg.image.header.frame_id == "cam_left"
    assert msg.image.encoding == "32FC1"
    window = msg.valid_window
    assert (window.x_offset, window.y_offset, window.width, window.height) == (2, 1, 5, 3)
    np.testing.assert_array_equal(conv.image_to_array(msg.image), disparity)


def test_disparity_image_without_valid_pixels():
    msg = conv.make_disparity_image(np.full((2, 3), np.nan, np.float32), 1.0, 1.0, 0.0, 1.0, 1.0)
    assert (msg.valid_window.width, msg.valid_window.height) == (0, 0)
