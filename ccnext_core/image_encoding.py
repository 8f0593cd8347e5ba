"""sensor_msgs/Image buffers <-> numpy arrays, without ROS.

The functions take the message fields (height, width, encoding, step, data, is_bigendian), so
rclpy messages, rosbags messages and plain bytes all work; ``decode_image_message`` and
``image_message_to_rgb8`` read those fields from any object that has them. sensor_msgs/CompressedImage
(image_transport's ``compressed``: jpeg / png) goes through ``decode_compressed`` / ``encode_compressed``.

Row layout: row ``v`` starts at byte ``v * step``; ``step`` may exceed
``width * channels * bytes_per_channel`` (padding at the end of each row is skipped).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .errors import ImageEncodingError


class _Layout(NamedTuple):
    dtype: str  # numpy kind + size without byte order, e.g. "u2"
    channels: int


_LAYOUTS = {
    "mono8": _Layout("u1", 1),
    "mono16": _Layout("u2", 1),
    "rgb8": _Layout("u1", 3),
    "bgr8": _Layout("u1", 3),
    "rgba8": _Layout("u1", 4),
    "bgra8": _Layout("u1", 4),
    "32FC1": _Layout("f4", 1),
    "16UC1": _Layout("u2", 1),
    "8UC1": _Layout("u1", 1),
    "8UC3": _Layout("u1", 3),
}

SUPPORTED_ENCODINGS = tuple(_LAYOUTS)

# ROS spells these case-sensitively; a driver that upper-cases "MONO8" still means mono8.
_BY_LOWER = {name.lower(): name for name in _LAYOUTS}


def _layout(encoding: str) -> tuple[str, _Layout]:
    name = _BY_LOWER.get(str(encoding).lower())
    if name is None:
        raise ImageEncodingError(
            f"unsupported image encoding {encoding!r}; supported: {', '.join(SUPPORTED_ENCODINGS)}"
        )
    return name, _LAYOUTS[name]


def _kind(dtype: np.dtype) -> str:
    """dtype without byte order, in the _Layout spelling ("u2", "f4")."""
    return f"{dtype.kind}{dtype.itemsize}"


def _as_bytes(data: Any) -> np.ndarray:
    """A flat uint8 view of a message's data (bytes, bytearray, array.array, numpy array or list of ints)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast("B"), dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def decode_image(height: int, width: int, encoding: str, step: int, data: Any,
                 is_bigendian: bool = False) -> np.ndarray:
    """Image buffer -> (height, width) or (height, width, channels) array in native byte order.

    dtype: uint8 (mono8, 8UC1, rgb8, bgr8, rgba8, bgra8, 8UC3), uint16 (mono16, 16UC1),
    float32 (32FC1). Channels keep the encoding's order (bgr8 stays BGR; see ``to_rgb8``).
    Returns a view of ``data`` where possible (read-only if ``data`` is), else a copy.
    Raises ImageEncodingError for an unsupported encoding, zero size, a step shorter than a row,
    or data shorter than ``step * height``.
    """
    name, layout = _layout(encoding)
    height, width, step = int(height), int(width), int(step)
    if height <= 0 or width <= 0:
        raise ImageEncodingError(f"{name} image has zero size: {width}x{height}")
    dtype = np.dtype(("<" if not is_bigendian else ">") + layout.dtype)
    row_bytes = width * layout.channels * dtype.itemsize
    if step < row_bytes:
        raise ImageEncodingError(
            f"{name} image step {step} is shorter than one row: width {width} x {layout.channels} channel(s) "
            f"x {dtype.itemsize} byte(s) = {row_bytes}"
        )
    flat = _as_bytes(data)
    if flat.size < step * height:
        raise ImageEncodingError(
            f"{name} image data has {flat.size} bytes, expected step {step} x height {height} "
            f"= {step * height}"
        )
    rows = flat[: step * height].reshape(height, step)[:, :row_bytes]
    shape = (height, width, layout.channels) if layout.channels > 1 else (height, width)
    image = rows.view(dtype).reshape(shape)
    if not dtype.isnative:
        image = image.astype(dtype.newbyteorder("="))
    return image


