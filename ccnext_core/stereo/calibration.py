"""KITTI calibration files -> the (left, right) rectified CameraInfoData of one camera pair.

Formats (one ``KEY: numbers`` record per line; a record's numbers may also continue on the
following lines, as in some KITTI Stereo 2015 calibration files):

- raw / stereo ``calib_cam_to_cam.txt``: S_0X, K_0X, D_0X, R_0X, T_0X (unrectified) and
  S_rect_0X (width height), R_rect_0X (3x3), P_rect_0X (3x4) for cameras X = 0..3.
- odometry ``calib.txt``: P0..P3 (3x4 rectified projections) and Tr (ignored); no image size.

Cameras 0/1 are the grey pair, 2/3 the colour pair. Every P_rect is relative to rectified camera 0,
so the colour-left P has a non-zero P[0,3]; ``StereoCamera.from_camera_infos`` takes the baseline
from both P matrices. The images are rectified: K = P[:3,:3], distortion all zero.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ccnext_core.errors import CalibrationError

from .geometry import CameraInfoData

_KEY = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")


def _numbers(text: str) -> list[float] | None:
    try:
        return [float(token) for token in text.split()]
    except ValueError:
        return None


def _records(text: str) -> dict[str, list[float] | None]:
    """KEY -> its numbers (None for non-numeric records such as calib_time)."""
    records: dict[str, list[float] | None] = {}
    current: str | None = None
    for line in text.splitlines():
        match = _KEY.match(line)
        if match:
            current = match.group(1)
            records[current] = _numbers(match.group(2))
            continue
        values = _numbers(line)
        if current is not None and values and records[current] is not None:
            records[current].extend(values)
        elif line.strip():
            current = None  # free text ends a record
    return records


def _matrix(records: dict[str, list[float] | None], key: str, shape: tuple[int, int], source: str,
            what: str) -> np.ndarray:
    if key not in records:
        raise CalibrationError(f"{source}: missing key {key} ({what})")
    values = records[key]
    if values is None or len(values) != shape[0] * shape[1]:
        count = "non-numeric values" if values is None else f"{len(values)} values"
        raise CalibrationError(
            f"{source}: {key} has {count}, expected {shape[0] * shape[1]} numbers ({what})"
        )
    return np.array(values, dtype=np.float64).reshape(shape)


def _check_pair(left: int, right: int, source: str) -> None:
    for index in (left, right):
        if index not in (0, 1, 2, 3):
            raise CalibrationError(f"{source}: KITTI camera index must be 0..3, got {index}")
    if left == right:
        raise CalibrationError(f"{source}: left and right camera must differ, both are {left}")


def _check_size(width: int, height: int, source: str) -> tuple[int, int]:
    if int(width) <= 0 or int(height) <= 0:
        raise CalibrationError(f"{source}: image size must be > 0, got {width}x{height}")
    return int(width), int(height)


def _rectified_info(p: np.ndarray, r: np.ndarray, width: int, height: int) -> CameraInfoData:
    return CameraInfoData(width=width, height=height, k=p[:, :3], p=p, r=r, d=(0.0,) * 5)


def parse_kitti_cam_to_cam(text: str, left: int = 2, right: int = 3, source: str = "calib_cam_to_cam",
                           width: int | None = None,
                           height: int | None = None) -> tuple[CameraInfoData, CameraInfoData]:
    """(left, right) rectified camera infos from the text of a KITTI ``calib_cam_to_cam.txt``.

    The size comes from S_rect_0X unless ``width`` and ``height`` are given (for files without
    S_rect records). ``source`` names the file in error messages.
    """
    _check_pair(left, right, source)
    if (width is None) != (height is None):
        raise CalibrationError(f"{source}: give both width and height or neither, got {width}x{height}")
    records = _records(text)
    infos = []
    for side, index in (("left", left), ("right", right)):
        what = f"{side} camera {index}"
        p = _matrix(records, f"P_rect_{index:02d}", (3, 4), source, what)
        # R_rect is absent from some stereo-benchmark files; it does not enter the rectified geometry.
        r_key = f"R_rect_{index:02d}"
        r = _matrix(records, r_key, (3, 3), source, what) if r_key in records else np.eye(3)
        if width is not None:
            size = _check_size(width, height, source)
        else:
            s = _matrix(records, f"S_rect_{index:02d}", (1, 2), source, f"{what} image size")
            size = _check_size(round(s[0, 0]), round(s[0, 1]), f"{source}: S_rect_{index:02d}")
        infos.append(_rectified_info(p, r, *size))
    return infos[0], infos[1]


def parse_kitti_odometry_calib(text: str, width: int, height: int, left: int = 2, right: int = 3,
                               source: str = "calib.txt") -> tuple[CameraInfoData, CameraInfoData]:
    """(left, right) rectified camera infos from the text of a KITTI odometry ``calib.txt`` (P0..P3)."""
    _check_pair(left, right, source)
    size = _check_size(width, height, source)
    records = _records(text)
    p_left = _matrix(records, f"P{left}", (3, 4), source, f"left camera {left}")
    p_right = _matrix(records, f"P{right}", (3, 4), source, f"right camera {right}")
    return _rectified_info(p_left, np.eye(3), *size), _rectified_info(p_right, np.eye(3), *size)


def _read(path: str | Path) -> str:
    try:
        return Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read calibration file: {err}") from err


def read_kitti_cam_to_cam(path: str | Path, left: int = 2, right: int = 3, width: int | None = None,
                          height: int | None = None) -> tuple[CameraInfoData, CameraInfoData]:
    """``parse_kitti_cam_to_cam`` on a file; errors name the file."""
    return parse_kitti_cam_to_cam(_read(path), left, right, source=str(path), width=width, height=height)


def read_kitti_odometry_calib(path: str | Path, width: int, height: int, left: int = 2,
                              right: int = 3) -> tuple[CameraInfoData, CameraInfoData]:
    """``parse_kitti_odometry_calib`` on a file (odometry sequences are 1241x376, 1226x370 or 1242x375)."""
    return parse_kitti_odometry_calib(_read(path), width, height, left, right, source=str(path))
