"""Message-level depth pipeline shared by the live depth_node and offline `ccnext-bag process`.

    add_info(side, CameraInfo)                      keeps the last few camera_infos per camera, by stamp
    add_image(side, Image, receive_time_ns) -> pair  checks size and stamps, decodes, pairs left/right
    calibration_ready(pair) -> bool                  its camera_infos are here (or known never to come)
    process(pair, outputs, info_wait_s) -> DepthOutputs
                                                    [rectify,] backend disparity [, post_process]
                                                    [, confidence] [, hole filling] [, min_confidence]
                                                    [, temporal filter] -> depth, disparity, cloud
                                                    [, confidence] [, uncertainty]
    reconfigure(config, backend)                    live parameters, between pairs

Clouds, viewer topic, calibration health, robot mask: with `points_voxel_size` > 0 points2 is an
unorganised voxel-grid cloud (ccnext_core.stereo.voxel); `points_period_s` leaves out clouds closer than
that to the last one by message stamp; `depth/color` is the depth on the demo's colour scale. The
calibration (ccnext_core.stereo.calibration_health) is checked on each new calibration and every
`calibration_check_period_s` of message time; each failed check is said once per calibration
(`notify`) and the newest result is in `calibration_health`. `mask_image` zero pixels are removed
from the disparity after every filter, so every output inherits the mask.

Confidence (`confidence_method: lr_check`): the backend runs a second time on the mirrored,
swapped pair, which gives the right view's disparity; each left pixel's confidence is how well
the two agree (ccnext_core.stereo.confidence). It is computed only when the confidence output is
selected or `min_confidence` > 0, which invalidates depth, disparity and points below it.

camera_info by stamp: each image is paired with the camera_info of the same stamp. A camera_info
may arrive after its image (bag write order, a separate driver thread); `process` waits up to
`info_wait_s` for it (the live node's worker thread) unless each camera's newest three camera_infos
carry one calibration of the images' size (then the newest is used at once: the late one almost always
repeats it; the one pair at a change of calibration takes the previous one), and
`ccnext-bag process` holds a pair back until `calibration_ready`. When an image's camera_info
cannot come any more (a newer one arrived, or the wait ran out), or a driver stamps its
camera_infos differently from its images (detected, said once), the newest camera_info is used.

Depth filters (docs/DEPTH_NODE.md, "Depth filters and uncertainty"): hole filling
(ccnext_core.stereo.holes), the temporal filter (ccnext_core.stereo.temporal; its state lives here, one stream
per processor, and `warmup_frames` says how early a split run must start) and depth/uncertainty
(ccnext_core.stereo.uncertainty, from the left-right difference of the confidence pass).

No rclpy.Node or executor here, and no thread of its own: the caller decides when to call what
(add_info may run in one thread while process waits in another). Every malformed input raises
`InputError(topic, problem)`; the pipeline keeps its state and works again as soon as good data
arrives. One-off remarks about the input (unrectified calibration, camera_info stamps that never
match) go to `notify` (default: kept in `notices`).
"""

from __future__ import annotations

import collections
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from ccnext_core.errors import CalibrationError, ImageEncodingError, MaskError, ModelInputError
from ccnext_core.evaluation.pictures import depth_colour_rgb
from ccnext_core.runtime.backend import make_backend
from ccnext_core.stereo.calibration_health import CalibrationHealth, check_calibration
from ccnext_core.stereo.confidence import (
    confidence_of_difference,
    lr_difference,
    mirrored_prediction,
    post_process_disparity,
    right_view_disparity,
)
from ccnext_core.stereo.geometry import CameraInfoData, StereoCamera
from ccnext_core.stereo.holes import FilledDisparity, fill_holes, filled_confidence
from ccnext_core.stereo.image_encoding import (
    ImageTooLargeError,
    image_message_size,
    image_message_to_rgb8,
    is_compressed_message,
    too_many_pixels,
)
from ccnext_core.stereo.mask import apply_mask, load_mask, mask_size_problem
from ccnext_core.stereo.rectify import (
    CalibrationKey,
    Rectifier,
    calibration_key,
    rectified_info,
    unrectified_reasons,
)
from ccnext_core.stereo.sgbm import SgbmMatcher
from ccnext_core.stereo.sync import StereoPair, StereoSynchronizer
from ccnext_core.stereo.temporal import TemporalConfig, TemporalFilter, warmup_frames
from ccnext_core.stereo.uncertainty import CCNEXT_MODEL, SGBM_MODEL, depth_sigma, disparity_sigma
from ccnext_core.stereo.voxel import voxel_grid

