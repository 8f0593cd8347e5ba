"""Robot mask: an image of the left view whose zero pixels are never given a depth (the robot's body).

A mask is a PNG (meant: lossless; JPEG is read too) of the left image's size, as the outputs see it
(rectified with `rectify: true`). A pixel whose colour channels are all zero is masked (alpha
ignored); any other value keeps the pixel.

`load_mask` reads the file through `ccnext_core.paths.read_regular_file` (a FIFO, socket or device is
refused at once, never waited on) and takes its size from the header (`image_header.compressed_size`,
as the decoder reads it) before decoding: a mask of more than `max_pixels` pixels, the limit images
from topics have (`max_image_pixels`), is refused without allocating its pixels. Nothing is cached:
the caller keeps the mask it uses, so a refused one leaves nothing in memory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ccnext_core.errors import ImageEncodingError, MaskError
from ccnext_core.paths import check_regular_file, read_regular_file, shown_path

from .image_encoding import megapixels
from .image_header import compressed_size, image_format

DEFAULT_MAX_PIXELS = 16_777_216
# A PNG of max_pixels RGBA 16-bit pixels that does not compress is about 8 bytes a pixel.
_BYTES_PER_PIXEL_MAX = 8
_WHAT = "mask"


class _HeaderError(MaskError):
    """The mask's header refuses it (not PNG / JPEG, too many pixels): said as it is, not as unreadable."""


def load_mask(path: str | Path, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """(H, W) bool of the image at `path`: True = keep, False = masked (zero). Raises MaskError naming
    the file: not a regular file, unreadable, not PNG / JPEG, over `max_pixels`, undecodable."""
    import cv2

    path = Path(path).expanduser()
    shown = shown_path(path)   # escaped and bounded: the path may come from a remote parameter change

    def pixels(data: bytes) -> tuple[int, int]:
        try:
            width, height = compressed_size(data)
        except ImageEncodingError as err:
            raise _HeaderError(f"{shown}: not an image OpenCV can read as a mask ({err}); expected a PNG "
                               "of the left image's size") from err
        if width * height > max_pixels:
            size, bound = megapixels(width * height, max_pixels)
            raise _HeaderError(f"{shown}: the mask is {width}x{height} = {size}, over "
                               f"max_image_pixels ({bound}); refused without decoding")
        return width, height

    def head_limit(head: bytes) -> int | None:
        """From the first MiB: refused there (not PNG/JPEG, too many pixels), or the bytes its size
        allows; so a huge file is never read whole (max_image_pixels may be set to 2^31)."""
        try:
            width, height = pixels(head)
        except _HeaderError:
            if image_format(head) == "jpeg":   # its size may come after a long EXIF: read whole, check then
                return None
            raise
        return _BYTES_PER_PIXEL_MAX * width * height + (1 << 20)

    try:
        check_regular_file(path, _WHAT, MaskError)   # stat only: a FIFO is not even opened
        data = read_regular_file(path, _WHAT, MaskError, _BYTES_PER_PIXEL_MAX * max_pixels + (1 << 20),
                                 head_limit)
    except _HeaderError:
        raise
    except MaskError as err:
        reason = str(err).removeprefix(f"{_WHAT} {shown} ")
        raise MaskError(f"{shown}: cannot read the mask: {reason}") from err
    width, height = pixels(data)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    del data
    if image is None or image.size == 0:
        raise MaskError(f"{shown}: not an image OpenCV can read (expected a PNG of the left image's size)")
    if image.shape[:2] != (height, width):
        raise MaskError(f"{shown}: the mask decoded to {image.shape[1]}x{image.shape[0]}, its header says "
                        f"{width}x{height}")
    if image.ndim == 3:
        colour = image[..., :3] if image.shape[2] >= 3 else image[..., :1]
        keep = np.any(colour != 0, axis=2)
    else:
        keep = image != 0
    keep.setflags(write=False)
    return keep


def mask_size_problem(keep: np.ndarray, width: int, height: int, path: str | Path = "mask") -> str | None:
    """None when `keep` (H, W) fits images of width x height, else the one-line problem."""
    if keep.shape == (height, width):
        return None
    return (f"{shown_path(path)} is {keep.shape[1]}x{keep.shape[0]} but the left images are "
            f"{width}x{height}; the mask must have the left image's size")


def apply_mask(values: np.ndarray, keep: np.ndarray | None, fill: float = np.nan) -> np.ndarray:
    """`values` (H, W) with `fill` (NaN: invalid) where `keep` is False; unchanged when keep is None."""
    if keep is None:
        return values
    return np.where(keep, values, np.asarray(fill, dtype=values.dtype))
