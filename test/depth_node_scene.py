"""Synthetic rectified stereo messages with known disparity, for the processor and node tests.

A random texture is seen by a rig with fx = FX px and baseline BASELINE m; the right image is the
left one shifted by DISPARITY px (right[:, x] = left[:, x + d]), so every pixel whose match lies
inside the image has depth FX * BASELINE / DISPARITY.
"""

import numpy as np
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

WIDTH, HEIGHT = 160, 64
FX = 100.0
BASELINE = 0.12
DISPARITY = 12
DEPTH = FX * BASELINE / DISPARITY          # 1.0 m
FRAME = "stereo_left_optical"
SGBM_RANGE = 32                            # disparity_range used with this scene
VALID_FROM = SGBM_RANGE + 8                # left columns sgbm cannot match (range + half window)


def texture(seed=0, height=HEIGHT, width=WIDTH):
    """(H, W, 3) uint8 RGB: pixel noise, slightly blurred so colours vary smoothly at sub-pixel scale."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (3, 3), 0.7)


def stereo_arrays(seed=0, disparity=DISPARITY):
    left = texture(seed)
    return left, np.ascontiguousarray(np.roll(left, -disparity, axis=1))


def header(stamp_ns, frame_id=FRAME):
    h = Header(frame_id=frame_id)
    h.stamp.sec, h.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return h


def image_msg(array, stamp_ns, encoding="rgb8", frame_id=FRAME):
    msg = Image(header=header(stamp_ns, frame_id), height=array.shape[0], width=array.shape[1],
                encoding=encoding, is_bigendian=0)
    msg.step = array.shape[1] * (array.shape[2] if array.ndim == 3 else 1) * array.dtype.itemsize
    msg.data = array.tobytes()
    return msg


def camera_info_msgs(stamp_ns=0, fx=FX, baseline=BASELINE, width=WIDTH, height=HEIGHT):
    """(left, right) CameraInfo of the rectified rig; right P[0,3] = -fx * baseline."""
    infos = []
    for tx in (0.0, -fx * baseline):
        msg = CameraInfo(header=header(stamp_ns), width=width, height=height, distortion_model="plumb_bob")
        cx, cy = (width - 1) / 2, (height - 1) / 2
        msg.k = [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0]
        msg.p = [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        msg.d = [0.0] * 5
        infos.append(msg)
    return tuple(infos)


def pair_msgs(stamp_ns, seed=0, encoding="rgb8", disparity=DISPARITY):
    left, right = stereo_arrays(seed, disparity)
    return image_msg(left, stamp_ns, encoding), image_msg(right, stamp_ns, encoding)


def depth_accuracy(depth, expected=DEPTH, valid_from=VALID_FROM):
    """Fraction of the matchable pixels (columns >= valid_from, 4-px border off) within 2 % of `expected`."""
    region = np.asarray(depth)[4:-4, valid_from:-4]
    return float(np.mean(np.abs(region - expected) <= 0.02 * expected))