from .conversions import (
    array_to_image,
    camera_info_to_data,
    copy_header,
    make_disparity_image,
    points_to_cloud,
    stamp_to_ns,
)
from .params import DepthNodeConfig, ParameterError

SIDES = ("left", "right")
DEFAULT_TOPICS = {"left": "left/image_rect", "right": "right/image_rect",
                  "left_info": "left/camera_info", "right_info": "right/camera_info"}
_SGBM_DELTA_D = 1.0 / 16.0     # OpenCV's fixed-point disparity step
_MM_PER_M = 1000.0
_UINT16_MAX = 65535
_USED_OTHER_KEPT = 100        # stamps of images that took another camera_info (2 s of late ones at 50 Hz)
_STABLE_INFOS = 3             # this many equal calibrations in a row: a late camera_info is not waited for
_INFOS_KEPT_MIN = 10          # camera_infos kept per camera (at least queue_size + 5)
_CAMERAS_KEPT = 4             # calibrations whose StereoCamera is cached
_CALIBRATIONS_NOTED = 64      # calibrations remembered for the once-per-calibration remarks
_NOTICES_KEPT = 100


class MaskSizeError(ParameterError):
    """The robot mask does not have the images' size: nothing can be published until it is fixed."""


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
    confidence: bool = False    # opt-in: lr_check costs a second backend pass
    uncertainty: bool = False   # opt-in: depth/uncertainty (with lr_check: a second backend pass)
    color: bool = False         # depth/color, the viewer image

    @property
    def any(self) -> bool:
        return (self.depth or self.disparity or self.points or self.confidence or self.uncertainty
                or self.color)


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
    compute_s: float            # seconds spent in the backend (all its passes)
    confidence: Image | None = None   # 32FC1 in [0, 1], left view, header of depth
    uncertainty: Image | None = None  # 32FC1 sigma_z metres, NaN where depth is invalid, header of depth
    color: Image | None = None        # depth/color: rgb8, header of depth


