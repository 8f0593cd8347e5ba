"""Rectification of raw camera images from their calibration (K, D, R, P), as ROS image_proc does.

A raw camera's CameraInfo holds the intrinsics ``K`` and distortion ``D`` of the raw image, the
rotation ``R`` from the raw camera frame into the rectified frame, and the projection ``P`` of the
rectified image. OpenCV's ``initUndistortRectifyMap(K, D, R, P[:3, :3])`` gives, for every
rectified pixel, the raw pixel it comes from; ``cv2.remap`` then samples the raw image there.
After rectification the image is described by ``rectified_info``: K = P[:3, :3], no distortion,
R = I, the same P, so the stereo geometry (``ccnext_core.stereo.geometry``) reads everything from P.

Distortion models: ``plumb_bob`` and ``rational_polynomial`` (OpenCV's standard model, 4 to 14
coefficients) and ``equidistant`` (OpenCV fisheye, 4 coefficients).
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np

from ccnext_core.errors import CalibrationError

from .geometry import CameraInfoData

STANDARD_MODELS = ("plumb_bob", "rational_polynomial", "")
FISHEYE_MODELS = ("equidistant", "fisheye")
_IDENTITY_ATOL = 1e-9
_MAPS_KEPT = 4   # calibrations whose maps are cached (both cameras of one rig, plus a change or two)

CalibrationKey = tuple


def calibration_key(info: CameraInfoData) -> CalibrationKey:
    """Hashable identity of everything that determines the rectification of one camera."""
    return (info.width, info.height, info.distortion_model, info.d,
            info.k.tobytes(), info.r.tobytes(), info.p.tobytes())


def unrectified_reasons(info: CameraInfoData) -> list[str]:
    """Why a camera_info describes a raw (unrectified) image: non-zero distortion, R not the identity.

    Empty when D is all zero (or absent) and R is the identity. (A K that differs from P[:3, :3]
    alone is a rescale a rectified stream can carry; it is not reported.)
    """
    reasons = []
    if any(abs(c) > _IDENTITY_ATOL for c in info.d):
        reasons.append(f"non-zero distortion D = [{', '.join(f'{c:.4g}' for c in info.d)}]")
    if not np.allclose(info.r, np.eye(3), rtol=0.0, atol=_IDENTITY_ATOL):
        reasons.append("R is not the identity")
    return reasons


def rectified_info(info: CameraInfoData) -> CameraInfoData:
    """The camera_info of the rectified image: K = P[:3, :3], no distortion, R = I, same P and size."""
    return CameraInfoData(width=info.width, height=info.height, k=info.p[:, :3].copy(), p=info.p.copy(),
                          r=np.eye(3), d=(), distortion_model="plumb_bob", frame_id=info.frame_id)


def rectification_maps(info: CameraInfoData) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y): two (height, width) float32 arrays, the raw pixel (x, y) of every rectified pixel.

    Raises CalibrationError for an unknown distortion model, a wrong number of coefficients, or a
    P whose left 3x3 block is not a camera matrix (fx or fy <= 0).
    """
    size = (info.width, info.height)
    if info.width <= 0 or info.height <= 0:
        raise CalibrationError(f"camera_info: image size must be > 0, got {info.width}x{info.height}")
    new_k = info.p[:, :3]
    if not (new_k[0, 0] > 0 and new_k[1, 1] > 0):
        raise CalibrationError("camera_info: P has no rectified camera matrix (fx or fy <= 0); "
                               "the camera is not calibrated for rectification")
    d = np.array(info.d, dtype=np.float64)
    model = info.distortion_model
    if model in FISHEYE_MODELS:
        if d.size != 4:
            raise CalibrationError(f"camera_info: {model} distortion needs 4 coefficients, got {d.size}")
        return cv2.fisheye.initUndistortRectifyMap(info.k, d, info.r, new_k, size, cv2.CV_32FC1)
    if model not in STANDARD_MODELS:
        raise CalibrationError(f"camera_info: distortion model {model!r} is not supported for "
                               f"rectification (plumb_bob, rational_polynomial, equidistant)")
    if d.size not in (0, 4, 5, 8, 12, 14):
        raise CalibrationError(f"camera_info: {model or 'plumb_bob'} distortion needs 4, 5, 8, 12 or 14 "
                               f"coefficients, got {d.size}")
    return cv2.initUndistortRectifyMap(info.k, d if d.size else None, info.r, new_k, size, cv2.CV_32FC1)


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Sample ``image`` (H, W[, C]) at ``maps`` (bilinear; pixels that fall outside become 0)."""
    return cv2.remap(image, maps[0], maps[1], interpolation=cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


class Rectifier:
    """Rectifies raw images of any number of cameras; the maps are computed once per calibration."""

    def __init__(self, kept: int = _MAPS_KEPT) -> None:
        self._maps: OrderedDict[CalibrationKey, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._kept = kept

    def maps(self, info: CameraInfoData) -> tuple[np.ndarray, np.ndarray]:
        """The cached maps of this calibration (computed on first use); raises CalibrationError."""
        key = calibration_key(info)
        maps = self._maps.get(key)
        if maps is None:
            maps = self._maps[key] = rectification_maps(info)
            while len(self._maps) > self._kept:
                self._maps.popitem(last=False)
        else:
            self._maps.move_to_end(key)
        return maps

    def rectify(self, image: np.ndarray, info: CameraInfoData) -> np.ndarray:
        """The rectified image (same size, dtype and channels) of a raw ``image`` described by ``info``."""
        if image.shape[:2] != (info.height, info.width):
            raise CalibrationError(f"camera_info is {info.width}x{info.height} but the image is "
                                   f"{image.shape[1]}x{image.shape[0]}")
        return remap(image, self.maps(info))

    @property
    def cached(self) -> int:
        """Calibrations whose maps are held."""
        return len(self._maps)
