"""sensor_msgs/Image buffers <-> numpy: every encoding, row padding, byte order, errors."""

import array
from types import SimpleNamespace

import numpy as np
import pytest

from ccnext_core.errors import ImageEncodingError
from ccnext_core.stereo.image_encoding import (
    SUPPORTED_ENCODINGS,
    decode_image,
    decode_image_message,
    encode_image,
    image_message_to_rgb8,
    to_rgb8,
)

H, W = 5, 7
LAYOUT = {  # encoding -> (dtype, channels)
    "mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "mono16": (np.uint16, 1), "16UC1": (np.uint16, 1),
    "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "8UC3": (np.uint8, 3), "rgba8": (np.uint8, 4),
    "bgra8": (np.uint8, 4), "32FC1": (np.float32, 1),
}


def sample(encoding, seed=0):
    dtype, channels = LAYOUT[encoding]
    rng = np.random.default_rng(seed)
    shape = (H, W) if channels == 1 else (H, W, channels)
    if dtype is np.float32:
        return rng.normal(size=shape).astype(np.float32)
    return rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)


def padded_buffer(image, pad, big_endian=False):
    """Rows of ``image`` in the given byte order, each followed by ``pad`` junk bytes."""
    order = ">" if big_endian else "<"
    rows = np.ascontiguousarray(image, dtype=image.dtype.newbyteorder(order)).reshape(H, -1).view(np.uint8)
    junk = np.full((H, pad), 0xAB, dtype=np.uint8)
    return rows.shape[1] + pad, np.hstack([rows, junk]).tobytes()


def test_supported_encodings_cover_the_contract():
    assert set(LAYOUT) == set(SUPPORTED_ENCODINGS)


@pytest.mark.parametrize("encoding", sorted(LAYOUT))
@pytest.mark.parametrize("pad", [0, 3])
def test_decode_every_encoding_with_step_padding(encoding, pad):
    image = sample(encoding)
    step, data = padded_buffer(image, pad)
    out = decode_image(H, W, encoding, step, data)
    assert out.shape == image.shape and out.dtype == image.dtype
    np.testing.assert_array_equal(out, image)


@pytest.mark.parametrize("encoding", ["mono16", "16UC1", "32FC1"])
def test_decode_big_endian(encoding):
    image = sample(encoding, seed=1)
    step, data = padded_buffer(image, 2, big_endian=True)
    out = decode_image(H, W, encoding, step, data, is_bigendian=True)
    assert out.dtype.isnative
    np.testing.assert_array_equal(out, image)
    # read as little-endian it must be different: the flag matters
    assert not np.array_equal(decode_image(H, W, encoding, step, data, is_bigendian=False), image)


def test_big_endian_flag_is_irrelevant_for_bytes():
    image = sample("rgb8")
    step, data = padded_buffer(image, 0)
    np.testing.assert_array_equal(decode_image(H, W, "rgb8", step, data, is_bigendian=True), image)


@pytest.mark.parametrize("encoding", sorted(LAYOUT))
def test_encode_decode_round_trip(encoding):
    image = sample(encoding, seed=2)
    step, data = encode_image(image, encoding)
    assert step == W * LAYOUT[encoding][1] * np.dtype(LAYOUT[encoding][0]).itemsize
    assert len(data) == step * H
    np.testing.assert_array_equal(decode_image(H, W, encoding, step, data), image)


def test_encode_is_little_endian():
    step, data = encode_image(np.array([[0x0102]], dtype=">u2"), "mono16")
    assert (step, data) == (2, b"\x02\x01")
    step, data = encode_image(np.array([[1.5]], dtype=np.float64), "32FC1")
    assert data == np.array([1.5], "<f4").tobytes()
    assert encode_image(np.zeros((2, 3, 1), np.uint8), "mono8")[0] == 3


@pytest.mark.parametrize(
    "array_, encoding, pattern",
    [
        (np.zeros((2, 3), np.uint16), "mono8", "mono8 needs dtype uint8, got uint16"),
        (np.zeros((2, 3), np.uint8), "rgb8", r"rgb8 needs a \(H, W, 3\) array"),
        (np.zeros((2, 3, 3), np.uint8), "rgba8", r"rgba8 needs a \(H, W, 4\) array"),
        (np.zeros((2, 3), np.int32), "32FC1", "32FC1 needs dtype float32"),
        (np.zeros((0, 3), np.uint8), "mono8", "zero size"),
        (np.zeros((2, 3), np.uint8), "yuv422", "unsupported image encoding 'yuv422'"),
    ],
)
def test_encode_errors(array_, encoding, pattern):
    with pytest.raises(ImageEncodingError, match=pattern):
        encode_image(array_, encoding)


def test_decode_errors():
    data = bytes(H * W * 3)
    with pytest.raises(ImageEncodingError, match=r"unsupported .* 'bayer_rggb8'; supported: mono8, mono16"):
        decode_image(H, W, "bayer_rggb8", W, data)
    with pytest.raises(ImageEncodingError, match="zero size: 0x5"):
        decode_image(H, 0, "mono8", W, data)
    with pytest.raises(ImageEncodingError, match="zero size"):
        decode_image(0, W, "mono8", W, data)
    with pytest.raises(ImageEncodingError, match=r"step 20 is shorter than one row: .* = 21"):
        decode_image(H, W, "rgb8", 20, data)
    with pytest.raises(ImageEncodingError, match=r"step 13 is shorter than one row: .* 2 byte\(s\) = 14"):
        decode_image(H, W, "mono16", 13, bytes(200))
    with pytest.raises(ImageEncodingError, match=r"has 104 bytes, expected step 21 x height 5 = 105"):
        decode_image(H, W, "rgb8", 21, data[:-1])