def encode_image(array: np.ndarray, encoding: str) -> tuple[int, bytes]:
    """(H, W) or (H, W, C) array -> (step, data): tightly packed rows, little-endian (is_bigendian = 0).

    The array must already have the encoding's dtype and channel count (32FC1 accepts any float
    array and stores float32); nothing is scaled or reordered.
    """
    name, layout = _layout(encoding)
    array = np.asarray(array)
    if layout.dtype == "f4" and np.issubdtype(array.dtype, np.floating):
        array = array.astype(np.float32, copy=False)
    if array.ndim == 3 and array.shape[2] == 1 and layout.channels == 1:
        array = array[:, :, 0]
    expected_ndim = 2 if layout.channels == 1 else 3
    if array.ndim != expected_ndim or (expected_ndim == 3 and array.shape[2] != layout.channels):
        shape = "(H, W)" if layout.channels == 1 else f"(H, W, {layout.channels})"
        raise ImageEncodingError(f"{name} needs a {shape} array, got shape {array.shape}")
    if _kind(array.dtype) != layout.dtype:
        raise ImageEncodingError(f"{name} needs dtype {np.dtype(layout.dtype)}, got {array.dtype}")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ImageEncodingError(f"{name} image has zero size: shape {array.shape}")
    little = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    return array.shape[1] * layout.channels * array.dtype.itemsize, little.tobytes()


def to_rgb8(array: np.ndarray, encoding: str) -> np.ndarray:
    """A decoded image -> (H, W, 3) uint8 RGB, a new array.

    Grey is replicated to three channels, 16-bit grey is scaled to 8 bit by ``>> 8``, alpha is
    dropped, BGR is swapped. 8UC3 is taken as BGR (what OpenCV produces). 32FC1 has no defined
    intensity range and is rejected.
    """
    name, layout = _layout(encoding)
    array = np.asarray(array)
    if name == "32FC1":
        raise ImageEncodingError("32FC1 has no defined intensity range; cannot convert it to rgb8")
    if layout.channels == 1 and array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    expected = 2 if layout.channels == 1 else 3
    if array.ndim != expected or (expected == 3 and array.shape[2] != layout.channels):
        raise ImageEncodingError(
            f"{name} image must have {layout.channels} channel(s), got shape {array.shape}"
        )
    if _kind(array.dtype) != layout.dtype:
        raise ImageEncodingError(f"{name} image must be {np.dtype(layout.dtype)}, got {array.dtype}")
    if layout.channels == 1:
        grey = (array >> 8).astype(np.uint8) if array.dtype.itemsize == 2 else array
        return np.repeat(grey[:, :, None], 3, axis=2)
    if name in ("bgr8", "bgra8", "8UC3"):
        return array[:, :, 2::-1].copy()
    return array[:, :, :3].copy()


def decode_image_message(msg: Any) -> np.ndarray:
    """``decode_image`` on the fields of a sensor_msgs/Image-like object (rclpy or rosbags)."""
    return decode_image(msg.height, msg.width, msg.encoding, msg.step, msg.data, bool(msg.is_bigendian))


