"""Deterministic synthetic stereo sequences with exact ground truth.

The scene is a street-like corridor built from axis-aligned boxes: a ground slab, two side walls,
a back wall, crates and poles between 2 and 60 m. Every pixel of each view is ray-cast into the
boxes from that view's own camera centre, so occlusions and disocclusions are exact (the right image
is rendered, not warped). Surfaces carry a procedural texture defined in world coordinates (lattice
value noise plus checkers), so both views see the same surface pattern and block matchers find it.

Frames: world x right, y down, z forward (the ROS optical convention); the camera starts at the
origin looking down +z, 1.65 m above the ground (KITTI's camera height), drives forward with a
slight sway and yaw. Depth is z-depth in the left camera frame, metres.

Only integer hashing, +, *, floor and libm cos/sin of a few pose angles are used, so a frame
renders bitwise identically on every run on one platform (the sample-bag test relies on this).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ccnext_core.stereo.geometry import CameraInfoData

CAMERA_HEIGHT_M = 1.65


@dataclass(frozen=True)
class SceneConfig:
    """Camera and sequence parameters.

    The defaults are KITTI's colour rig at half resolution (fx 721.54 / 2, baseline 0.54 m), cropped
    to 640x192 so both sides divide by 32 (what the network needs) and the bag stays small.
    """

    width: int = 640
    height: int = 192
    fx: float = 360.77
    fy: float = 360.77
    cx: float = 316.5
    cy: float = 91.0
    baseline: float = 0.54          # metres between the two camera centres
    frames: int = 20
    rate_hz: float = 10.0
    start_stamp_ns: int = 1_317_000_000_000_000_000  # a KITTI-era epoch time
    speed_m_per_frame: float = 0.55
    supersample: int = 2            # s x s rays per pixel, averaged (anti-aliasing for both views)
    seed: int = 2011


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in world coordinates, metres; ``albedo`` RGB in [0, 1]."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    albedo: tuple[float, float, float]
    texture_seed: int
    checker_m: float = 0.0          # checker period on its faces (0: none)


@dataclass(frozen=True)
class StereoFrame:
    """One rendered stereo pair.

    left, right: (H, W, 3) uint8 RGB. depth: (H, W) float32 metres, left view z-depth, > 0 everywhere.
    camera_to_world: (4, 4) float64 pose of the left camera.
    """

    index: int
    stamp_ns: int
    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    camera_to_world: np.ndarray = field(repr=False)


def make_scene(seed: int = 2011) -> tuple[Box, ...]:
    """The boxes of the scene; the crates' placement depends on ``seed``."""
    g = CAMERA_HEIGHT_M
    boxes = [
        Box((-80.0, g, -20.0), (80.0, g + 0.5, 90.0), (0.55, 0.53, 0.50), 1),          # ground
        Box((-6.5, -9.0, -20.0), (-5.5, g, 90.0), (0.75, 0.62, 0.50), 2, 1.2),        # left wall
        Box((6.5, -7.0, 6.0), (7.5, g, 90.0), (0.55, 0.65, 0.75), 3, 1.0),            # right wall
        Box((-90.0, -30.0, 62.0), (90.0, g, 63.0), (0.70, 0.72, 0.78), 4, 2.5),       # back wall
        Box((1.6, 0.15, 12.5), (3.0, g, 15.0), (0.80, 0.45, 0.35), 5, 0.4),           # crate ~2 m at the end
        Box((-1.2, -0.3, 46.0), (1.4, g, 48.5), (0.45, 0.70, 0.45), 6, 0.6),          # in the path, far
    ]
    rng = np.random.default_rng(seed)
    for i in range(10):
        side = -1.0 if i % 2 == 0 else 1.0
        x0 = side * rng.uniform(1.8, 4.2)
        width = rng.uniform(0.8, 1.8)
        z0 = rng.uniform(8.0, 58.0)
        length = rng.uniform(0.8, 4.0)
        top = g - rng.uniform(0.6, 2.2)
        lo, hi = (min(x0, x0 + side * width), top, z0), (max(x0, x0 + side * width), g, z0 + length)
        albedo = tuple(float(a) for a in rng.uniform(0.3, 0.9, size=3))
        boxes.append(Box(lo, hi, albedo, 10 + i, float(rng.choice([0.0, 0.3, 0.5]))))
    for i in range(4):  # thin poles: sharp occlusion edges
        x0 = (-1.0) ** i * rng.uniform(3.0, 5.0)
        z0 = rng.uniform(10.0, 50.0)
        boxes.append(Box((x0, -3.0, z0), (x0 + 0.15, g, z0 + 0.15), (0.85, 0.85, 0.80), 30 + i))
    return tuple(boxes)