def test_data_containers_from_both_message_libraries():
    image = sample("mono16", seed=3)
    step, data = encode_image(image, "mono16")
    for container in (data, bytearray(data), memoryview(data), array.array("B", data),
                      np.frombuffer(data, np.uint8), list(data)):
        np.testing.assert_array_equal(decode_image(H, W, "mono16", step, container), image)
    msg = SimpleNamespace(height=H, width=W, encoding="mono16", step=step, data=array.array("B", data),
                          is_bigendian=0)
    np.testing.assert_array_equal(decode_image_message(msg), image)
    np.testing.assert_array_equal(image_message_to_rgb8(msg)[..., 1], (image >> 8).astype(np.uint8))


def test_encoding_names_are_case_tolerant():
    image = sample("mono8")
    np.testing.assert_array_equal(decode_image(H, W, "MONO8", W, image.tobytes()), image)
    depth = sample("32FC1")
    np.testing.assert_array_equal(decode_image(H, W, "32fc1", W * 4, depth.tobytes()), depth)


def test_to_rgb8():
    rgb = sample("rgb8")
    np.testing.assert_array_equal(to_rgb8(rgb, "rgb8"), rgb)
    np.testing.assert_array_equal(to_rgb8(rgb[..., ::-1], "bgr8"), rgb)
    np.testing.assert_array_equal(to_rgb8(rgb[..., ::-1], "8UC3"), rgb)
    rgba = np.concatenate([rgb, np.full((H, W, 1), 7, np.uint8)], axis=2)
    np.testing.assert_array_equal(to_rgb8(rgba, "rgba8"), rgb)
    bgra = np.concatenate([rgb[..., ::-1], np.full((H, W, 1), 7, np.uint8)], axis=2)
    np.testing.assert_array_equal(to_rgb8(bgra, "bgra8"), rgb)
    grey = sample("mono8")
    out = to_rgb8(grey, "mono8")
    assert out.shape == (H, W, 3) and out.dtype == np.uint8
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], grey)
    grey16 = np.array([[0, 255, 256, 65535]], np.uint16)
    np.testing.assert_array_equal(to_rgb8(grey16, "mono16")[0, :, 0], [0, 0, 1, 255])
    np.testing.assert_array_equal(to_rgb8(grey16.astype(">u2"), "16UC1")[0, :, 2], [0, 0, 1, 255])
    # the result never aliases the input
    out = to_rgb8(rgb, "rgb8")
    out[0, 0, 0] ^= 0xFF
    assert out[0, 0, 0] != rgb[0, 0, 0]


def test_to_rgb8_errors():
    with pytest.raises(ImageEncodingError, match="32FC1 has no defined intensity range"):
        to_rgb8(sample("32FC1"), "32FC1")
    with pytest.raises(ImageEncodingError, match=r"rgb8 image must have 3 channel\(s\)"):
        to_rgb8(np.zeros((H, W), np.uint8), "rgb8")
    with pytest.raises(ImageEncodingError, match="mono16 image must be uint16, got uint8"):
        to_rgb8(np.zeros((H, W), np.uint8), "mono16")


class _Compressed:
    """A sensor_msgs/CompressedImage-like object (format + data, no encoding)."""

    def __init__(self, format_string, data):
        self.format, self.data = format_string, data


@pytest.mark.parametrize("codec", ["jpeg", "png"])
def test_compressed_round_trip(codec):
    from ccnext_core.stereo.image_encoding import decode_compressed, encode_compressed, image_message_to_rgb8

    rng = np.random.default_rng(3)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (200, 30, 10)          # flat colour blocks survive jpeg nearly unchanged
    rgb[:, 32:] = (10, 180, 250)
    rgb[20:28] = rng.integers(0, 255, (8, 64, 3), dtype=np.uint8) if codec == "png" else rgb[20:28]
    fmt, data = encode_compressed(rgb, codec)
    assert fmt == f"rgb8; {codec} compressed bgr8"
    back = decode_compressed(fmt, data)
    assert back.shape == rgb.shape and back.dtype == np.uint8
    if codec == "png":
        np.testing.assert_array_equal(back, rgb)
    else:
        assert np.abs(back.astype(int) - rgb.astype(int)).mean() < 3
    np.testing.assert_array_equal(image_message_to_rgb8(_Compressed(fmt, data)), back)
    np.testing.assert_array_equal(decode_compressed(codec, data), back)  # old drivers: bare "jpeg"/"png"


def test_compressed_errors_name_the_problem():
    from ccnext_core.stereo.image_encoding import decode_compressed, encode_compressed

    _, data = encode_compressed(np.zeros((8, 8, 3), np.uint8), "png")
    with pytest.raises(ImageEncodingError, match="unsupported compressed image format"):
        decode_compressed("tiff", data)
    with pytest.raises(ImageEncodingError, match="compressedDepth"):
        decode_compressed("16UC1; compressedDepth png", data)
    with pytest.raises(ImageEncodingError, match="no data"):
        decode_compressed("png", b"")
    with pytest.raises(ImageEncodingError, match=r"data is unknown \(first bytes 00 00.*not jpeg or png"):
        decode_compressed("jpeg", b"\x00" * 100)
    with pytest.raises(ImageEncodingError, match="could not be decoded"):
        decode_compressed("png", data[:40])  # IHDR intact, the pixels cut off


def test_compressed_grey_png_is_replicated():
    import cv2

    from ccnext_core.stereo.image_encoding import decode_compressed

    grey = np.arange(64, dtype=np.uint8).reshape(8, 8)
    ok, buf = cv2.imencode(".png", grey)
    assert ok
    rgb = decode_compressed("mono8; png compressed mono8", buf.tobytes())
    assert rgb.shape == (8, 8, 3)
    np.testing.assert_array_equal(rgb[:, :, 1], grey)
