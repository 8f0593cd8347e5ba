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

from ccnext_core.errors import ImageEncodingError

from .image_header import compressed_size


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


def image_message_to_rgb8(msg: Any, max_pixels: int | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a sensor_msgs/Image- or sensor_msgs/CompressedImage-like object.

    A message with a ``format`` field and no ``encoding`` is taken as a CompressedImage, decoded
    only within ``max_pixels`` (default ``DEFAULT_MAX_PIXELS``; see ``decode_compressed``).
    """
    if is_compressed_message(msg):
        return decode_compressed(msg.format, msg.data, max_pixels)
    return to_rgb8(decode_image_message(msg), msg.encoding)


# The node's max_image_pixels default: 4096 x 4096. Decoding a compressed image never goes beyond a bound.
DEFAULT_MAX_PIXELS = 16_777_216


class ImageTooLargeError(ImageEncodingError):
    """A compressed image's header announces more pixels than the decoder is allowed to allocate."""


def megapixels(pixels: int, limit: int) -> tuple[str, str]:
    """("N MP", "M MP") of an image of ``pixels`` over a bound of ``limit`` pixels, with as many
    decimals as it takes for the two to differ, and the bound never shown as 0 (up to 6: one pixel):
    one decimal made 640x192 = 122880 px "0.1 MP is over max_image_pixels (0.1 MP)"."""
    for decimals in range(1, 7):
        shown, bound = f"{pixels / 1e6:.{decimals}f}", f"{limit / 1e6:.{decimals}f}"
        if shown != bound and float(bound) > 0:
            break
    return f"{shown} MP", f"{bound} MP"


def too_many_pixels(width: int, height: int, limit: int, compressed: bool) -> str:
    """The line of an image over ``max_image_pixels`` (docs/DEPTH_NODE.md's bad-input table): a
    CompressedImage is "refused without decoding", a raw Image "dropped"."""
    shown, bound = megapixels(width * height, limit)
    if compressed:
        return (f"compressed image of {width}x{height} = {shown} is over max_image_pixels ({bound}); "
                "refused without decoding")
    return f"image of {width}x{height} = {shown} is over max_image_pixels ({bound}); image dropped"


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


def decode_compressed(format_string: str, data: Any, max_pixels: int | None = None) -> np.ndarray:
    """CompressedImage ``format`` + ``data`` (jpeg or png bytes) -> (H, W, 3) uint8 RGB.

    The size is read from the header first (``image_header.compressed_size``, as libjpeg / libpng
    read it); data whose size cannot be read, of any other format, or of more than ``max_pixels``
    (width x height; default ``DEFAULT_MAX_PIXELS``) is refused before OpenCV allocates anything:
    ImageTooLargeError for the size, ImageEncodingError naming the problem otherwise (format, empty,
    malformed header, undecodable data, a decoded size other than the header's).
    Grey images are replicated to three channels; 16-bit png is scaled to 8 bit by ``>> 8`` like
    ``to_rgb8``.
    """
    import cv2  # OpenCV is needed only for compressed transport

    compressed_codec(format_string)
    flat = _as_bytes(data)
    if flat.size == 0:
        raise ImageEncodingError(f"compressed image ({format_string}) has no data")
    width, height = compressed_size(flat.tobytes())
    limit = DEFAULT_MAX_PIXELS if max_pixels is None else int(max_pixels)
    if width * height > limit:
        raise ImageTooLargeError(too_many_pixels(width, height, limit, compressed=True))
    image = cv2.imdecode(flat, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageEncodingError(
            f"compressed image ({format_string}, {flat.size} bytes) could not be decoded")
    if image.shape[:2] != (height, width):
        raise ImageEncodingError(f"compressed image decoded to {image.shape[1]}x{image.shape[0]}, its header "
                                 f"says {width}x{height}")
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


def compressed_image_size(data: Any) -> tuple[int, int] | None:
    """(width, height) from the header of png or jpeg bytes, without decoding; None if it cannot be read
    (``image_header.compressed_size`` says why)."""
    try:
        return compressed_size(_as_bytes(data).tobytes())
    except ImageEncodingError:
        return None


def image_message_size(msg: Any) -> tuple[int, int] | None:
    """(width, height) an Image or CompressedImage message claims, read without decoding (None if unknown)."""
    if is_compressed_message(msg):
        return compressed_image_size(msg.data)
    return int(msg.width), int(msg.height)