def image_message_to_rgb8(msg: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a sensor_msgs/Image- or sensor_msgs/CompressedImage-like object.

    A message with a ``format`` field and no ``encoding`` is taken as a CompressedImage.
    """
    if is_compressed_message(msg):
        return decode_compressed(msg.format, msg.data)
    return to_rgb8(decode_image_message(msg), msg.encoding)


# sensor_msgs/CompressedImage: image_transport's compressed plugin writes ``format`` as
# "<original encoding>; <jpeg|png> compressed <encoding the codec holds>", older drivers just "jpeg" / "png".
COMPRESSED_FORMATS = ("jpeg", "png")


def is_compressed_message(msg: Any) -> bool:
    """True for a sensor_msgs/CompressedImage-like object (``format`` field, no ``encoding``)."""
    return hasattr(msg, "format") and not hasattr(msg, "encoding")


def compressed_codec(format_string: str) -> str:
    """"jpeg" or "png" from a CompressedImage ``format``; raises ImageEncodingError for anything else."""
    text = str(format_string).lower()
    if "compresseddepth" in text:
        raise ImageEncodingError(
            f"compressedDepth images ({format_string!r}) hold depth, not a camera image; use the raw or "
            f"compressed transport of the rectified image")
    words = text.replace(";", " ").split()
    for codec in COMPRESSED_FORMATS:
        if codec in words or (codec == "jpeg" and "jpg" in words):
            return codec
    raise ImageEncodingError(
        f"unsupported compressed image format {format_string!r}; supported: jpeg, png")


def decode_compressed(format_string: str, data: Any) -> np.ndarray:
    """CompressedImage ``format`` + ``data`` (jpeg or png bytes) -> (H, W, 3) uint8 RGB.

    Grey images are replicated to three channels; 16-bit png is scaled to 8 bit by ``>> 8`` like
    ``to_rgb8``. Raises ImageEncodingError naming the problem (format, empty or undecodable data).
    """
    import cv2  # OpenCV is needed only for compressed transport

    compressed_codec(format_string)
    flat = _as_bytes(data)
    if flat.size == 0:
        raise ImageEncodingError(f"compressed image ({format_string}) has no data")
    image = cv2.imdecode(flat, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageEncodingError(
            f"compressed image ({format_string}, {flat.size} bytes) could not be decoded")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def encode_compressed(rgb: np.ndarray, codec: str = "jpeg", quality: int = 95) -> tuple[str, bytes]:
    """(H, W, 3) uint8 RGB -> (format, data) of a sensor_msgs/CompressedImage as image_transport writes it.

    ``codec``: "jpeg" (``quality`` 1-100) or "png" (lossless, ``quality`` ignored).
    """
    import cv2

    if codec not in COMPRESSED_FORMATS:
        raise ImageEncodingError(f"unsupported compression {codec!r}; supported: jpeg, png")
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ImageEncodingError(
            f"compression needs an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == "jpeg" else []
    ok, buffer = cv2.imencode("." + ("jpg" if codec == "jpeg" else "png"), rgb[:, :, ::-1], params)
    if not ok:
        raise ImageEncodingError(f"OpenCV could not {codec}-compress a {rgb.shape[1]}x{rgb.shape[0]} image")
    return f"rgb8; {codec} compressed bgr8", buffer.tobytes()


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, extended, progressive, lossless, ...); not DHT/JPG/DAC.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def compressed_image_size(data: Any) -> tuple[int, int] | None:
    """(width, height) from the header of png or jpeg bytes, without decoding; None if not found."""
    raw = _as_bytes(data)
    head = raw[:24].tobytes()
    if head.startswith(_PNG_SIGNATURE) and len(head) >= 24 and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if raw.size < 4 or raw[0] != 0xFF or raw[1] != 0xD8:
        return None
    i = 2
    while i + 9 <= raw.size:  # marker segments: FF, marker, 2-byte big-endian length
        if raw[i] != 0xFF:
            return None
        marker = int(raw[i + 1])
        if marker == 0xFF:            # fill byte
            i += 1
            continue
        if marker in _JPEG_SOF:
            return int(raw[i + 7]) << 8 | int(raw[i + 8]), int(raw[i + 5]) << 8 | int(raw[i + 6])
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:   # markers without a length
            i += 2
            continue
        i += 2 + (int(raw[i + 2]) << 8 | int(raw[i + 3]))
    return None


def image_message_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) an Image or CompressedImage message claims, read without decoding (None if unknown)."""
    if is_compressed_message(msg):
        return compressed_image_size(msg.data)
    return int(msg.width), int(msg.height)
