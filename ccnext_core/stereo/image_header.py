"""The size of a compressed image read from its header the way its decoder reads it, before decoding.

OpenCV's ``imdecode`` picks a decoder by the first bytes (JPEG ``FF D8 FF``, PNG's 8-byte signature,
but also BMP, TIFF, WebP, PNM, HDR, ...) and allocates what the header announces. So a guard on the
pixel count must read the size exactly as that decoder will, and refuse what it cannot read:

- JPEG: libjpeg's marker walk (``jdmarker.c``). After SOI, each marker is found by skipping any
  bytes other than 0xFF (libjpeg warns "extraneous bytes" and goes on), then fill bytes 0xFF; an
  ``FF 00`` pair is skipped as data. The first SOFn (SOF0-3, 5-7, 9-11, 13-15) gives the size.
  APPn, COM, DQT, DHT, DAC, DRI and DNL are skipped by their length; RSTn and TEM have none.
  SOS or EOI before a SOFn, a second SOI, or an unknown marker end the walk (libjpeg fails there
  too). A height of 0 (to be set by a DNL marker later) is refused: libjpeg cannot decode it.
- PNG: the IHDR chunk, which must come first (libpng refuses anything else).
- Any other format is refused, naming it.

``file_image_size`` also reads the image files a dataset folder may hold (``ccnext-bag convert``):
binary and ASCII PNM (P1-P6: width and height are the first two numbers after the magic, ``#``
comments to the end of a line), BMP (the DIB header's width and |height|; a negative height is
top-down) and classic TIFF (ImageWidth and ImageLength of the first directory, the page OpenCV
decodes: each once, as one SHORT or LONG, since libtiff takes the first of two entries and more types;
tiles larger than the image are refused, since the decoder allocates a whole one); BigTIFF and any
other format are refused.
"""

from __future__ import annotations

from ccnext_core.errors import ImageEncodingError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"   # what OpenCV's JPEG decoder checks

# JPEG start-of-frame markers; 0xC4 (DHT), 0xC8 (JPG) and 0xCC (DAC) share the range but are not frames.
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_NO_LENGTH = frozenset(range(0xD0, 0xD8)) | {0x01}           # RST0-7, TEM
_SKIPPED = frozenset(range(0xE0, 0xF0)) | {0xFE, 0xDB, 0xC4, 0xCC, 0xDD, 0xDC}  # APPn COM DQT DHT DAC DRI DNL

