"""`ccnext-bag convert kitti|pairs`: image folders -> rosbag2 MCAP bags (no ROS runtime needed).

kitti: a KITTI raw synced drive with the topic layout of kitti2bag / kitti2mcap
    /kitti/camera_color_left/image_raw (rgb8)   /kitti/camera_color_left/camera_info
    /kitti/camera_color_right/image_raw         /kitti/camera_color_right/camera_info
    (--gray adds /kitti/camera_gray_left|right/..., mono8), frame ids camera_color_left etc.,
    stamps from each camera's own timestamps.txt (log time = stamp), rectified K/R/P from
    P_rect_0X / R_rect_0X of calib_cam_to_cam.txt.
pairs: left/right image files (``NAME_left.EXT`` + ``NAME_right.EXT`` side by side, or ``left/NAME``
    + ``right/NAME`` subfolders) in name order, with one calibration for all, stamped at --rate:
    /stereo/left/image_rect, /stereo/right/image_rect, /stereo/left|right/camera_info.

With ``compress`` ("jpeg" or "png") the colour images are written as sensor_msgs/CompressedImage on
``<image topic>/compressed`` (image_transport's name), e.g. /stereo/left/image_rect/compressed.
Both stop early, with the bag closed, when ``stop`` is requested.
"""

from __future__ import annotations

import calendar
import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import yaml

from ccnext_core.bags.io import BagWriter, camera_info_msg, compressed_image_msg, image_msg
from ccnext_core.errors import CalibrationError, DatasetError, ImageEncodingError
from ccnext_core.paths import check_directory, check_regular_file, read_regular_file
from ccnext_core.stereo.calibration import read_kitti_cam_to_cam
from ccnext_core.stereo.geometry import CameraInfoData
from ccnext_core.stereo.image_encoding import DEFAULT_MAX_PIXELS
from ccnext_core.stereo.image_header import file_image_size

from .signals import StopRequest

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
PAIRS_START_NS = 1_000_000_000_000_000_000  # an arbitrary fixed epoch, so conversions are reproducible
_IMAGE_MAX_BYTES = 1 << 30     # an image file larger than this is no camera frame
_TEXT_MAX_BYTES = 16 << 20     # timestamps.txt and calibration files are kilobytes
_STAMP_MAX_S = 2**31 - 1       # builtin_interfaces/Time.sec is an int32


@dataclass(frozen=True)
class KittiCamera:
    index: int
    name: str          # camera_color_left ...
    colour: bool


KITTI_CAMERAS = (KittiCamera(2, "camera_color_left", True), KittiCamera(3, "camera_color_right", True),
                 KittiCamera(0, "camera_gray_left", False), KittiCamera(1, "camera_gray_right", False))


