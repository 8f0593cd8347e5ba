"""Training datasets of rectified stereo pairs: KITTI raw (Eigen split files), DrivingStereo, a folder
of left/right pairs, and bags.

Every dataset yields a dict per pair, already resized to the training size (H, W):
  ``first``, ``second``: (3, H, W) float32 in [0, 1], the network's two inputs (frame 0 and "s");
  ``first_is_left``: bool tensor, whether frame 0 is the left camera (KITTI split lines may pick "r");
  ``fx``: focal length px at the training size, ``baseline``: metres (NaN when the calibration is unknown);
  ``gt_disparity``: (1, H, W) float32 px of frame 0 at the training size, NaN where there is none
  (only for datasets built with ground truth: bags with a depth topic).
Resizing uses cv2 INTER_AREA when shrinking and LANCZOS when enlarging (the reference: PIL LANCZOS).
Malformed inputs raise ``DatasetError`` naming the file or folder.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ccnext_core.errors import CCNeXtError, DatasetError
from ccnext_core.stereo.images import read_rgb, resize_rgb_sharp

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class PairCamera:
    """What the dataset knows of a rig at the original image size: fx px, baseline m (NaN unknown)."""

    fx: float = math.nan
    baseline: float = math.nan
    width: int = 0


@dataclass(frozen=True)
class PairRecord:
    """One pair: file paths or decoded (H, W, 3) uint8 RGB arrays; ``depth`` (H, W) m of the left view."""

    name: str
    left: Path | np.ndarray
    right: Path | np.ndarray
    camera: PairCamera = PairCamera()
    first_is_left: bool = True
    depth: np.ndarray | None = None


def _to_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


class StereoPairs(Dataset):
    """Records -> training samples at ``height`` x ``width`` (see the module docstring)."""

    def __init__(self, records: Sequence[PairRecord], height: int, width: int,
                 with_ground_truth: bool = False) -> None:
        if not records:
            raise DatasetError("the dataset has no stereo pairs")
        self.records = list(records)
        self.height, self.width = int(height), int(width)
        self.with_ground_truth = with_ground_truth

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        record = self.records[index]
        left = record.left if isinstance(record.left, np.ndarray) else read_rgb(record.left)
        right = record.right if isinstance(record.right, np.ndarray) else read_rgb(record.right)
        if left.shape != right.shape:
            raise DatasetError(f"{record.name}: left and right images differ in size: {left.shape} vs "
                               f"{right.shape}")
        original_width = left.shape[1]
        left = resize_rgb_sharp(left, self.width, self.height)
        right = resize_rgb_sharp(right, self.width, self.height)
        first, second = (left, right) if record.first_is_left else (right, left)
        camera = record.camera
        fx = camera.fx * self.width / (camera.width or original_width)
        sample = {"first": _to_tensor(first), "second": _to_tensor(second),
                  "first_is_left": torch.tensor(record.first_is_left),
                  "fx": torch.tensor(fx, dtype=torch.float32),
                  "baseline": torch.tensor(camera.baseline, dtype=torch.float32)}
        if self.with_ground_truth:
            gt = torch.full((1, self.height, self.width), math.nan)
            if record.depth is not None and record.first_is_left:
                depth = cv2.resize(record.depth, (self.width, self.height), interpolation=cv2.INTER_NEAREST)
                with np.errstate(divide="ignore", invalid="ignore"):
                    disparity = np.where(depth > 0, fx * camera.baseline / depth, np.nan)
                gt = torch.from_numpy(disparity.astype(np.float32))[None]
            sample["gt_disparity"] = gt
        return sample


def _image_in(folder: Path, stem: str) -> Path:
    for suffix in IMAGE_SUFFIXES:
        candidate = folder / f"{stem}{suffix}"
        if candidate.is_file():
            return candidate
    raise DatasetError(f"no image {stem}.png/.jpg in {folder}")


def _camera_from_infos(left: object, right: object) -> PairCamera:
    from ccnext_core.stereo.geometry import StereoCamera

    try:
        stereo = StereoCamera.from_camera_infos(left, right)
    except CCNeXtError as err:
        raise DatasetError(f"bad calibration: {err}") from err
    return PairCamera(stereo.fx, stereo.baseline, stereo.width)


def kitti_raw_records(root: str | Path, split_file: str | Path) -> list[PairRecord]:
    """KITTI raw pairs listed in an Eigen/monodepth2 split file.

    Lines: ``<date>/<date>_drive_XXXX_sync <frame> <l|r>``; images at
    ``<root>/<folder>/image_02|03/data/<frame:010d>.png|jpg``, calibration
    ``<root>/<date>/calib_cam_to_cam.txt``. The listed side becomes frame 0.
    """
    from ccnext_core.stereo.calibration import read_kitti_cam_to_cam

    root = Path(root)
    try:
        lines = Path(split_file).read_text().split("\n")
    except OSError as err:
        raise DatasetError(f"cannot read split file {split_file}: {err.strerror}") from err
    cameras: dict[str, PairCamera] = {}
    records = []
    for number, line in enumerate(lines, 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3 or fields[2] not in ("l", "r") or not fields[1].isdigit():
            raise DatasetError(f"{split_file}:{number}: expected '<folder> <frame> <l|r>', got {line!r}")
        folder, frame, side = fields[0], int(fields[1]), fields[2]
        date = folder.split("/")[0]
        if date not in cameras:
            calib = root / date / "calib_cam_to_cam.txt"
            if not calib.is_file():
                raise DatasetError(f"{split_file}:{number}: no calibration {calib}")
            try:
                cameras[date] = _camera_from_infos(*read_kitti_cam_to_cam(calib))
            except CCNeXtError as err:
                raise DatasetError(f"{calib}: {err}") from err
        stem = f"{frame:010d}"
        left = _image_in(root / folder / "image_02" / "data", stem)
        right = _image_in(root / folder / "image_03" / "data", stem)
        records.append(PairRecord(f"{folder}/{stem}{side}", left, right, cameras[date], side == "l"))
    return records


def drivingstereo_records(root: str | Path, split: str = "train") -> list[PairRecord]:
    """DrivingStereo pairs: ``<root>/<split>-left-image/<seq>/<name>.jpg`` with the same relative path
    under ``<split>-right-image``; calibration ``<root>/calib_<split>/<seq>.txt`` (P_rect_101/103) when
    present (only evaluation needs it)."""
    root = Path(root)
    left_root, right_root = root / f"{split}-left-image", root / f"{split}-right-image"
    if not left_root.is_dir() or not right_root.is_dir():
        raise DatasetError(f"{root}: expected DrivingStereo folders {left_root.name} and {right_root.name}")
    records = []
    cameras: dict[str, PairCamera] = {}
    for left in sorted(p for p in left_root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
        relative = left.relative_to(left_root)
        right = right_root / relative
        if not right.is_file():
            raise DatasetError(f"{left}: no right image {right}")
        sequence = relative.parts[0] if len(relative.parts) > 1 else ""
        if sequence not in cameras:
            cameras[sequence] = _drivingstereo_camera(root / f"calib_{split}" / f"{sequence}.txt", left)
        records.append(PairRecord(str(relative.with_suffix("")), left, right, cameras[sequence]))
    return records


def _drivingstereo_camera(calib: Path, image: Path) -> PairCamera:
    if not calib.is_file():
        return PairCamera()
    from ccnext_core.stereo.calibration import parse_kitti_cam_to_cam

    # Cameras 101/103 of DrivingStereo's KITTI-format files, renamed to the parser's 02/03.
    text = calib.read_text().replace("_101", "_02").replace("_103", "_03")
    height, width = read_rgb(image).shape[:2]
    try:
        infos = parse_kitti_cam_to_cam(text, source=str(calib), width=width, height=height)
        return _camera_from_infos(*infos)
    except CCNeXtError as err:
        raise DatasetError(f"{calib}: {err}") from err


def read_pair_calibration(path: str | Path) -> PairCamera:
    """A JSON/YAML calibration with ``fx`` (px) and ``baseline`` or ``baseline_meters`` (m) and optional
    ``width`` (px, the size fx holds for), or a KITTI ``calib_cam_to_cam.txt``."""
    path = Path(path)
    if path.suffix == ".txt":
        from ccnext_core.stereo.calibration import read_kitti_cam_to_cam

        try:
            return _camera_from_infos(*read_kitti_cam_to_cam(path))
        except CCNeXtError as err:
            raise DatasetError(f"{path}: {err}") from err
    try:
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(path.read_text())
        else:
            data = json.loads(path.read_text())
        baseline = data.get("baseline", data.get("baseline_meters"))
        camera = PairCamera(float(data["fx"]), float(baseline), int(data.get("width", 0)))
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as err:
        raise DatasetError(f"{path}: need a calibration with fx and baseline ({err})") from err
    if not (camera.fx > 0 and camera.baseline > 0):
        raise DatasetError(f"{path}: fx and baseline must be > 0, got {camera.fx}, {camera.baseline}")
    return camera


def folder_records(left_dir: str | Path, right_dir: str | Path,
                   calibration: str | Path | None = None) -> list[PairRecord]:
    """Pairs of same-named images in two folders (``left/x.png`` with ``right/x.png``)."""
    left_dir, right_dir = Path(left_dir), Path(right_dir)
    for folder in (left_dir, right_dir):
        if not folder.is_dir():
            raise DatasetError(f"{folder} is not a folder")
    camera = read_pair_calibration(calibration) if calibration else PairCamera()
    records = []
    for left in sorted(p for p in left_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        right = right_dir / left.name
        if not right.is_file():
            raise DatasetError(f"{left}: no right image {right}")
        records.append(PairRecord(left.stem, left, right, camera))
    return records


def _camera_info_topic(image_topic: str) -> str:
    return image_topic.rsplit("/", 1)[0] + "/camera_info"


def bag_records(paths: Sequence[str | Path], left_topic: str | None = None, right_topic: str | None = None,
                approximate: bool = False, slop_s: float = 0.02, height: int | None = None,
                width: int | None = None) -> list[PairRecord]:
    """Synchronised pairs of one or more bags (topics auto-detected unless given), decoded into memory.

    Pairing: equal header stamps, or with ``approximate`` the nearest partner within ``slop_s`` s
    (``bagio.iter_stereo_frames``). With ``height``/``width`` the images are resized right away,
    so a long bag costs ``2 * H * W * 3`` bytes per pair. A ground-truth depth topic, when the rig
    has one, is kept.
    """
    from ccnext_core.bags import io as bagio

    records = []
    for path in paths:
        try:
            rig = bagio.detect_stereo_topics(path)
            if (left_topic is None) != (right_topic is None):
                raise DatasetError("give both the left and the right image topic, or neither")
            if left_topic is not None:
                rig = bagio.StereoTopics(left_topic, right_topic, _camera_info_topic(left_topic),
                                         _camera_info_topic(right_topic), rig.depth)
            frames = bagio.iter_stereo_frames(path, rig.left_image, rig.right_image, rig.left_info,
                                              rig.right_info, rig.depth, approximate, slop_s)
            for frame in frames:
                camera = _camera_from_infos(frame.left_info, frame.right_info)
                left, right, depth = frame.left, frame.right, frame.depth
                if height and width:
                    left = resize_rgb_sharp(left, width, height)
                    right = resize_rgb_sharp(right, width, height)
                    camera = PairCamera(camera.fx * width / frame.left.shape[1], camera.baseline, width)
                    if depth is not None:
                        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)
                records.append(PairRecord(f"{Path(path).name}/{frame.stamp_ns}", left, right, camera, True,
                                          depth))
        except CCNeXtError as err:
            if isinstance(err, DatasetError):
                raise
            raise DatasetError(f"{path}: {err}") from err
    if not records:
        how = (f"within {slop_s:g} s; try a larger --sync-slop" if approximate else
               "with exact stamp matching; for cameras stamped separately (e.g. kitti2mcap bags) try "
               "--approximate-sync (and --sync-slop S)")
        raise DatasetError(f"no synchronised stereo pairs in {', '.join(map(str, paths))} {how}")
    return records
