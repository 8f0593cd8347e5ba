"""The compressed-image size guard: headers read as libjpeg / libpng read them, refused when unreadable;
the image files of a dataset folder (PNM, BMP, TIFF) sized from their headers too."""

import re

import crafted_images as crafted
import cv2
import numpy as np
import pytest

from ccnext_core.errors import ImageEncodingError
from ccnext_core.stereo.image_encoding import ImageTooLargeError, decode_compressed
from ccnext_core.stereo.image_header import compressed_size, file_image_size, image_format

SIZE = (crafted.WIDTH, crafted.HEIGHT)


def _decoded_size(data: bytes) -> tuple[int, int]:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None
    return image.shape[1], image.shape[0]


# What OpenCV decodes, the header walk sizes the same, junk and fill bytes included.
DECODABLE = {
    "baseline jpeg": crafted.jpeg(),
    "progressive jpeg (SOF2)": crafted.jpeg(progressive=True),
    "junk bytes after APP0": crafted.with_junk_after_app0(crafted.jpeg()),
    "fill bytes 0xFF after APP0": crafted.with_junk_after_app0(crafted.jpeg(), b"\xff\xff\xff"),
    "a stuffed FF 00 between segments": crafted.with_junk_after_app0(crafted.jpeg(), b"\xff\x00\x12"),
    "junk after APP0 in a progressive jpeg": crafted.with_junk_after_app0(crafted.jpeg(progressive=True)),
    "png": crafted.png(),
}


@pytest.mark.parametrize("name", sorted(DECODABLE))
def test_header_size_is_the_decoded_size(name):
    data = DECODABLE[name]
    assert compressed_size(data) == _decoded_size(data) == SIZE


def test_the_issue_case_20000_squared_with_junk_after_app0_is_sized_not_decoded(monkeypatch):
    data = crafted.huge_jpeg_with_junk()
    assert len(data) < 2000                        # crafted header, no 1.2 GB anywhere
    assert compressed_size(data) == (20000, 20000)

    def no_decode(*args):
        raise AssertionError("cv2.imdecode was called on an image over max_image_pixels")

    monkeypatch.setattr(cv2, "imdecode", no_decode)
    message = r"20000x20000 = 400.0 MP is over max_image_pixels \(16.8 MP\)"
    with pytest.raises(ImageTooLargeError, match=message):
        decode_compressed("jpeg", data)


def test_a_huge_png_ihdr_is_refused_before_decoding(monkeypatch):
    data = crafted.png_with_size(crafted.png(), 100_000, 100_000)
    assert compressed_size(data) == (100_000, 100_000)
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded"))
    with pytest.raises(ImageTooLargeError, match="100000x100000"):
        decode_compressed("png", data, max_pixels=10_000_000)


def test_max_pixels_is_the_callers_bound():
    data = crafted.jpeg()
    assert decode_compressed("jpeg", data, max_pixels=SIZE[0] * SIZE[1]).shape == (SIZE[1], SIZE[0], 3)
    with pytest.raises(ImageTooLargeError, match="40x24"):
        decode_compressed("jpeg", data, max_pixels=SIZE[0] * SIZE[1] - 1)


def _truncated_in_sof() -> bytes:
    data = crafted.jpeg()
    return data[:crafted.sof_offset(data) + 6]


UNREADABLE = {
    "jpeg cut inside APP0": (crafted.jpeg()[:10], "truncated"),
    "jpeg cut before its SOF": (crafted.jpeg()[:crafted.app0_end(crafted.jpeg()) + 2], "truncated"),
    "jpeg cut inside its SOF": (_truncated_in_sof(), r"SOF0\) truncated"),
    "jpeg with height 0 (DNL)": (crafted.with_size(crafted.jpeg(), 40, 0), "DNL"),
    "jpeg with SOS before SOF": (b"\xff\xd8\xff\xda\x00\x08" + b"\x00" * 20, "SOS before its frame header"),
    "jpeg with EOI before SOF": (b"\xff\xd8\xff\xd9", "EOI before"),
    "jpeg with an unknown marker": (b"\xff\xd8\xff\xf3\x00\x04\x00\x00", "unknown marker 0xF3"),
    "jpeg with a segment length < 2": (b"\xff\xd8\xff\xe1\x00\x01" + b"\x00" * 20, "invalid length 1"),
    "png cut inside IHDR": (crafted.png()[:20], "png header truncated"),
    "png without IHDR first": (crafted.png()[:12] + b"tEXt" + crafted.png()[16:], "IHDR"),
    "png of width 0": (crafted.png_with_size(crafted.png(), 0, 24), "invalid size 0x24"),
    "bmp": (crafted.bmp(), "BMP, not jpeg or png"),
    "tiff": (crafted.other_format(".tiff"), "TIFF, not jpeg or png"),
    "webp": (crafted.other_format(".webp"), r"WebP \(RIFF\), not jpeg or png"),
    "ppm": (crafted.other_format(".ppm"), "PNM, not jpeg or png"),
    "random bytes": (b"\x13\x37" * 50, r"unknown \(first bytes 13 37"),
}