def depth_to_millimetres(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres, NaN invalid -> (H, W) uint16 mm, 0 invalid (also beyond 65.535 m)."""
    mm = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * _MM_PER_M)
    return np.where((mm > 0) & (mm <= _UINT16_MAX), mm, 0).astype(np.uint16)


class DepthProcessor:
    """Pairs, validates and converts stereo messages; computes depth with a disparity backend.

    config: DepthNodeConfig. backend: anything with `name` and `compute(left_rgb, right_rgb)`
    (default: built from config.backend). topics: names used in InputError messages. notify:
    called with each one-off remark about the input (they are also kept in `notices`).
    """

    def __init__(self, config: DepthNodeConfig, backend: Any = None, topics: Mapping[str, str] | None = None,
                 notify: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.backend = backend if backend is not None else make_backend(config.backend)
        self.topics = {**DEFAULT_TOPICS, **(topics or {})}
        self.notices: collections.deque[str] = collections.deque(maxlen=_NOTICES_KEPT)
        self._notify = notify
        # Per camera: stamp ns -> (message, data), oldest first; guarded by _info_changed.
        self._infos: dict[str, OrderedDict[int, tuple[Any, CameraInfoData]]] = {
            side: OrderedDict() for side in SIDES}
        self._infos_kept = max(_INFOS_KEPT_MIN, config.queue_size + 5)
        self._info_changed = threading.Condition()
        self._stamps_matched = dict.fromkeys(SIDES, False)   # some image found its camera_info by stamp
        self._stamps_differ = dict.fromkeys(SIDES, False)    # ... never, and one could not: said once
        # The first image that took an older camera_info since none of its own had come, (stamp, lag
        # ns), until the next camera_info tells late (it has such an image's stamp) from stamped
        # differently; the stamps of the images that took another camera_info; late said already.
        self._undecided: dict[str, tuple[int, int] | None] = dict.fromkeys(SIDES)
        self._used_other: dict[str, collections.deque[int]] = {
            side: collections.deque(maxlen=_USED_OTHER_KEPT) for side in SIDES}
        self._late_said = dict.fromkeys(SIDES, False)
        # Per camera: calibration keys of the newest camera_infos (a stable stream repeats one).
        self._recent_keys: dict[str, collections.deque[CalibrationKey]] = {
            side: collections.deque(maxlen=_STABLE_INFOS) for side in SIDES}
        self._calibrations_noted: OrderedDict[CalibrationKey, None] = OrderedDict()
        self._cameras: OrderedDict[tuple, StereoCamera | CalibrationError] = OrderedDict()
        self._rectifier = Rectifier() if config.rectify else None
        self._temporal = TemporalFilter(temporal_config(config))
        self._last_stamp: dict[str, int | None] = dict.fromkeys(SIDES)
        self._sync = StereoSynchronizer(approximate=config.approximate_sync, slop_s=config.sync_slop,
                                        queue_size=config.queue_size)
        # clouds, calibration health, robot mask
        self._cloud_stamp: int | None = None          # stamp of the last cloud built
        self._image_size: tuple[int, int] | None = None   # (width, height) of the last pair processed
        self.calibration_health: CalibrationHealth | None = None   # newest check (read by the node)
        self.calibration_checks = 0
        self._health_key: tuple | None = None
        self._health_stamp = 0
        self._health_said: set[str] = set()           # checks whose failure was said for this calibration
        self._all_invalid_said: OrderedDict[tuple, None] = OrderedDict()   # calibrations: "all invalid" said
        self._mask = _robot_mask(config)
        if not config.rectify:
            for side in SIDES:
                if self.topics[side].rstrip("/").endswith("image_raw"):
                    self._note(f"{self.topics[side]}: the node needs rectified images and this topic is "
                               "named image_raw; fine if they are rectified already (e.g. a KITTI "
                               "synced+rectified drive), else set the parameter rectify: true")

    @property
    def warmup_frames(self) -> int:
        """Frames a run must start before its first output frame so that, with the temporal filter,
        its outputs equal a serial run's within 1e-3 px (ccnext_core.stereo.temporal.warmup_frames:
        temporal_hold_frames + ceil(log(1e-3 / temporal_delta) / log(1 - temporal_alpha))); 0 when off."""
        return warmup_frames(temporal_config(self.config))

    @property
    def dropped_unpaired(self) -> int:
        """Images the synchroniser discarded without a partner."""
        return self._sync.dropped

    @staticmethod
    def _check_side(side: str) -> None:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")

    def _note(self, text: str) -> None:
        self.notices.append(text)
        if self._notify is not None:
            self._notify(text)

    def add_info(self, side: str, msg: Any) -> None:
        """Keep one camera_info (by its stamp; the last few per camera). A stamp older than the
        newest one (bag loop) starts the camera's list afresh."""
        self._check_side(side)
        try:
            data = camera_info_to_data(msg)
        except CalibrationError as err:
            raise InputError(self.topics[f"{side}_info"], str(err), "calibration") from err
        stamp = stamp_to_ns(msg.header.stamp)
        with self._info_changed:
            self._judge_undecided(side, stamp)
            infos = self._infos[side]
            if infos and stamp < next(reversed(infos)):
                infos.clear()
            infos.pop(stamp, None)
            infos[stamp] = (msg, data)
            self._recent_keys[side].append(calibration_key(data))
            while len(infos) > self._infos_kept:
                infos.popitem(last=False)
            self._info_changed.notify_all()
        self._check_rectified(side, data)

    def _judge_undecided(self, side: str, info_stamp: int) -> None:
        """A camera_info after images used an older one: late, or stamped unlike the images."""
        undecided = self._undecided[side]
        if info_stamp in self._used_other[side]:
            self._undecided[side] = None
            if not self._late_said[side]:
                self._late_said[side] = True
                lag = f" (the newest camera_info was {undecided[1] / 1e6:.0f} ms older)" if undecided else ""
                self._note(f"{self.topics[f'{side}_info']}: camera_info arrives late: the one of image stamp "
                           f"{info_stamp} ns came after that image was processed{lag}; each image uses the "
                           "newest camera_info. Publish camera_info with its image, not after it")
            return
        if undecided is None:
            return
        image_stamp = undecided[0]
        if info_stamp > image_stamp:
            self._undecided[side] = None
            self._note_stamps_differ(side, image_stamp, info_stamp)

    def _note_stamps_differ(self, side: str, stamp: int, newest_stamp: int) -> None:
        self._note(f"{self.topics[f'{side}_info']}: camera_info stamps do not match the image stamps "
                   f"(image {stamp} ns, newest camera_info {newest_stamp} ns, "
                   f"{(newest_stamp - stamp) / 1e6:+.1f} ms); each image uses the newest camera_info")

    def _check_rectified(self, side: str, data: CameraInfoData) -> None:
        """Say once per calibration when a camera_info describes an unrectified camera."""
        key = calibration_key(data)
        if key in self._calibrations_noted:
            return
        self._calibrations_noted[key] = None
        while len(self._calibrations_noted) > _CALIBRATIONS_NOTED:
            self._calibrations_noted.popitem(last=False)
        reasons = unrectified_reasons(data)
        if reasons and not self.config.rectify:
            self._note(f"{self.topics[f'{side}_info']}: the calibration is of an unrectified camera "
                       f"({'; '.join(reasons)}). Depth uses P, which is right only for rectified images: "
                       "if the images are raw, set the parameter rectify: true (image_proc also publishes "
                       "this raw calibration beside its image_rect, so rectified input can look like this)")

    def add_image(self, side: str, msg: Any, receive_time_ns: int | None = None) -> StereoPair | None:
        """Decode one image and offer it for pairing; returns a complete StereoPair of Frames or None.

        Raises InputError for an image over `max_image_pixels` (checked before decoding), an
        undecodable image or a stamp not after the previous one of this camera; a stamp that goes
        back (bag loop, restarted driver) also clears the pairing queue so the new timeline pairs
        from the next image on.
        """
        self._check_side(side)
        topic = self.topics[side]
        receive_time_ns = time.monotonic_ns() if receive_time_ns is None else int(receive_time_ns)
        size = image_message_size(msg)
        if size is not None and size[0] * size[1] > self.config.max_image_pixels:
            raise InputError(topic, too_many_pixels(*size, self.config.max_image_pixels,
                                                    compressed=is_compressed_message(msg)), "size")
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
            # CompressedImage: refused unless its header gives a size within max_image_pixels
            rgb = image_message_to_rgb8(msg, self.config.max_image_pixels)
        except ImageTooLargeError as err:
            raise InputError(topic, str(err), "size") from err
        except ImageEncodingError as err:
            raise InputError(topic, str(err), "encoding") from err
        self._last_stamp[side] = stamp
        return self._sync.add(side, stamp, Frame(copy_header(msg.header), rgb, receive_time_ns))

    # camera_info by stamp --------------------------------------------------------------------
    def _lookup(self, side: str, stamp: int, final: bool) -> tuple[Any, CameraInfoData] | None:
        """The camera_info for an image of `stamp`: the one of that stamp, else the newest once the
        right one cannot come any more (a newer one is here, the stamps are known to differ, or
        `final`); None while it is worth waiting. Call with _info_changed held."""
        infos = self._infos[side]
        exact = infos.get(stamp)
        if exact is not None:
            self._stamps_matched[side], self._stamps_differ[side] = True, False  # late ones are waited for
            self._undecided[side] = None   # late stays said: a stable camera is not waited for (issue 24)
            return exact
        if not infos:
            return None
        newest_stamp = next(reversed(infos))
        if not (final or newest_stamp > stamp or self._stamps_differ[side]):
            return None
        if not self._stamps_matched[side] and not self._stamps_differ[side]:
            self._stamps_differ[side] = True
            if newest_stamp > stamp:
                self._note_stamps_differ(side, stamp, newest_stamp)
            else:  # theirs may still come (late): the next camera_info tells
                self._undecided[side] = (stamp, stamp - newest_stamp)
        if not self._used_other[side] or self._used_other[side][-1] != stamp:
            self._used_other[side].append(stamp)
        return infos[newest_stamp]

    def calibration_ready(self, pair: StereoPair) -> bool:
        """True when both camera_infos of `pair` are known: here by stamp, or decided (see _lookup)."""
        with self._info_changed:
            return all(self._lookup(side, stamp, final=False) is not None
                       for side, stamp in (("left", pair.left_stamp), ("right", pair.right_stamp)))

    def _calibration(self, pair: StereoPair, wait_s: float) -> tuple[tuple[Any, CameraInfoData], ...]:
        """((left msg, data), (right msg, data)) of `pair`, waiting up to `wait_s` for late ones."""
        stamps = (("left", pair.left_stamp), ("right", pair.right_stamp))
        with self._info_changed:
            # A camera whose newest camera_infos all carry one calibration almost always repeats it: its
            # late one is not waited for (the one pair at a change takes the previous calibration).
            # Measured: a late camera_info cost the node the whole wait, 50 ms, on most pairs of a DDS
            # link busy with points2 (docs/BENCHMARKS.md).
            size = pair.left.rgb.shape[1::-1]
            if all(self._calibration_stable(side, size) for side, _ in stamps):
                wait_s = 0.0
            deadline = time.monotonic() + max(wait_s, 0.0)
            while True:
                final = time.monotonic() >= deadline
                found = [self._lookup(side, stamp, final) for side, stamp in stamps]
                if all(info is not None for info in found) or final:
                    break
                self._info_changed.wait(max(deadline - time.monotonic(), 0.0))
        for (side, _), info in zip(stamps, found, strict=True):
            if info is None:
                raise InputError(self.topics[f"{side}_info"], "no camera_info received yet", "calibration")
        return tuple(found)

    def _calibration_stable(self, side: str, size: tuple[int, int]) -> bool:
        """The newest _STABLE_INFOS camera_infos of `side` carry one calibration, of the images' `size`
        (width, height): images of another size are a new camera mode whose camera_info is still to
        come, not a repeat. Call with _info_changed held."""
        keys, infos = self._recent_keys[side], self._infos[side]
        if len(keys) < _STABLE_INFOS or any(key != keys[0] for key in keys) or not infos:
            return False
        _, newest = infos[next(reversed(infos))]
        return (newest.width, newest.height) == tuple(size)

    def _stereo_camera(self, left: CameraInfoData, right: CameraInfoData) -> StereoCamera:
        """StereoCamera of two camera_infos (cached per calibration); raises InputError when degenerate."""
        key = (calibration_key(left), calibration_key(right))
        result = self._cameras.get(key)
        if result is None:
            baseline = self.config.baseline if self.config.baseline > 0 else None
            try:
                result = StereoCamera.from_camera_infos(left, right, baseline)
            except CalibrationError as err:
                result = err
            self._cameras[key] = result
            while len(self._cameras) > _CAMERAS_KEPT:
                self._cameras.popitem(last=False)
        if isinstance(result, CalibrationError):
            topics = f"{self.topics['left_info']} + {self.topics['right_info']}"
            raise InputError(topics, f"unusable calibration: {result}", "calibration")
        return result

    def _disparity_limits(self, camera: StereoCamera, width: int) -> tuple[float, float]:
        """(min, max) disparity px the backend searches, as stereo_image_proc reports it."""
        searched = getattr(self.backend, "disparity_search_range", None)
        if searched is not None:
            low, high = searched(width)
            return float(low), float(high)
        # A backend without a declared range: the disparities of the depth limits.
        limits = camera.depth_to_disparity(np.array([self.config.max_depth, self.config.min_depth]))
        return float(limits[0]), float(limits[1])

    def process(self, pair: StereoPair, outputs: OutputSelection = ALL_OUTPUTS,
                info_wait_s: float = 0.0) -> DepthOutputs:
        """Depth, depth/camera_info, disparity and points2 of one pair (each only if selected).

        info_wait_s: how long to wait for a camera_info that has not arrived yet (see the module
        docstring); 0 takes what is here. With `rectify` the images are rectified first and every
        output is in the rectified geometry (P), depth/camera_info included.
        """
        left, right = pair.left, pair.right
        if left.rgb.shape != right.rgb.shape:
            raise InputError(f"{self.topics['left']} + {self.topics['right']}",
                             f"left/right size mismatch: {left.rgb.shape[1]}x{left.rgb.shape[0]} vs "
                             f"{right.rgb.shape[1]}x{right.rgb.shape[0]}", "size")
        (left_msg, left_data), (_, right_data) = self._calibration(pair, info_wait_s)
        height, width = left.rgb.shape[:2]
        self._image_size = (width, height)
        if (left_data.width, left_data.height) != (width, height):
            self._check_health(pair.left_stamp, left_data, right_data, (width, height))
            raise InputError(self.topics["left_info"],
                             f"camera_info is {left_data.width}x{left_data.height} but the images are "
                             f"{width}x{height}", "size")
        left_rgb, right_rgb = left.rgb, right.rgb
        if self._rectifier is not None:
            try:
                left_rgb = self._rectifier.rectify(left_rgb, left_data)
                right_rgb = self._rectifier.rectify(right_rgb, right_data)
            except CalibrationError as err:
                raise InputError(f"{self.topics['left_info']} + {self.topics['right_info']}",
                                 f"cannot rectify: {err}", "calibration") from err
            left_data, right_data = rectified_info(left_data), rectified_info(right_data)
        keep = self._mask_for(width, height)   # raises MaskSizeError before the backend runs
        self._check_health(pair.left_stamp, left_data, right_data, (width, height), left_rgb, right_rgb)
        camera = self._stereo_camera(left_data, right_data)
        receive = max(left.receive_time_ns, right.receive_time_ns)
        if not outputs.any:
            return DepthOutputs(None, None, None, None, receive, 0.0)

        cfg, backend = self.config, self.backend   # reconfigure() runs between pairs, never during one
        start = time.perf_counter()
        try:
            disparity = self._backend_disparity(backend, left_rgb, right_rgb, cfg.post_process)
            confidence = lr_diff = None
            if cfg.confidence_method == "lr_check" and (outputs.confidence or outputs.uncertainty
                                                        or cfg.min_confidence > 0):
                confidence, lr_diff = self._confidence(backend, left_rgb, right_rgb, disparity)
        except ModelInputError as err:  # e.g. images too small for the backend
            raise InputError(f"{self.topics['left']} + {self.topics['right']}", f"{err}; pair dropped",
                             "size") from err
        compute_s = time.perf_counter() - start
        filled = None
        if cfg.fill_holes_max_px > 0:
            filled = fill_holes(disparity, cfg.fill_holes_max_px, self._searched_from(backend))
            disparity = filled.disparity
            if confidence is not None:
                confidence = filled_confidence(confidence, filled)
        if cfg.min_confidence > 0:
            disparity = np.where(confidence >= cfg.min_confidence, disparity, np.float32(np.nan))
        held = None
        if self._temporal.config.enabled:
            calibration = (calibration_key(left_data), calibration_key(right_data))
            disparity, held = self._temporal.update(disparity, stamp_to_ns(left.header.stamp), calibration)
        if keep is not None:  # the robot mask goes last: no filter may fill a masked pixel again
            disparity = apply_mask(disparity, keep)
            confidence = None if confidence is None else apply_mask(confidence, keep, 0.0)
        depth = camera.disparity_to_depth(disparity, cfg.min_depth, cfg.max_depth).astype(np.float32)
        self._check_all_invalid(depth, disparity, camera,
                                (calibration_key(left_data), calibration_key(right_data)))
        header = left.header

        depth_msg = depth_info = disparity_msg = cloud = None
        if outputs.depth:
            if cfg.depth_encoding == "16UC1":
                depth_msg = array_to_image(depth_to_millimetres(depth), "16UC1", header)
            else:
                depth_msg = array_to_image(depth, "32FC1", header)
            depth_info = _restamped_info(left_msg, left_data, header)
        if outputs.disparity:
            # Pixels outside the depth limits are NaN like the depth; min/max_disparity are the
            # searched range (stereo_image_proc's meaning).
            low, high = self._disparity_limits(camera, width)
            shown = np.where(np.isfinite(depth), disparity, np.float32(np.nan))
            disparity_msg = make_disparity_image(
                shown, camera.fx, camera.baseline, low, high,
                float(getattr(self.backend, "delta_d", _SGBM_DELTA_D)), header)
        if outputs.points and self._cloud_due(pair.left_stamp):
            colour = left_rgb if cfg.publish_colour_cloud else None
            points, colours = camera.depth_to_points(depth, colour, cfg.point_stride)
            if cfg.points_voxel_size > 0:
                cloud = voxel_cloud(points, colours, cfg.points_voxel_size, header)
            else:
                cloud = points_to_cloud(points, colours, header)
        confidence_msg = uncertainty_msg = color_msg = None
        if outputs.confidence and confidence is not None:
            confidence_msg = array_to_image(confidence, "32FC1", header)
        if outputs.uncertainty:
            sigma_z = self._uncertainty(backend, camera, depth, lr_diff, filled, held)
            uncertainty_msg = array_to_image(sigma_z, "32FC1", header)
        if outputs.color:
            color_msg = array_to_image(depth_colour_rgb(depth, cfg.min_depth, cfg.max_depth), "rgb8", header)
        return DepthOutputs(depth_msg, depth_info, disparity_msg, cloud, receive, compute_s, confidence_msg,
                            uncertainty_msg, color_msg)

    @staticmethod
    def _backend_disparity(backend: Any, left: np.ndarray, right: np.ndarray,
                           post_process: bool) -> np.ndarray:
        """(H, W) float32 left disparity of one pass, or with `post_process` monodepth2's blend of two."""
        height, width = left.shape[:2]
        disparity = np.asarray(backend.compute(left, right), dtype=np.float32)
        if disparity.shape != (height, width):
            raise RuntimeError(
                f"backend {backend.name} returned {disparity.shape}, expected {(height, width)}")
        if post_process:
            disparity = post_process_disparity(disparity, mirrored_prediction(backend.compute, left, right))
        return disparity

    @staticmethod
    def _searched_from(backend: Any) -> int:
        """First column the backend searches: sgbm leaves min_disparity + disparity_range unsearched."""
        if isinstance(backend, SgbmMatcher):
            return max(backend.config.min_disparity + backend.config.disparity_range, 0)
        return 0

    @classmethod
    def _confidence(cls, backend: Any, left: np.ndarray, right: np.ndarray,
                    disparity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(confidence, |d_L - d_R(u - d_L)| px) of `disparity` against the right view from a mirrored,
        swapped pass (ccnext_core.stereo.confidence)."""
        # Padding the mirrored pair by sgbm's unsearched margin gives the right view's last columns
        # a disparity too.
        right_view = right_view_disparity(backend.compute, left, right, cls._searched_from(backend))
        difference = lr_difference(disparity, right_view)
        return confidence_of_difference(difference), difference

    def _uncertainty(self, backend: Any, camera: StereoCamera, depth: np.ndarray, lr_diff: np.ndarray | None,
                     filled: FilledDisparity | None, held: np.ndarray | None) -> np.ndarray:
        """(H, W) float32 sigma_z metres of `depth` (ccnext_core.stereo.uncertainty), NaN where depth is
        invalid."""
        if isinstance(backend, SgbmMatcher):
            model = SGBM_MODEL
        else:  # the network predicts at the input size: its px errors grow with the resize
            model = CCNEXT_MODEL.scaled(depth.shape[1] / self.config.backend.input_width)
        sigma_d = disparity_sigma(model, depth.shape, lr_diff,
                                  None if filled is None else filled.filled,
                                  None if filled is None else filled.jump, held)
        return depth_sigma(depth, sigma_d, camera.fx, camera.baseline)

    def reconfigure(self, config: DepthNodeConfig, backend: Any = None) -> None:
        """Take a new config of the same inputs (live parameters) and optionally a new backend.

        Call between pairs (the node's worker does); sync, queue, rectify and size guard settings
        are those of the first config.
        """
        self._mask = _robot_mask(config)
        self.config = config
        self._temporal.reconfigure(temporal_config(config))
        if backend is not None:
            self.backend = backend

    def _check_all_invalid(self, depth: np.ndarray, disparity: np.ndarray, camera: StereoCamera,
                           key: tuple) -> None:
        """Say once per calibration when the backend found disparities but not one of them gives a
        depth inside [min_depth, max_depth]: an absurd calibration (fx = 1e300, a baseline in mm) would
        otherwise publish all-invalid depth without a word."""
        if key in self._all_invalid_said or np.isfinite(depth).any():
            return
        valid = disparity[np.isfinite(disparity) & (disparity > 0)]
        if valid.size == 0:
            return
        self._all_invalid_said[key] = None
        while len(self._all_invalid_said) > _CALIBRATIONS_NOTED:
            self._all_invalid_said.popitem(last=False)
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            median = float(camera.fx) * float(camera.baseline) / float(np.median(valid))
        topics = f"{self.topics['left_info']} + {self.topics['right_info']}"
        geometry = f"fx {float(camera.fx):.6g} px x baseline {float(camera.baseline):.6g} m / disparity"
        self._note(f"{topics}: all depth is invalid: the {valid.size} valid disparities give depths "
                   f"around {median:.3g} m ({geometry}), outside min_depth..max_depth "
                   f"({self.config.min_depth:g}..{self.config.max_depth:g} m): check the calibration (K, P) "
                   "and the depth limits")

    # clouds, calibration health, robot mask ---------------------------------------------------
    def _cloud_due(self, stamp: int) -> bool:
        """Whether the pair of `stamp` gets a cloud: `points_period_s` after the last one (by stamp;
        a stamp going back, a bag loop, starts afresh), or always with period 0."""
        period_ns = self.config.points_period_s * 1e9
        last = self._cloud_stamp
        if period_ns > 0 and last is not None and 0 <= stamp - last < period_ns:
            return False
        self._cloud_stamp = stamp
        return True

    def _mask_for(self, width: int, height: int) -> np.ndarray | None:
        """(H, W) bool robot mask (True = keep) of images of this size; None without a mask."""
        if self._mask is None:
            return None
        problem = mask_size_problem(self._mask, width, height, self.config.mask_image)
        if problem:
            raise MaskSizeError(f"parameter 'mask_image': {problem}")
        return self._mask

    def mask_problem(self, config: DepthNodeConfig) -> str | None:
        """Why `config`'s robot mask does not fit the images processed so far; None when it does
        (or no image came yet: the first pair checks it). For refusing a live change."""
        if not config.mask_image or self._image_size is None:
            return None
        return mask_size_problem(_robot_mask(config), *self._image_size, config.mask_image)

    def _check_health(self, stamp: int, left: CameraInfoData, right: CameraInfoData, size: tuple[int, int],
                      left_rgb: np.ndarray | None = None, right_rgb: np.ndarray | None = None) -> None:
        """Check the calibration when it is new or `calibration_check_period_s` of message time has
        passed; say each failed check once per calibration."""
        key = (calibration_key(left), calibration_key(right), size)
        new = key != self._health_key
        period_ns = self.config.calibration_check_period_s * 1e9
        if not new and (period_ns <= 0 or 0 <= stamp - self._health_stamp < period_ns):
            return
        baseline = self.config.baseline if self.config.baseline > 0 else None
        health = check_calibration(left, right, size, left_rgb, right_rgb, baseline)
        if new:
            self._health_key, self._health_said = key, set()
        self._health_stamp = stamp
        self.calibration_health = health
        self.calibration_checks += 1
        topics = f"{self.topics['left_info']} + {self.topics['right_info']}"
        for check in health.checks:
            if not check.ok and check.name not in self._health_said:
                self._health_said.add(check.name)
                self._note(f"{topics}: calibration health: {check.problem}")


def _robot_mask(config: DepthNodeConfig) -> np.ndarray | None:
    """The (H, W) bool robot mask of `config` (True = keep), None without one. build_config read it
    when mask_image was set (config.mask); the file is never read again here, so a mask file edited on
    disk does not reach a running pipeline until mask_image is set again."""
    if not config.mask_image:
        return None
    if config.mask is not None:
        return config.mask
    try:   # a config built without build_config
        return load_mask(config.mask_image, config.max_image_pixels)
    except MaskError as err:
        raise ParameterError(f"parameter 'mask_image': {err}") from err


def voxel_cloud(points: np.ndarray, colours: np.ndarray | None, voxel_size: float,
                header: Any) -> PointCloud2:
    """Unorganised (1 x M) PointCloud2 of the voxel-grid centroids of `points` (ccnext_core.stereo.voxel),
    rgb the voxels' mean colour; no invalid point, so is_dense."""
    centroids, mean_rgb = voxel_grid(points, colours, voxel_size)
    cloud = points_to_cloud(centroids[None], None if mean_rgb is None else mean_rgb[None], header)
    cloud.is_dense = True
    return cloud


def temporal_config(config: DepthNodeConfig) -> TemporalConfig:
    """The temporal filter settings of a node config."""
    return TemporalConfig(alpha=config.temporal_alpha, delta_px=config.temporal_delta,
                          hold_frames=config.temporal_hold_frames)


def _restamped_info(info: Any, data: CameraInfoData, header: Any) -> CameraInfo:
    """The left camera_info `data` (of message `info`) carrying the depth image's header."""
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
