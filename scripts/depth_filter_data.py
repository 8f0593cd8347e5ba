"""Frames with ground truth for scripts/bench_depth_filters.py and scripts/fit_uncertainty.py.

    generated_frames(bag)   the sample bag's 20 frames (bags/synthetic_stereo: rendered by
                            ccnext_core.scenes.sample, exact depth on /stereo/left/depth_gt)
    kitti_frame(folder)     KITTI 2015 000005 from the shared folder (stereo_left/right.png,
                            gt_disparity.png uint16 / 256 px with 0 invalid, Calib.txt P_rect_02/03)
    kitti_odometry_frames(folder)   KITTI odometry 07 frames 168-170 from the shared folder
                            (image_2/3, image_depth_annotated uint16 / 256 m with 0 invalid, calib.txt P2/P3)
    middlebury_motorcycle()   Middlebury 2014 Motorcycle, quarter size, from scikit-image's data
                            (dense ground truth disparity; the right principal point 31.086 px further right)
    with_noise(frame, sigma, seed)   the same pair with independent Gaussian sensor noise per image
    degraded(frame, seed)   the pair through a simple real-camera model (blur, gain, rectification, noise)
    real_camera(frame, seed)   a fuller one (vignetting, exposure, resampling, Bayer, shot noise)
    run_processor(...)      frames through ccnext_ros.processor.DepthProcessor, as the node runs them
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402
from ccnext_core.stereo.geometry import CameraInfoData

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "synthetic_stereo"
SAMPLE_PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
KITTI_PARAMS = REPO / "config" / "kitti.yaml"
# ../shared beside a checkout (as the tests' shared_dir), else /work/shared
SHARED_DATA = next((base / "data" for base in (REPO.parent / "shared", Path("/work/shared"))
                    if (base / "data").is_dir()), Path("data"))
KITTI_2015_000005 = SHARED_DATA / "kitti_stereo2015_000005"
KITTI_ODOMETRY_07 = SHARED_DATA / "kitti_odometry_07"


@dataclass(frozen=True)
class GroundTruthFrame:
    """left, right: (H, W, 3) uint8 RGB. depth_gt: (H, W) float32 metres, NaN unknown.
    infos: rectified (left, right) CameraInfoData. stamp_ns: header stamp."""

    left: np.ndarray
    right: np.ndarray
    depth_gt: np.ndarray
    infos: tuple[CameraInfoData, CameraInfoData]
    stamp_ns: int


def cpu_and_load() -> str:
    name = read_cpuinfo()[0]
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return f"CPU: {name} ({os.cpu_count()} cores); load average {load}"


def generated_frames(bag: Path = SAMPLE_BAG) -> list[GroundTruthFrame]:
    from ccnext_core.bags.io import read_images
    from ccnext_core.scenes.sample import SceneConfig, camera_infos

    left = read_images(bag, "/stereo/left/image_rect")
    right = read_images(bag, "/stereo/right/image_rect")
    truth = read_images(bag, "/stereo/left/depth_gt")
    infos = camera_infos(SceneConfig())
    return [GroundTruthFrame(left[s], right[s], truth[s].astype(np.float32), infos, s) for s in sorted(left)]


def _projection(text: str, name: str) -> np.ndarray:
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.strip().startswith(name):
            values = (line.split(":", 1)[1] + " " + " ".join(lines[i + 1:i + 4])).split()
            return np.array([float(v) for v in values[:12]]).reshape(3, 4)
    raise ValueError(f"{name} not found")


def kitti_frame(folder: Path = KITTI_2015_000005) -> GroundTruthFrame:
    text = (folder / "Calib.txt").read_text()
    p_left, p_right = _projection(text, "P_rect_02"), _projection(text, "P_rect_03")
    left = cv2.cvtColor(cv2.imread(str(folder / "stereo_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(folder / "stereo_right.png")), cv2.COLOR_BGR2RGB)
    gt = cv2.imread(str(folder / "gt_disparity.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256.0
    h, w = gt.shape
    fx = p_left[0, 0]
    baseline = (p_left[0, 3] - p_right[0, 3]) / fx
    with np.errstate(divide="ignore"):
        depth = np.where(gt > 0, fx * baseline / gt, np.nan).astype(np.float32)
    return GroundTruthFrame(left, right, depth, _kitti_infos(p_left, p_right, w, h), 1_000_000_000)


def _kitti_infos(p_left: np.ndarray, p_right: np.ndarray, width: int,
                 height: int) -> tuple[CameraInfoData, CameraInfoData]:
    return tuple(CameraInfoData(width=width, height=height, k=p[:, :3].copy(), p=p.copy(), d=(0.0,) * 5,
                                frame_id=f"camera_{i}") for i, p in ((2, p_left), (3, p_right)))


def kitti_odometry_frames(folder: Path = KITTI_ODOMETRY_07) -> list[GroundTruthFrame]:
    """The frames of `folder`/image_depth_annotated (KITTI depth-completion annotations of the left
    colour camera: z metres = value / 256, 0 unknown), with image_2 / image_3 and calib.txt's P2 / P3
    (both relative to camera 0, so the baseline is (P2[0,3] - P3[0,3]) / fx), 0.1 s apart."""
    text = (folder / "calib.txt").read_text()
    projections = {name: np.array([float(v) for v in values.split()]).reshape(3, 4)
                   for name, values in (line.split(":", 1) for line in text.splitlines() if line[:1] == "P")}
    frames = []
    for i, path in enumerate(sorted((folder / "image_depth_annotated").glob("*.png"))):
        left, right = (cv2.cvtColor(cv2.imread(str(folder / side / path.name)), cv2.COLOR_BGR2RGB)
                       for side in ("image_2", "image_3"))
        z = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 256.0
        height, width = z.shape
        frames.append(GroundTruthFrame(left, right, np.where(z > 0, z, np.nan).astype(np.float32),
                                       _kitti_infos(projections["P2"], projections["P3"], width, height),
                                       1_000_000_000 + i * 100_000_000))
    return frames


def middlebury_motorcycle() -> GroundTruthFrame:
    """The Middlebury 2014 Motorcycle pair as scikit-image ships it (741x500, 4x down-sampled, with the
    calibration its docstring gives: fx 994.978 px, cx 311.193, cy 254.877, doffs 31.086 px, baseline
    0.193001 m); depth_gt = fx * B / (d_gt + doffs), NaN where d_gt is not finite. ImportError without
    scikit-image."""
    from skimage.data import stereo_motorcycle

    left, right, disparity = stereo_motorcycle()
    fx, cx, cy, doffs, baseline = 994.978, 311.193, 254.877, 31.086, 0.193001
    height, width = disparity.shape
    with np.errstate(invalid="ignore"):
        depth = np.where(np.isfinite(disparity), fx * baseline / (disparity + doffs), np.nan)
    infos = []
    for i, (principal_x, tx) in enumerate(((cx, 0.0), (cx + doffs, -fx * baseline))):
        p = np.array([[fx, 0.0, principal_x, tx], [0.0, fx, cy, 0.0], [0.0, 0.0, 1.0, 0.0]])
        infos.append(CameraInfoData(width=width, height=height, k=p[:, :3].copy(), p=p, d=(0.0,) * 5,
                                    frame_id=f"camera_{i}"))
    return GroundTruthFrame(np.ascontiguousarray(left), np.ascontiguousarray(right), depth.astype(np.float32),
                            tuple(infos),
                            1_000_000_000)


def with_noise(frame: GroundTruthFrame, sigma: float, seed: int,
               stamp_ns: int | None = None) -> GroundTruthFrame:
    """The pair with independent N(0, sigma^2) grey-level noise on each image (clipped, rounded)."""
    rng = np.random.default_rng(seed)

    def noisy(image: np.ndarray) -> np.ndarray:
        return np.clip(np.rint(image + rng.normal(0.0, sigma, image.shape)), 0, 255).astype(np.uint8)

    return replace(frame, left=noisy(frame.left), right=noisy(frame.right),
                   stamp_ns=frame.stamp_ns if stamp_ns is None else stamp_ns)


def degraded(frame: GroundTruthFrame, seed: int) -> GroundTruthFrame:
    """The pair as a real camera would see it (fixed a priori, not tuned on KITTI): optical blur
    (Gaussian sigma 0.8 px), the right camera 5 % darker and 3 grey levels offset, a rectification
    residual of 0.25 px (right image shifted down), then sensor noise sigma 2 grey levels."""
    left = cv2.GaussianBlur(frame.left.astype(np.float32), (0, 0), 0.8)
    right = cv2.GaussianBlur(frame.right.astype(np.float32), (0, 0), 0.8) * 0.95 + 3.0
    shift = np.float32([[1, 0, 0], [0, 1, 0.25]])
    right = cv2.warpAffine(right, shift, (right.shape[1], right.shape[0]), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    blurred = replace(frame, left=np.clip(np.rint(left), 0, 255).astype(np.uint8),
                      right=np.clip(np.rint(right), 0, 255).astype(np.uint8))
    return with_noise(blurred, 2.0, seed)


def real_camera(frame: GroundTruthFrame, seed: int) -> GroundTruthFrame:
    """The pair through a fuller real-camera model, each step with a physical cause and values fixed a
    priori (not tuned on KITTI): optical blur (Gaussian sigma 1.0 px); vignetting (gain 1 - 0.25 r^2,
    r = 1 at the corners, centres 3 % of the width apart); the right camera 8 % darker and 2 grey levels
    offset (exposure and gain of two sensors); rectification resampling (both images shifted by half a
    pixel, bilinear, the right one by 0.3 px more in y: a residual of the calibration class KITTI's
    documents); a Bayer RGGB mosaic and OpenCV's bilinear demosaicing (colour cameras); sensor noise with
    shot noise, variance 2^2 + I / 20 grey levels^2 (read noise 2, 20 electrons per grey level)."""
    rng = np.random.default_rng(seed)
    height, width = frame.left.shape[:2]
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float32)

    def camera(image: np.ndarray, centre_x: float, gain: float, offset: float, dy: float) -> np.ndarray:
        value = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
        r2 = (((cols - centre_x) / (width / 2)) ** 2 + ((rows - height / 2) / (height / 2)) ** 2) / 2
        value = value * (gain * (1.0 - 0.25 * r2))[..., None] + offset
        shift = np.float32([[1, 0, 0.5], [0, 1, 0.5 + dy]])
        value = cv2.warpAffine(value, shift, (width, height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        mosaic = np.empty((height, width), np.float32)   # RGGB
        mosaic[0::2, 0::2], mosaic[0::2, 1::2] = value[0::2, 0::2, 0], value[0::2, 1::2, 1]
        mosaic[1::2, 0::2], mosaic[1::2, 1::2] = value[1::2, 0::2, 1], value[1::2, 1::2, 2]
        variance = 4.0 + np.clip(mosaic, 0, 255) / 20.0
        mosaic = np.clip(np.rint(mosaic + rng.normal(0.0, 1.0, mosaic.shape) * np.sqrt(variance)), 0, 255)
        # OpenCV names a Bayer pattern by its second row's first two pixels: RGGB is its "BG"
        return cv2.cvtColor(mosaic.astype(np.uint8), cv2.COLOR_BayerBG2RGB)

    return replace(frame, left=camera(frame.left, width * 0.485, 1.0, 0.0, 0.0),
                   right=camera(frame.right, width * 0.515, 0.92, 2.0, 0.3))


def run_processor(frames: Iterable[GroundTruthFrame], config: Any,
                  outputs: Any = None) -> Iterator[dict[str, np.ndarray]]:
    """Each frame through one DepthProcessor (in order): {'depth', 'confidence', 'uncertainty'} arrays
    (metres / [0, 1] / metres, NaN invalid; absent when not produced)."""
    from ccnext_ros.conversions import array_to_image, camera_info_data_to_msg, image_to_array, ns_to_stamp
    from ccnext_ros.processor import DepthProcessor, OutputSelection

    outputs = outputs or OutputSelection(disparity=False, points=False)
    processor = DepthProcessor(config)
    for frame in frames:
        messages = {}
        for side, info, rgb in (("left", frame.infos[0], frame.left), ("right", frame.infos[1], frame.right)):
            image = array_to_image(rgb, "rgb8")
            image.header.stamp = ns_to_stamp(frame.stamp_ns)
            info_msg = camera_info_data_to_msg(info)
            info_msg.header.stamp = image.header.stamp
            processor.add_info(side, info_msg)
            messages[side] = image
        processor.add_image("left", messages["left"], 1)
        pair = processor.add_image("right", messages["right"], 2)
        out = processor.process(pair, outputs)
        result = {"depth": image_to_array(out.depth).astype(np.float32)}
        if out.confidence is not None:
            result["confidence"] = image_to_array(out.confidence)
        if out.uncertainty is not None:
            result["uncertainty"] = image_to_array(out.uncertainty)
        yield result