@pytest.mark.parametrize("name", sorted(UNREADABLE))
def test_no_size_no_decoding(name, monkeypatch):
    data, reason = UNREADABLE[name]
    with pytest.raises(ImageEncodingError, match=reason):
        compressed_size(data)
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded an image of unknown size"))
    with pytest.raises(ImageEncodingError, match=reason):
        decode_compressed("jpeg", data)


def test_other_formats_are_ones_opencv_would_decode():
    """Refusing them matters: OpenCV decodes each (with no size check of ours)."""
    for ext in (".bmp", ".tiff", ".webp", ".ppm"):
        data = crafted.other_format(ext)
        assert _decoded_size(data) == SIZE
        assert image_format(data) not in ("jpeg", "png")


def test_a_header_that_lies_about_the_decoded_size_is_refused(monkeypatch):
    data = crafted.jpeg()
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda buf, flags: real(buf, flags)[:10])
    with pytest.raises(ImageEncodingError, match="decoded to 40x10, its header says 40x24"):
        decode_compressed("jpeg", data)


@pytest.mark.parametrize("ext, grey", [(".bmp", False), (".ppm", False), (".pgm", True), (".pbm", True),
                                       (".tif", False), (".tif", True), (".png", False), (".jpg", False)])
def test_file_image_size_reads_what_opencv_wrote(ext, grey):
    image = np.random.default_rng(3).integers(0, 255, (37, 53) if grey else (37, 53, 3), dtype=np.uint8)
    ok, data = cv2.imencode(ext, image)
    assert ok and file_image_size(data.tobytes()) == (53, 37)


@pytest.mark.parametrize("data, said", [
    (b"P6\n# only a comment\n", "PNM header gives no valid size"),
    (b"P6 12 x", "PNM header has b'x'"),
    (b"BM" + bytes(10), "BMP header truncated"),
    (b"II+\x00" + bytes(12), "image data is unknown (first bytes 49 49 2b 00"),   # BigTIFF
    (b"II*\x00\xff\xff\x00\x00", "first directory lies past the end"),
    (b"RIFF\x00\x00\x00\x00WEBP", "image data is WebP (RIFF), not jpeg, png, PNM, BMP or TIFF"),
])
def test_file_image_size_refuses_what_it_cannot_read(data, said):
    with pytest.raises(ImageEncodingError, match=re.escape(said)):
        file_image_size(data)


def _tiff_directory(entries: list[tuple[int, int, int]]) -> bytes:
    ifd = len(entries).to_bytes(2, "little") + b"".join(
        tag.to_bytes(2, "little") + kind.to_bytes(2, "little") + count.to_bytes(4, "little")
        + value.to_bytes(4, "little") for tag, kind, count, value in entries)
    return b"II*\x00" + (8).to_bytes(4, "little") + ifd + bytes(4)


@pytest.mark.parametrize("entries, size", [
    ([(256, 4, 1, 64), (257, 3, 1, 48), (322, 3, 1, 256), (323, 3, 1, 256)], (64, 48)),   # GDAL's tiles
    ([(256, 4, 1, 4096), (257, 4, 1, 4096), (322, 4, 1, 4096), (323, 4, 1, 4096)], (4096, 4096)),
])
def test_tiff_tiles_up_to_the_image_or_256_squared_are_read(entries, size):
    assert file_image_size(_tiff_directory(entries)) == size


@pytest.mark.parametrize("entries, said", [
    ([(256, 4, 1, 20000), (256, 4, 1, 64), (257, 4, 1, 48)], "ImageWidth twice"),
    ([(256, 9, 1, 20000), (256, 4, 1, 64), (257, 4, 1, 48)], "ImageWidth is not one SHORT or LONG"),  # SLONG
    ([(256, 4, 2, 8), (257, 4, 1, 48)], "count 2"),   # the value would be an offset
    ([(256, 4, 1, 64), (257, 4, 1, 48), (322, 4, 1, 8192), (323, 4, 1, 8192)], "tiles of 8192x8192"),
])
def test_tiff_entries_a_decoder_may_read_otherwise_are_refused(entries, said):
    with pytest.raises(ImageEncodingError, match=said):
        file_image_size(_tiff_directory(entries))
