"""Compressed images crafted to fool a header walk: junk between JPEG segments, fill bytes, forged
sizes, truncated headers, progressive JPEG, huge PNG IHDR, formats other than jpeg / png.

A forged size is written into the header of a small real image, so a 20000x20000 claim costs a
few hundred bytes, not 1.2 GB.
"""

import struct
import zlib

import cv2
import numpy as np

WIDTH, HEIGHT = 40, 24


def texture(width: int = WIDTH, height: int = HEIGHT, seed: int = 0) -> np.ndarray:
    """(height, width, 3) uint8 RGB noise."""
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), np.uint8)


def jpeg(rgb: np.ndarray | None = None, progressive: bool = False) -> bytes:
    rgb = texture() if rgb is None else rgb
    params = [cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if progressive else []
    ok, data = cv2.imencode(".jpg", rgb[:, :, ::-1], params)
    assert ok
    return data.tobytes()


def png(rgb: np.ndarray | None = None) -> bytes:
    rgb = texture() if rgb is None else rgb
    ok, data = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    return data.tobytes()


def app0_end(data: bytes) -> int:
    """Offset just after the APP0 (JFIF) segment OpenCV writes first."""
    assert data[2:4] == b"\xff\xe0"
    return 4 + int.from_bytes(data[4:6], "big")


def sof_offset(data: bytes) -> int:
    """Offset of the FF of the first SOF0 / SOF2 marker."""
    for i in range(2, len(data) - 1):
        if data[i] == 0xFF and data[i + 1] in (0xC0, 0xC2):
            return i
    raise AssertionError("no SOF0/SOF2 marker")


def with_junk_after_app0(data: bytes, junk: bytes = b"\x00\x11\x22\x33") -> bytes:
    """libjpeg skips non-FF bytes between segments ("extraneous bytes") and decodes on."""
    cut = app0_end(data)
    return data[:cut] + junk + data[cut:]


def with_size(data: bytes, width: int, height: int) -> bytes:
    """The JPEG with its frame header claiming width x height."""
    at = sof_offset(data)
    return data[:at + 5] + struct.pack(">HH", height, width) + data[at + 9:]


def huge_jpeg_with_junk(width: int = 20000, height: int = 20000) -> bytes:
    """The issue's case: a 20000x20000 JPEG with 4 junk bytes after APP0 (built from a 40x24 one)."""
    return with_junk_after_app0(with_size(jpeg(), width, height))


def png_with_size(data: bytes, width: int, height: int) -> bytes:
    """The PNG with its IHDR claiming width x height (CRC recomputed, so libpng believes it)."""
    ihdr = b"IHDR" + struct.pack(">II", width, height) + data[24:29]
    return data[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + data[33:]


def bmp(rgb: np.ndarray | None = None) -> bytes:
    rgb = texture() if rgb is None else rgb
    ok, data = cv2.imencode(".bmp", rgb[:, :, ::-1])
    assert ok
    return data.tobytes()


def other_format(ext: str) -> bytes:
    """A small image in another format OpenCV decodes (.bmp, .tiff, .webp, .ppm, ...)."""
    ok, data = cv2.imencode(ext, texture()[:, :, ::-1])
    assert ok
    return data.tobytes()