def camera_infos(config: SceneConfig, left_tx: float = 0.0,
                 frame_ids: tuple[str, str] = ("camera_left", "camera_right"),
                 ) -> tuple[CameraInfoData, CameraInfoData]:
    """Rectified CameraInfo of both views.

    left_tx: the left camera's offset from the rig reference, metres (KITTI raw has ~0.06 m, since
    its P_rect are relative to camera 0); P[0,3] = fx * left_tx for the left camera and
    fx * (left_tx - baseline) for the right, so ``(P_l[0,3] - P_r[0,3]) / fx`` is the baseline.
    """
    k = np.array([[config.fx, 0.0, config.cx], [0.0, config.fy, config.cy], [0.0, 0.0, 1.0]])
    infos = []
    for tx, frame_id in ((left_tx, frame_ids[0]), (left_tx - config.baseline, frame_ids[1])):
        p = np.zeros((3, 4))
        p[:, :3] = k
        p[0, 3] = config.fx * tx
        infos.append(CameraInfoData(width=config.width, height=config.height, k=k.copy(), p=p,
                                    d=(0.0, 0.0, 0.0, 0.0, 0.0), frame_id=frame_id))
    return infos[0], infos[1]


def camera_pose(config: SceneConfig, index: int) -> np.ndarray:
    """(4, 4) camera-to-world pose of the left camera at frame ``index``."""
    yaw = math.radians(2.0) * math.sin(2.0 * math.pi * index / 30.0)
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    pose[:3, 3] = [0.35 * math.sin(2.0 * math.pi * index / 40.0), 0.0, config.speed_m_per_frame * index]
    return pose


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice hash -> float64 in [0, 1). ix, iy: int64 arrays."""
    h = (ix.astype(np.uint64) * np.uint64(0x9E3779B1) + iy.astype(np.uint64) * np.uint64(0x85EBCA77)
         + np.uint64(seed * 0xC2B2AE3D + 0x27D4EB2F)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x2C1B3C6D)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(12)
    h = (h * np.uint64(0x297A2D39)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(15)
    return h.astype(np.float64) / 4294967296.0


def _value_noise(s: np.ndarray, t: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """Smooth lattice noise in [0, 1) with cell size ``scale`` metres at surface coordinates (s, t)."""
    fs, ft = s / scale, t / scale
    i0, j0 = np.floor(fs), np.floor(ft)
    a, b = fs - i0, ft - j0
    a = a * a * (3.0 - 2.0 * a)
    b = b * b * (3.0 - 2.0 * b)
    i0, j0 = i0.astype(np.int64), j0.astype(np.int64)
    v00, v10 = _hash2(i0, j0, seed), _hash2(i0 + 1, j0, seed)
    v01, v11 = _hash2(i0, j0 + 1, seed), _hash2(i0 + 1, j0 + 1, seed)
    return (v00 * (1 - a) + v10 * a) * (1 - b) + (v01 * (1 - a) + v11 * a) * b


_OCTAVES = ((1.5, 0.30), (0.5, 0.25), (0.18, 0.20), (0.07, 0.15), (0.025, 0.10))
# Lambert-like constant shade per face normal (-x, +x, -y (top), +y, -z (facing camera), +z).
_FACE_SHADE = np.array([0.80, 0.70, 1.00, 0.50, 0.90, 0.60])


def _texture(boxes: tuple[Box, ...], hit: np.ndarray, axis: np.ndarray, points: np.ndarray,
             ) -> np.ndarray:
    """Surface colour (N, 3) in [0, 1] of the hit points (N, 3) on box ``hit`` (N,), face axis (N,)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    s = np.where(axis == 0, z, x)
    t = np.where(axis == 1, z, y)
    colour = np.zeros((len(hit), 3))
    for index, box in enumerate(boxes):
        sel = hit == index
        if not np.any(sel):
            continue
        ss, tt = s[sel], t[sel]
        pattern = np.full(ss.shape, 0.35)
        for octave, (scale, amplitude) in enumerate(_OCTAVES):
            pattern += amplitude * (_value_noise(ss, tt, scale, box.texture_seed * 16 + octave) - 0.5) * 2.0
        if box.checker_m > 0:
            parity = (np.floor(ss / box.checker_m) + np.floor(tt / box.checker_m)) % 2
            pattern += 0.15 * (parity - 0.5)
        tint = _value_noise(ss, tt, 3.0, box.texture_seed * 16 + 9)
        albedo = np.asarray(box.albedo)
        colour[sel] = np.clip(pattern, 0.05, 1.0)[:, None] * (albedo * (0.8 + 0.4 * tint[:, None]))
    return colour