def parse_kitti_timestamp(text: str) -> int:
    """``2011-09-26 13:02:25.964389445`` (KITTI raw timestamps.txt, UTC) -> int ns since the epoch."""
    match = re.fullmatch(r"\s*(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})(?:\.(\d{1,9}))?\s*", text)
    if not match:
        raise ValueError(f"not a KITTI timestamp: {text.strip()!r}")
    seconds = calendar.timegm(datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S").timetuple())
    return seconds * 1_000_000_000 + int((match.group(2) or "0").ljust(9, "0"))


def _read_image(path: Path, colour: bool) -> np.ndarray:
    # read through paths.read_regular_file: cv2.imread would block on a FIFO named like an image
    data = read_regular_file(path, "image", DatasetError, _IMAGE_MAX_BYTES)
    # OpenCV allocates what the header announces: a 1 MB png of 20000x20000 zeros took 8 GB, and a
    # deflate-compressed TIFF or an RLE BMP can announce as much
    try:
        width, height = file_image_size(data)
    except ImageEncodingError as err:
        raise DatasetError(f"{path}: cannot read image ({err})") from err
    if width * height > DEFAULT_MAX_PIXELS:
        raise DatasetError(f"{path}: a {width}x{height} image ({width * height / 1e6:.1f} MP), over "
                           f"the {DEFAULT_MAX_PIXELS / 1e6:.1f} MP a depth node takes "
                           "(max_image_pixels), "
                           "refused without decoding")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if colour else cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError(f"{path}: cannot read image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if colour else image


def _kitti_camera_files(drive_dir: Path, camera: KittiCamera,
                        frames: int | None) -> tuple[list[Path], list[int]]:
    folder = drive_dir / f"image_{camera.index:02d}"
    images = sorted((folder / "data").glob("*.png"))
    if not images:
        raise DatasetError(f"{folder / 'data'}: no .png images (is this a KITTI raw *_sync drive?)")
    stamps_file = folder / "timestamps.txt"
    try:
        raw = read_regular_file(stamps_file, "timestamps file", DatasetError, _TEXT_MAX_BYTES)
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise DatasetError(f"{stamps_file}: not a text file ({err.reason})") from err
    lines = [line for line in text.splitlines() if line.strip()]
    if len(lines) < len(images):
        raise DatasetError(f"{stamps_file}: {len(lines)} timestamps for {len(images)} images")
    try:
        stamps = [parse_kitti_timestamp(line) for line in lines[:len(images)]]
    except ValueError as err:
        raise DatasetError(f"{stamps_file}: {err}") from err
    count = len(images) if frames is None else min(frames, len(images))
    return images[:count], stamps[:count]


def _write_image(bag: BagWriter, topic: str, stamp: int, image: np.ndarray, encoding: str, frame: str,
                 compress: str | None) -> str:
    """Write one image, raw or (colour only) compressed on ``<topic>/compressed``; returns the topic used."""
    if compress and encoding == "rgb8":
        topic = f"{topic}/compressed"
        bag.write_msg(topic, stamp, compressed_image_msg(image, compress, stamp, frame))
    else:
        bag.write_msg(topic, stamp, image_msg(image, encoding, stamp, frame))
    return topic


def convert_kitti(kitti_dir: str | Path, date: str, drive: str, out: str | Path, frames: int | None = None,
                  gray: bool = False, compress: str | None = None,
                  stop: StopRequest | None = None) -> dict[str, int]:
    """Write the KITTI raw drive ``<kitti_dir>/<date>/<date>_drive_<drive>_sync`` to the bag ``out``.

    Returns messages written per topic. Raises DatasetError / CalibrationError / BagError.
    """
    stop = stop or StopRequest()
    date_dir = Path(kitti_dir) / date
    drive_dir = date_dir / f"{date}_drive_{int(drive):04d}_sync" if drive.isdigit() else date_dir / drive
    if not drive_dir.is_dir():
        raise DatasetError(f"{drive_dir}: no such drive folder "
                           "(expected <kitti-dir>/<date>/<date>_drive_<drive>_sync)")
    calib = date_dir / "calib_cam_to_cam.txt"
    check_regular_file(calib, "calibration file", DatasetError)   # missing, or a FIFO: one line at once
    cameras = [c for c in KITTI_CAMERAS if c.colour or gray]
    events: list[tuple[int, int, KittiCamera, Path]] = []
    infos: dict[int, CameraInfoData] = {}
    for pair in ((cameras[0], cameras[1]),) + (((cameras[2], cameras[3]),) if gray else ()):
        files = {c.index: _kitti_camera_files(drive_dir, c, frames) for c in pair}
        probe = _read_image(files[pair[0].index][0][0], pair[0].colour)
        height, width = probe.shape[:2]
        left, right = read_kitti_cam_to_cam(calib, pair[0].index, pair[1].index, width=width, height=height)
        infos[pair[0].index], infos[pair[1].index] = left, right
        for camera in pair:
            for order, (path, stamp) in enumerate(zip(*files[camera.index], strict=True)):
                events.append((stamp, order, camera, path))
    events.sort(key=lambda e: (e[0], e[2].index))
    counts: dict[str, int] = {}
    with BagWriter(out) as bag:
        for stamp, _, camera, path in events:
            if stop.requested:
                break
            base = f"/kitti/{camera.name}"
            image = _read_image(path, camera.colour)
            info = camera_info_msg(infos[camera.index], stamp, camera.name)
            bag.write_msg(f"{base}/camera_info", stamp, info)
            image_topic = _write_image(bag, f"{base}/image_raw", stamp, image,
                                       "rgb8" if camera.colour else "mono8", camera.name, compress)
            for topic in (f"{base}/camera_info", image_topic):
                counts[topic] = counts.get(topic, 0) + 1
    return counts


# ---------------------------------------------------------------------------------------------
# pairs

def find_pairs(folder: str | Path) -> list[tuple[Path, Path]]:
    """(left, right) image files of a folder, in name order; see the module docstring for names."""
    folder = Path(folder)
    check_directory(folder, "pairs folder", DatasetError)
    pairs = []
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        for left in sorted(p for p in (folder / "left").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            right = folder / "right" / left.name
            if not right.exists():
                raise DatasetError(f"{left}: no matching {right}")
            pairs.append((left, right))
    else:
        for left in sorted(folder.iterdir()):
            stem = left.stem
            if left.suffix.lower() in IMAGE_SUFFIXES and stem.endswith("_left"):
                right = left.with_name(stem[: -len("_left")] + "_right" + left.suffix)
                if not right.exists():
                    raise DatasetError(f"{left}: no matching {right.name}")
                pairs.append((left, right))
    if not pairs:
        raise DatasetError(f"{folder}: no stereo pairs (expected NAME_left.png + NAME_right.png, or "
                           "left/ and right/ subfolders with the same file names)")
    return pairs


def _middlebury(text: str, source: str, width: int, height: int) -> tuple[CameraInfoData, CameraInfoData]:
    values: dict[str, str] = {}
    for line in text.splitlines():
        if "=" in line:
            key, value = line.split("=", 1)
            values[key.strip()] = value.strip()
    try:
        cams = [np.array([[float(x) for x in row.split()] for row in values[key].strip("[]").split(";")])
                for key in ("cam0", "cam1")]
        baseline = float(values["baseline"]) / 1000.0  # Middlebury gives millimetres
    except (KeyError, ValueError) as err:
        raise CalibrationError(f"{source}: not a Middlebury calib.txt (cam0, cam1, baseline): {err}") from err
    width, height = int(values.get("width", width)), int(values.get("height", height))
    infos = []
    for k, tx in ((cams[0], 0.0), (cams[1], -cams[1][0, 0] * baseline)):
        p = np.zeros((3, 4))
        p[:, :3] = k
        p[0, 3] = tx
        infos.append(CameraInfoData(width=width, height=height, k=k, p=p, d=(0.0,) * 5))
    return infos[0], infos[1]


def _yaml_calib(text: str, source: str, width: int, height: int) -> tuple[CameraInfoData, CameraInfoData]:
    try:
        doc = yaml.safe_load(text)
        fx, baseline = float(doc["fx"]), float(doc["baseline"])
        fy, cx, cy = float(doc.get("fy", fx)), float(doc["cx"]), float(doc["cy"])
        doffs = float(doc.get("doffs", 0.0))
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as err:
        raise CalibrationError(f"{source}: a YAML calibration needs fx, cx, cy, baseline (metres) "
                               f"[fy, doffs, width, height]: {err}") from err
    width, height = int(doc.get("width", width)), int(doc.get("height", height))
    infos = []
    for x0, tx in ((cx, 0.0), (cx + doffs, -fx * baseline)):
        k = np.array([[fx, 0.0, x0], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        p = np.zeros((3, 4))
        p[:, :3] = k
        p[0, 3] = tx
        infos.append(CameraInfoData(width=width, height=height, k=k, p=p, d=(0.0,) * 5))
    return infos[0], infos[1]


def read_pair_calibration(path: str | Path, width: int, height: int) -> tuple[CameraInfoData, CameraInfoData]:
    """Calibration of a pair folder: KITTI (P_rect_02/03 or P2/P3), Middlebury calib.txt, or YAML.

    The YAML form is ``fx, cx, cy, baseline`` (metres) with optional ``fy``, ``doffs`` (px,
    cx_right - cx_left), ``width``, ``height``. width/height default to the images' size.
    """
    path = Path(path)
    try:
        text = read_regular_file(path, "calibration file", CalibrationError, _TEXT_MAX_BYTES).decode("utf-8")
    except UnicodeDecodeError as err:
        raise CalibrationError(f"{path}: cannot read calibration: not a text file ({err.reason})") from err
    if re.search(r"^\s*P_rect_02\s*:", text, re.M):
        return read_kitti_cam_to_cam(path, 2, 3, width=width, height=height)
    if re.search(r"^\s*P2\s*:", text, re.M):
        from ccnext_core.stereo.calibration import read_kitti_odometry_calib

        return read_kitti_odometry_calib(path, width, height)
    if re.search(r"^\s*cam0\s*=", text, re.M):
        return _middlebury(text, str(path), width, height)
    return _yaml_calib(text, str(path), width, height)


def _pair_images(pairs: list[tuple[Path, Path]]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    for left, right in pairs:
        a, b = _read_image(left, True), _read_image(right, True)
        if a.shape != b.shape:
            raise DatasetError(f"{left} and {right} differ in size: {a.shape[:2]} vs {b.shape[:2]}")
        yield a, b


def convert_pairs(folder: str | Path, calib: str | Path, out: str | Path, rate_hz: float = 10.0,
                  namespace: str = "/stereo", compress: str | None = None,
                  stop: StopRequest | None = None) -> int:
    """Write the image pairs of ``folder`` as a stereo sequence at ``rate_hz``; returns the pair count
    written (fewer than found when ``stop`` was requested)."""
    stop = stop or StopRequest()
    if not 0 < rate_hz <= 1e9:   # above 1 GHz two pairs would share a nanosecond stamp (inf: all of them)
        raise DatasetError(f"--rate must be > 0 and at most 1e9 Hz, got {rate_hz}")
    pairs = find_pairs(folder)
    last_s = (PAIRS_START_NS + (len(pairs) - 1) * 1e9 / rate_hz) / 1e9
    if last_s >= _STAMP_MAX_S:
        raise DatasetError(f"--rate {rate_hz:g}: the last of {len(pairs)} pairs would be stamped "
                           "later than a "
                           "ROS stamp holds (int32 seconds); give --rate "
                           f"{(len(pairs) - 1) / (_STAMP_MAX_S - PAIRS_START_NS / 1e9):.3g} or more")
    first = _read_image(pairs[0][0], True)
    left_info, right_info = read_pair_calibration(calib, first.shape[1], first.shape[0])
    ns = namespace.rstrip("/")
    written = 0
    with BagWriter(out) as bag:
        for index, (left, right) in enumerate(_pair_images(pairs)):
            if stop.requested:
                break
            if left.shape[:2] != (left_info.height, left_info.width):
                raise DatasetError(f"{pairs[index][0]}: {left.shape[1]}x{left.shape[0]} image, "
                                   f"calibration is for {left_info.width}x{left_info.height}")
            stamp = PAIRS_START_NS + round(index * 1e9 / rate_hz)
            for side, image, info in (("left", left, left_info), ("right", right, right_info)):
                frame = f"{side}_camera"
                bag.write_msg(f"{ns}/{side}/camera_info", stamp, camera_info_msg(info, stamp, frame))
                _write_image(bag, f"{ns}/{side}/image_rect", stamp, image, "rgb8", frame, compress)
            written += 1
    return written
