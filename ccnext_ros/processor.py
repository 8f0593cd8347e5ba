"""Message-level depth pipeline shared by the live depth_node and offline `ccnext-bag process`.

    add_info(side, CameraInfo)                      caches the newest camera_info per camera
    add_image(side, Image, receive_time_ns) -> pair  decodes, checks stamps, pairs left/right
    process(pair, outputs) -> DepthOutputs           backend disparity -> depth, disparity, cloud

No rclpy.Node, executor or threads here: the caller decides when to call what. Every malformed
input raises `InputError(topic, problem)`; the pipeline keeps its state and works again as soon
as good data arrives.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from ccnext_core.errors import CalibrationError, ImageEncodingError
from ccnext_core.geometry import CameraInfoData, StereoCamera
from ccnext_core.image_encoding import image_message_to_rgb8
from ccnext_core.inference import make_backend
from ccnext_core.sync import StereoPair, StereoSynchronizer

from .conversions import (
    array_to_image,
    camera_info_to_data,
    copy_header,
    make_disparity_image,
    points_to_cloud,
    stamp_to_ns,
)
from .params import DepthNodeConfig

SIDES = ("left", "right")
DEFAULT_TOPICS = {"left": "left/image_rect", "right": "right/image_rect",
                  "left_info": "left/camera_info", "right_info": "right/camera_info"}
_SGBM_DELTA_D = 1.0 / 16.0     # OpenCV's fixed-point disparity step
_MM_PER_M = 1000.0
_UINT16_MAX = 65535


class InputError(Exception):
    """A message the pipeline cannot use. `topic` names where it came from, `kind` groups repeats."""

    def __init__(self, topic: str, problem: str, kind: str = "input") -> None:
        super().__init__(f"{topic}: {problem}")
        self.topic, self.problem, self.kind = topic, problem, kind


@dataclass(frozen=True)
class OutputSelection:
    """Which outputs to build; the node sets a flag only where the topic has subscribers."""

    depth: bool = True          # depth image + depth/camera_info
    disparity: bool = True
    points: bool = True

    @property
    def any(self) -> bool:
        return self.depth or self.disparity or self.points


ALL_OUTPUTS = OutputSelection()


@dataclass(frozen=True)
class Frame:
    """One decoded image: header of the message, (H, W, 3) uint8 RGB, receive time (monotonic ns)."""

    header: Any
    rgb: np.ndarray
    receive_time_ns: int


@dataclass
class DepthOutputs:
    """Messages of one processed pair (None where not requested), all stamped like the left image."""

    depth: Image | None
    depth_info: CameraInfo | None
    disparity: DisparityImage | None
    points: PointCloud2 | None
    receive_time_ns: int        # when the pair became complete (the later image's receive time)
    compute_s: float            # seconds spent in the backend


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres, NaN invalid -> (H, W) uint16 mm, 0 invalid (also beyond 65.535 m)."""
    mm = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * _MM_PER_M)
    return np.where((mm > 0) & (mm <= _UINT16_MAX), mm, 0).astype(np.uint16)