def _ray_cast(boxes: tuple[Box, ...], origin: np.ndarray, directions: np.ndarray,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays ``origin + t * directions`` (N, 3) with the boxes (slab method).

    Returns t (N,) (inf on a miss), box index (N,) (-1 on a miss), face code (N,) in 0..5
    (2 * axis + (1 if the ray enters through the box's high side)).
    """
    d = np.where(directions == 0.0, 1e-12, directions)
    inv = 1.0 / d
    best_t = np.full(len(d), np.inf)
    best_box = np.full(len(d), -1, dtype=np.int64)
    best_face = np.zeros(len(d), dtype=np.int64)
    for index, box in enumerate(boxes):
        t1 = (np.asarray(box.lo) - origin) * inv
        t2 = (np.asarray(box.hi) - origin) * inv
        near = np.minimum(t1, t2)
        far = np.maximum(t1, t2).min(axis=1)
        axis = near.argmax(axis=1)
        t_near = np.take_along_axis(near, axis[:, None], axis=1)[:, 0]
        closer = (t_near <= far) & (t_near > 1e-6) & (t_near < best_t)
        best_t = np.where(closer, t_near, best_t)
        best_box = np.where(closer, index, best_box)
        enters_high = np.take_along_axis(d, axis[:, None], axis=1)[:, 0] < 0
        best_face = np.where(closer, 2 * axis + enters_high, best_face)
    return best_t, best_box, best_face


def _pixel_rays(config: SceneConfig, offsets: tuple[float, float]) -> np.ndarray:
    """Camera-frame ray directions (H*W, 3) with z = 1 through pixel centres + offsets (px)."""
    v, u = np.mgrid[0:config.height, 0:config.width].astype(np.float64)
    x = (u + offsets[0] - config.cx) / config.fx
    y = (v + offsets[1] - config.cy) / config.fy
    return np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)


def _render_view(config: SceneConfig, boxes: tuple[Box, ...], rotation: np.ndarray,
                 centre: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 image seen from camera centre ``centre`` with orientation ``rotation``."""
    n = config.supersample
    total = np.zeros((config.height * config.width, 3))
    for i in range(n):
        for j in range(n):
            offsets = ((j + 0.5) / n - 0.5, (i + 0.5) / n - 0.5)
            directions = _pixel_rays(config, offsets) @ rotation.T
            t, hit, face = _ray_cast(boxes, centre, directions)
            if np.any(hit < 0):
                raise RuntimeError("a ray left the scene; the back wall must close the view")
            points = centre + t[:, None] * directions
            total += _texture(boxes, hit, face // 2, points) * _FACE_SHADE[face][:, None]
    image = np.clip(np.rint(total / (n * n) * 255.0), 0, 255).astype(np.uint8)
    return image.reshape(config.height, config.width, 3)


def render_frame(config: SceneConfig, index: int, boxes: tuple[Box, ...] | None = None) -> StereoFrame:
    """Render frame ``index`` of the sequence: both views and the left view's exact depth."""
    boxes = make_scene(config.seed) if boxes is None else boxes
    pose = camera_pose(config, index)
    rotation, centre = pose[:3, :3], pose[:3, 3]
    right_centre = centre + rotation @ np.array([config.baseline, 0.0, 0.0])
    # Rays with camera-frame z = 1 make the ray parameter t equal to z-depth.
    t, hit, _ = _ray_cast(boxes, centre, _pixel_rays(config, (0.0, 0.0)) @ rotation.T)
    if np.any(hit < 0):
        raise RuntimeError("a ray left the scene; the back wall must close the view")
    stamp = config.start_stamp_ns + round(index * 1e9 / config.rate_hz)
    return StereoFrame(
        index=index,
        stamp_ns=stamp,
        left=_render_view(config, boxes, rotation, centre),
        right=_render_view(config, boxes, rotation, right_centre),
        depth=t.reshape(config.height, config.width).astype(np.float32),
        camera_to_world=pose,
    )


def render_sequence(config: SceneConfig) -> Iterator[StereoFrame]:
    """All ``config.frames`` frames in order."""
    boxes = make_scene(config.seed)
    for index in range(config.frames):
        yield render_frame(config, index, boxes)


# ---------------------------------------------------------------------------------------------
# Sample bags

@dataclass(frozen=True)
class SampleTopics:
    """Topic names of a sample bag (``depth`` None: no ground-truth topic)."""

    left_image: str = "/stereo/left/image_rect"
    right_image: str = "/stereo/right/image_rect"
    left_info: str = "/stereo/left/camera_info"
    right_info: str = "/stereo/right/camera_info"
    depth: str | None = "/stereo/left/depth_gt"
    left_frame: str = "stereo_left_optical"
    right_frame: str = "stereo_right_optical"


KITTI_TOPICS = SampleTopics(
    left_image="/kitti/camera_color_left/image_raw", right_image="/kitti/camera_color_right/image_raw",
    left_info="/kitti/camera_color_left/camera_info", right_info="/kitti/camera_color_right/camera_info",
    depth=None, left_frame="camera_color_left", right_frame="camera_color_right")
# The bare-.mcap variant: KITTI-raw-like left offset from camera 0 (P_left[0,3] != 0).
KITTI_LEFT_TX_M = 0.06
RECEIVE_DELAY_NS = 5_000_000  # log time = stamp + this, as a recorder would see it


def right_stamp_offset_ns(index: int) -> int:
    """Right-camera stamp lag of frame `index` in the bare variant, ns: 2 ms plus a deterministic jitter
    that grows by 7.919 us per frame (2.000-2.055 ms over the 8 bundled frames)."""
    return 2_000_000 + (index * 7919) % 3_000_001


def write_sample_bag(path: str | Path, config: SceneConfig = SceneConfig(),
                     topics: SampleTopics = SampleTopics(), image_codec: str | None = None) -> int:
    """Render the sequence into a rosbag2 MCAP bag; returns the frame count.

    zstd chunks with CRCs, one chunk per frame (so a damaged chunk costs one pair).

    Per frame, both CameraInfos, the ground-truth depth (32FC1 metres) and both rgb8 images, all
    stamped with the frame time; log times are stamp + 5 ms (+1 us per message, to keep the order).
    ``image_codec`` "png" / "jpeg": the images are sensor_msgs/CompressedImage on
    ``<image topic>/compressed`` instead (image_transport's compressed transport).
    """
    from ccnext_core.bags.io import BagWriter, camera_info_msg, compressed_image_msg, image_msg

    def image(rgb: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
        if image_codec:
            return compressed_image_msg(rgb, image_codec, stamp_ns, frame_id)
        return image_msg(rgb, "rgb8", stamp_ns, frame_id)

    suffix = "/compressed" if image_codec else ""
    left_info, right_info = camera_infos(config, frame_ids=(topics.left_frame, topics.right_frame))
    with BagWriter(path) as bag:
        for frame in render_sequence(config):
            log = frame.stamp_ns + RECEIVE_DELAY_NS
            bag.write_msg(topics.left_info, log, camera_info_msg(left_info, frame.stamp_ns))
            bag.write_msg(topics.right_info, log + 1000, camera_info_msg(right_info, frame.stamp_ns))
            if topics.depth:
                bag.write_msg(topics.depth, log + 2000,
                              image_msg(frame.depth, "32FC1", frame.stamp_ns, topics.left_frame))
            bag.write_msg(topics.left_image + suffix, log + 3000,
                          image(frame.left, frame.stamp_ns, topics.left_frame))
            bag.write_msg(topics.right_image + suffix, log + 4000,
                          image(frame.right, frame.stamp_ns, topics.right_frame))
            bag.flush()
    return config.frames


def write_bare_mcap(path: str | Path, config: SceneConfig = SceneConfig(frames=8),
                    topics: SampleTopics = KITTI_TOPICS) -> int:
    """Render the sequence into a bare .mcap file the way kitti2mcap writes one.

    mcap-ros2-support writer (ros2 profile, ros2msg schemas, zstd chunks, no metadata.yaml), rgb8
    images, per-camera stamps (the right camera ``right_stamp_offset_ns`` after the left), log time
    = header stamp, KITTI raw topic names and frame ids, and a KITTI-raw-like left P[0,3] =
    fx * 0.06 m. The writer computes chunk and summary CRCs; the data-section CRC, which it leaves
    0, is filled in afterwards (``mcap_writer.seal_data_crc``). Needs the ``mcap-ros2-support``
    package (a test extra). Returns the frame count.
    """
    from mcap_ros2.writer import Writer as McapRos2Writer

    from ccnext_core.bags.io import TYPESTORE
    from ccnext_core.bags.mcap_writer import seal_data_crc

    left_info, right_info = camera_infos(config, left_tx=KITTI_LEFT_TX_M,
                                         frame_ids=(topics.left_frame, topics.right_frame))
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists already, not overwriting")
    with path.open("wb") as f:
        writer = McapRos2Writer(f)
        schemas = {name: writer.register_msgdef(name, TYPESTORE.generate_msgdef(name, ros_version=2)[0])
                   for name in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo")}
        for frame in render_sequence(config):
            for side, image, info in (("left", frame.left, left_info), ("right", frame.right, right_info)):
                stamp = frame.stamp_ns + (right_stamp_offset_ns(frame.index) if side == "right" else 0)
                header = {"stamp": {"sec": stamp // 1_000_000_000, "nanosec": stamp % 1_000_000_000},
                          "frame_id": info.frame_id}
                info_topic = topics.left_info if side == "left" else topics.right_info
                image_topic = topics.left_image if side == "left" else topics.right_image
                writer.write_message(info_topic, schemas["sensor_msgs/msg/CameraInfo"], {
                    "header": header, "height": info.height, "width": info.width,
                    "distortion_model": info.distortion_model, "d": list(info.d),
                    "k": info.k.ravel().tolist(), "r": info.r.ravel().tolist(), "p": info.p.ravel().tolist(),
                    "binning_x": 0, "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
                }, log_time=stamp, publish_time=stamp)
                writer.write_message(image_topic, schemas["sensor_msgs/msg/Image"], {
                    "header": header, "height": image.shape[0], "width": image.shape[1],
                    "encoding": "rgb8", "is_bigendian": 0, "step": image.shape[1] * 3,
                    "data": image.tobytes(),
                }, log_time=stamp + 1, publish_time=stamp + 1)
        writer.finish()
    seal_data_crc(path)
    return config.frames