# Formats OpenCV may decode, by their first bytes, to say what was given instead of jpeg / png.
_OTHER_FORMATS = (
    (b"BM", "BMP"), (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"), (b"RIFF", "WebP (RIFF)"),
    (b"#?RADIANCE", "Radiance HDR"), (b"#?RGBE", "Radiance HDR"), (b"\x00\x00\x00\x0cjP  ", "JPEG 2000"),
    (b"\xff\x4f\xff\x51", "JPEG 2000 codestream"), (b"v/1\x01", "OpenEXR"),
    (b"\x59\xa6\x6a\x95", "Sun raster"),
    (b"GIF8", "GIF"), (b"P7", "PAM"), (b"PF", "PFM"), (b"Pf", "PFM"),
    (b"P1", "PNM"), (b"P2", "PNM"), (b"P3", "PNM"), (b"P4", "PNM"), (b"P5", "PNM"), (b"P6", "PNM"),
)


def image_format(data: bytes) -> str:
    """"jpeg", "png", or a short name of what the bytes are (for messages)."""
    if data.startswith(JPEG_SIGNATURE):
        return "jpeg"
    if data.startswith(PNG_SIGNATURE):
        return "png"
    for magic, name in _OTHER_FORMATS:
        if data.startswith(magic):
            return name
    return f"unknown (first bytes {data[:8].hex(' ') or 'none'})"


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 33:
        raise ImageEncodingError(f"png header truncated ({len(data)} bytes, IHDR needs 33)")
    length, kind = int.from_bytes(data[8:12], "big"), data[12:16]
    if kind != b"IHDR" or length != 13:
        raise ImageEncodingError(f"png does not start with a 13-byte IHDR chunk (found {kind!r}, "
                                 f"{length} bytes)")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if not (0 < width < 1 << 31 and 0 < height < 1 << 31):
        raise ImageEncodingError(f"png IHDR gives an invalid size {width}x{height}")
    return width, height


def _next_marker(data: bytes, i: int) -> tuple[int, int]:
    """(marker, offset after it) from ``i`` on, as libjpeg's next_marker finds it; marker -1 at the end."""
    n = len(data)
    while True:
        while i < n and data[i] != 0xFF:     # extraneous bytes
            i += 1
        while i < n and data[i] == 0xFF:     # fill bytes
            i += 1
        if i >= n:
            return -1, n
        marker = data[i]
        i += 1
        if marker != 0:                      # FF 00 is stuffed data, not a marker
            return marker, i


def _jpeg_size(data: bytes) -> tuple[int, int]:
    n, i = len(data), 2                      # after SOI (FF D8)
    while True:
        marker, i = _next_marker(data, i)
        if marker < 0:
            raise ImageEncodingError("jpeg header truncated before its frame header (SOFn)")
        if marker in _SOF:
            if i + 7 > n:
                raise ImageEncodingError(f"jpeg frame header (SOF{marker - 0xC0}) truncated")
            height = data[i + 3] << 8 | data[i + 4]
            width = data[i + 5] << 8 | data[i + 6]
            if width == 0 or height == 0:
                raise ImageEncodingError(f"jpeg frame header gives size {width}x{height} (a height set later "
                                         "by a DNL marker is not supported)")
            return width, height
        if marker in _NO_LENGTH:
            continue
        if marker in _SKIPPED:
            if i + 2 > n:
                raise ImageEncodingError(f"jpeg header truncated in marker 0x{marker:02X}")
            length = data[i] << 8 | data[i + 1]
            if length < 2:
                raise ImageEncodingError(f"jpeg marker 0x{marker:02X} has an invalid length {length}")
            i += length
            continue
        names = {0xD8: "a second SOI", 0xD9: "EOI", 0xDA: "SOS"}
        what = names.get(marker, f"unknown marker 0x{marker:02X}")
        raise ImageEncodingError(f"jpeg header has {what} before its frame header (SOFn)")


def compressed_size(data: bytes) -> tuple[int, int]:
    """(width, height) from the header of jpeg or png bytes, read as the decoder reads it.

    Raises ImageEncodingError naming the problem when no size can be read (truncated or malformed
    header) or the bytes are another format (OpenCV might decode it, but its size is not checked).
    """
    kind = image_format(data)
    if kind == "jpeg":
        return _jpeg_size(data)
    if kind == "png":
        return _png_size(data)
    raise ImageEncodingError(f"compressed image data is {kind}, not jpeg or png; refused without decoding")


def _pnm_size(data: bytes) -> tuple[int, int]:
    numbers: list[int] = []
    i, n = 2, min(len(data), 4096)   # a PNM header is a few dozen bytes; comments may lengthen it
    while len(numbers) < 2 and i < n:
        c = data[i:i + 1]
        if c == b"#":
            while i < n and data[i:i + 1] not in (b"\n", b"\r"):
                i += 1
        elif c.isspace():
            i += 1
        elif c.isdigit():
            start = i
            while i < n and data[i:i + 1].isdigit():
                i += 1
            numbers.append(int(data[start:i]))
        else:
            raise ImageEncodingError(f"PNM header has {c!r} where its size should be")
    if len(numbers) < 2 or not all(0 < v < 1 << 31 for v in numbers):
        raise ImageEncodingError("PNM header gives no valid size")
    return numbers[0], numbers[1]


def _bmp_size(data: bytes) -> tuple[int, int]:
    if len(data) < 26:
        raise ImageEncodingError(f"BMP header truncated ({len(data)} bytes)")
    header = int.from_bytes(data[14:18], "little")
    if header == 12:   # OS/2 BITMAPCOREHEADER: 16-bit unsigned sizes
        width, height = int.from_bytes(data[18:20], "little"), int.from_bytes(data[20:22], "little")
    else:
        width = int.from_bytes(data[18:22], "little", signed=True)
        height = abs(int.from_bytes(data[22:26], "little", signed=True))
    if width <= 0 or height <= 0:
        raise ImageEncodingError(f"BMP header gives an invalid size {width}x{height}")
    return width, height


# TIFF tags read: ImageWidth, ImageLength, TileWidth, TileLength
_TIFF_TAGS = {256: "ImageWidth", 257: "ImageLength", 322: "TileWidth", 323: "TileLength"}
_TIFF_MIN_TILE_PIXELS = 1 << 16   # a 256x256 tile: what GDAL and libvips write even for a small image


def _tiff_size(data: bytes) -> tuple[int, int]:
    order = "little" if data[:2] == b"II" else "big"   # image_format saw the magic with version 42
    ifd = int.from_bytes(data[4:8], order)
    if ifd + 2 > len(data):
        raise ImageEncodingError("TIFF's first directory lies past the end of the data")
    count = int.from_bytes(data[ifd:ifd + 2], order)
    found: dict[int, int] = {}
    for k in range(count):
        entry = data[ifd + 2 + 12 * k: ifd + 14 + 12 * k]
        if len(entry) < 12:
            break
        tag, kind = int.from_bytes(entry[0:2], order), int.from_bytes(entry[2:4], order)
        if tag not in _TIFF_TAGS:
            continue
        # libtiff uses the first of two entries of a tag (and takes BYTE or signed types too): a directory
        # giving ImageWidth 20000, then 64, decoded 20000x20000 while a last-wins reader saw 64
        if tag in found:
            raise ImageEncodingError(f"TIFF's first directory gives {_TIFF_TAGS[tag]} twice; refused")
        if kind not in (3, 4) or int.from_bytes(entry[4:8], order) != 1:
            raise ImageEncodingError(f"TIFF's {_TIFF_TAGS[tag]} is not one SHORT or LONG (type {kind}, "
                                     f"count {int.from_bytes(entry[4:8], order)}); "
                                     "refused")
        found[tag] = int.from_bytes(entry[8:10] if kind == 3 else entry[8:12], order)
    if 256 not in found or 257 not in found or not (found[256] > 0 and found[257] > 0):
        raise ImageEncodingError("TIFF's first directory gives no valid ImageWidth / ImageLength")
    width, height = found[256], found[257]
    # OpenCV allocates one whole tile however small the image: 8192x8192 tiles on a 64x48 image took
    # 600 MB. Tiles up to the image's area (or 256x256) keep that within the pixel limit on the image.
    tile_w, tile_h = found.get(322, 0), found.get(323, 0)
    if tile_w * tile_h > max(width * height, _TIFF_MIN_TILE_PIXELS):
        raise ImageEncodingError(f"TIFF tiles of {tile_w}x{tile_h} are larger than its {width}x{height} "
                                 "image; refused")
    return width, height


def file_image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of an image file's bytes, from its header: jpeg, png, PNM, BMP or TIFF.

    Raises ImageEncodingError for a header it cannot read and for any other format."""
    kind = image_format(data)
    if kind in ("jpeg", "png"):
        return compressed_size(data)
    readers = {"PNM": _pnm_size, "BMP": _bmp_size, "TIFF": _tiff_size}
    if kind not in readers:
        raise ImageEncodingError(f"image data is {kind}, not jpeg, png, PNM, BMP or TIFF; refused without "
                                 "decoding")
    return readers[kind](data)


__all__ = ["JPEG_SIGNATURE", "PNG_SIGNATURE", "compressed_size", "file_image_size", "image_format"]