class DepthProcessor:
    """Pairs, validates and converts stereo messages; computes depth with a disparity backend.

    config: DepthNodeConfig. backend: anything with `name` and `compute(left_rgb, right_rgb)`
    (default: built from config.backend). topics: names used in InputError messages.
    """

    def __init__(self, config: DepthNodeConfig, backend: Any = None,
                 topics: Mapping[str, str] | None = None) -> None:
        self.config = config
        self.backend = backend if backend is not None else make_backend(config.backend)
        self.topics = {**DEFAULT_TOPICS, **(topics or {})}
        self._infos: dict[str, tuple[CameraInfo, CameraInfoData] | None] = dict.fromkeys(SIDES)
        self._camera: tuple[Any, Any, StereoCamera | CalibrationError] | None = None
        self._last_stamp: dict[str, int | None] = dict.fromkeys(SIDES)
        self._sync = StereoSynchronizer(approximate=config.approximate_sync, slop_s=config.sync_slop,
                                        queue_size=config.queue_size)

    @property
    def dropped_unpaired(self) -> int:
        """Images the synchroniser discarded without a partner."""
        return self._sync.dropped

    @staticmethod
    def _check_side(side: str) -> None:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")

    def add_info(self, side: str, msg: Any) -> None:
        """Cache the newest camera_info of one camera (checked for sanity when a pair is processed)."""
        self._check_side(side)
        try:
            data = camera_info_to_data(msg)
        except CalibrationError as err:
            raise InputError(self.topics[f"{side}_info"], str(err), "calibration") from err
        self._infos[side] = (msg, data)

    def add_image(self, side: str, msg: Any, receive_time_ns: int | None = None) -> StereoPair | None:
        """Decode one image and offer it for pairing; returns a complete StereoPair of Frames or None.

        Raises InputError for an undecodable image or a stamp not after the previous one of this
        camera; a stamp that goes back (bag loop, restarted driver) also clears the pairing queue
        so the new timeline pairs from the next image on.
        """
        self._check_side(side)
        topic = self.topics[side]
        receive_time_ns = time.monotonic_ns() if receive_time_ns is None else int(receive_time_ns)
        stamp = stamp_to_ns(msg.header.stamp)
        last = self._last_stamp[side]
        if last is not None and stamp <= last:
            if stamp < last:
                self._last_stamp = dict.fromkeys(SIDES)
                self._last_stamp[side] = stamp
                self._sync.reset()
                problem = f"stamp went back by {(last - stamp) / 1e9:.3f} s; pairing restarted"
            else:
                problem = f"repeated stamp {stamp} ns; image dropped"
            raise InputError(topic, f"non-monotonic stamps: {problem}", "stamp")
        try:
            rgb = image_message_to_rgb8(msg)  # sensor_msgs/Image or CompressedImage
        except ImageEncodingError as err:
            raise InputError(topic, str(err), "encoding") from err
        self._last_stamp[side] = stamp
        return self._sync.add(side, stamp, Frame(copy_header(msg.header), rgb, receive_time_ns))

    def camera(self) -> StereoCamera:
        """StereoCamera of the newest camera_infos; raises InputError when missing or degenerate."""
        left, right = self._infos["left"], self._infos["right"]
        for side, info in (("left", left), ("right", right)):
            if info is None:
                raise InputError(self.topics[f"{side}_info"], "no camera_info received yet", "calibration")
        cached = self._camera
        if cached is None or cached[0] is not left[0] or cached[1] is not right[0]:
            baseline = self.config.baseline if self.config.baseline > 0 else None
            try:
                result: StereoCamera | CalibrationError = StereoCamera.from_camera_infos(
                    left[1], right[1], baseline)
            except CalibrationError as err:
                result = err
            cached = self._camera = (left[0], right[0], result)
        if isinstance(cached[2], CalibrationError):
            topics = f"{self.topics['left_info']} + {self.topics['right_info']}"
            raise InputError(topics, f"unusable calibration: {cached[2]}", "calibration")
        return cached[2]

    def process(self, pair: StereoPair, outputs: OutputSelection = ALL_OUTPUTS) -> DepthOutputs:
        """Depth, depth/camera_info, disparity and points2 of one pair (each only if selected)."""
        left, right = pair.left, pair.right
        if left.rgb.shape != right.rgb.shape:
            raise InputError(f"{self.topics['left']} + {self.topics['right']}",
                             f"left/right size mismatch: {left.rgb.shape[1]}x{left.rgb.shape[0]} vs "
                             f"{right.rgb.shape[1]}x{right.rgb.shape[0]}", "size")
        camera = self.camera()
        height, width = left.rgb.shape[:2]
        if (camera.width, camera.height) != (width, height):
            raise InputError(self.topics["left_info"],
                             f"camera_info is {camera.width}x{camera.height} but the images are "
                             f"{width}x{height}", "size")
        receive = max(left.receive_time_ns, right.receive_time_ns)
        if not outputs.any:
            return DepthOutputs(None, None, None, None, receive, 0.0)

        start = time.perf_counter()
        disparity = np.asarray(self.backend.compute(left.rgb, right.rgb), dtype=np.float32)
        compute_s = time.perf_counter() - start
        if disparity.shape != (height, width):
            raise RuntimeError(
                f"backend {self.backend.name} returned {disparity.shape}, expected {(height, width)}")
        cfg = self.config
        depth = camera.disparity_to_depth(disparity, cfg.min_depth, cfg.max_depth).astype(np.float32)
        header = left.header

        depth_msg = depth_info = disparity_msg = cloud = None
        if outputs.depth:
            if cfg.depth_encoding == "16UC1":
                depth_msg = array_to_image(depth_to_millimetres(depth), "16UC1", header)
            else:
                depth_msg = array_to_image(depth, "32FC1", header)
            info_msg, _ = self._infos["left"]
            depth_info = _restamped_info(info_msg, header)
        if outputs.disparity:
            # The disparities that pass the depth limits; pixels outside them are NaN like the depth.
            limits = camera.depth_to_disparity(np.array([cfg.max_depth, cfg.min_depth]))
            shown = np.where(np.isfinite(depth), disparity, np.float32(np.nan))
            disparity_msg = make_disparity_image(
                shown, camera.fx, camera.baseline, float(limits[0]), float(limits[1]),
                float(getattr(self.backend, "delta_d", _SGBM_DELTA_D)), header)
        if outputs.points:
            colour = left.rgb if cfg.publish_colour_cloud else None
            points, colours = camera.depth_to_points(depth, colour, cfg.point_stride)
            cloud = points_to_cloud(points, colours, header)
        return DepthOutputs(depth_msg, depth_info, disparity_msg, cloud, receive, compute_s)


def _restamped_info(info: Any, header: Any) -> CameraInfo:
    """A copy of the left camera_info carrying the depth image's header."""
    data = camera_info_to_data(info)
    msg = CameraInfo(width=data.width, height=data.height, distortion_model=data.distortion_model,
                     binning_x=int(info.binning_x), binning_y=int(info.binning_y))
    msg.header = copy_header(header)
    msg.k = data.k.reshape(9).copy()
    msg.p = data.p.reshape(12).copy()
    msg.r = data.r.reshape(9).copy()
    msg.d = list(data.d)
    msg.roi.x_offset, msg.roi.y_offset = int(info.roi.x_offset), int(info.roi.y_offset)
    msg.roi.width, msg.roi.height = int(info.roi.width), int(info.roi.height)
    msg.roi.do_rectify = bool(info.roi.do_rectify)
    return msg
