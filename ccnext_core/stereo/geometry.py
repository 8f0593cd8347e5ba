"""Rectified stereo geometry: calibration records, disparity <-> depth, resizing, point clouds.

Conventions used throughout this module:

- Pixel centres sit at integer coordinates (OpenCV / ROS): pixel (u, v) = (column, row) covers
  [u - 0.5, u + 0.5]. Resizing an image by a factor s maps u to u' = (u + 0.5) * s - 0.5, which is
  what ``cv2.resize`` does, so ``StereoCamera.resized`` and ``resize_disparity`` agree with it.
- Disparity is in pixels of the left view, ``d = u_left - u_right`` (> 0 for points in front of a
  horizontal rig). With ``doffs = cx_right - cx_left`` (Middlebury convention, 0 when both
  rectified cameras share cx) depth is ``Z = fx * B / (d + doffs)``.
- Points are in the left optical frame (REP 103 optical): x right, y down, z forward, metres.
- Invalid values are NaN, never 0.

Functions taking disparity or depth accept numpy arrays and torch tensors; torch is only used
when the caller passes a tensor, so importing this module does not import torch.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ccnext_core.errors import CalibrationError

# Two cameras of one rectified pair must share fx, fy and cy up to this (rtol, atol px).
_INTRINSICS_RTOL = 1e-6
_INTRINSICS_ATOL_PX = 1e-3


def _as_matrix(value: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    """Read-only float64 copy of ``value`` shaped ``shape``; flat ROS arrays (9 / 12 values) are accepted."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"CameraInfoData: {name} must be numeric, got {value!r}") from err
    if array.size == shape[0] * shape[1] and array.ndim in (1, 2):
        array = array.reshape(shape)
    if array.shape != shape:
        raise CalibrationError(
            f"CameraInfoData: {name} must be {shape[0]}x{shape[1]} (or {shape[0] * shape[1]} flat values), "
            f"got shape {array.shape}"
        )
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class CameraInfoData:
    """ROS-free mirror of sensor_msgs/CameraInfo (the fields this project uses).

    ``k`` (3,3), ``p`` (3,4) and ``r`` (3,3) are stored as read-only float64 arrays; flat sequences
    of 9 / 12 values (the message layout) are reshaped row-major. For the rectified images of a
    stereo pair, ``p[0, 3] = -fx * B`` relative to the rectified reference camera.
    """

    width: int
    height: int
    k: np.ndarray
    p: np.ndarray
    r: np.ndarray = field(default_factory=lambda: np.eye(3))
    d: tuple[float, ...] = ()
    distortion_model: str = "plumb_bob"
    frame_id: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "k", _as_matrix(self.k, (3, 3), "k"))
        object.__setattr__(self, "p", _as_matrix(self.p, (3, 4), "p"))
        object.__setattr__(self, "r", _as_matrix(self.r, (3, 3), "r"))
        object.__setattr__(self, "d", tuple(float(c) for c in self.d))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraInfoData):
            return NotImplemented
        return (
            (self.width, self.height, self.d, self.distortion_model, self.frame_id)
            == (other.width, other.height, other.d, other.distortion_model, other.frame_id)
            and np.array_equal(self.k, other.k)
            and np.array_equal(self.p, other.p)
            and np.array_equal(self.r, other.r)
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) of the rectified image: from P, or from K when P is all zero (uncalibrated P)."""
        source = self.k if not np.any(self.p) else self.p
        return float(source[0, 0]), float(source[1, 1]), float(source[0, 2]), float(source[1, 2])


def _check_finite_positive(value: float, what: str) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise CalibrationError(f"{what} must be finite and > 0, got {value}")
    return value


def _validate_camera_info(info: CameraInfoData, side: str) -> tuple[float, float, float, float]:
    """Check one camera_info on its own; returns its (fx, fy, cx, cy)."""
    where = f"{side} camera_info"
    if info.width <= 0 or info.height <= 0:
        raise CalibrationError(f"{where}: image size must be > 0, got {info.width}x{info.height}")
    for name in ("k", "p"):
        matrix = getattr(info, name)
        if not np.all(np.isfinite(matrix)):
            raise CalibrationError(
                f"{where}: {name.upper()} has non-finite entries: {matrix.ravel().tolist()}"
            )
    fx, fy, cx, cy = info.intrinsics()
    if fx <= 0:
        raise CalibrationError(f"{where}: fx must be > 0, got {fx} (is the camera calibrated?)")
    if fy <= 0:
        raise CalibrationError(f"{where}: fy must be > 0, got {fy} (is the camera calibrated?)")
    return fx, fy, cx, cy


@dataclass(frozen=True)
class StereoCamera:
    """Left-camera intrinsics, baseline and image size of one rectified stereo pair.

    fx, fy, cx, cy: px, left rectified camera, pixel centres at integer coordinates.
    baseline: metres, > 0, ``(P_left[0,3] - P_right[0,3]) / fx``.
    doffs: px, ``cx_right - cx_left`` (0 for most rigs; Middlebury-style pairs have it non-zero).
    width, height: px, the image size these numbers hold for.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    doffs: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "baseline"):
            value = _check_finite_positive(getattr(self, name), f"StereoCamera: {name}")
            object.__setattr__(self, name, value)
        for name in ("cx", "cy", "doffs"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise CalibrationError(f"StereoCamera: {name} must be finite, got {value}")
            object.__setattr__(self, name, value)
        for name in ("width", "height"):
            value = int(getattr(self, name))
            if value <= 0:
                raise CalibrationError(f"StereoCamera: {name} must be > 0, got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_camera_infos(
        cls, left: CameraInfoData, right: CameraInfoData, baseline: float | None = None
    ) -> StereoCamera:
        """Build from the two rectified camera_infos; raises CalibrationError naming what is wrong.

        ``baseline`` (metres) overrides the one computed from the right camera's P[0,3].
        """
        fx, fy, cx, cy = _validate_camera_info(left, "left")
        fx_r, fy_r, cx_r, cy_r = _validate_camera_info(right, "right")
        if (left.width, left.height) != (right.width, right.height):
            raise CalibrationError(
                f"left and right camera_info differ in image size: {left.width}x{left.height} "
                f"vs {right.width}x{right.height}"
            )
        for name, a, b in (("fx", fx, fx_r), ("fy", fy, fy_r), ("cy", cy, cy_r)):
            if not math.isclose(a, b, rel_tol=_INTRINSICS_RTOL, abs_tol=_INTRINSICS_ATOL_PX):
                raise CalibrationError(
                    f"left and right camera_info differ in {name}: {a} vs {b}; "
                    "the images are not from one rectified pair"
                )
        if baseline is not None:
            baseline = float(baseline)
            if not math.isfinite(baseline) or baseline <= 0:
                raise CalibrationError(f"baseline override must be finite and > 0 metres, got {baseline}")
        else:
            if not np.any(right.p):
                raise CalibrationError(
                    "right camera_info: P is all zero, so the baseline is unknown; "
                    "pass the baseline explicitly"
                )
            tx_left = float(left.p[0, 3]) if np.any(left.p) else 0.0
            baseline = (tx_left - float(right.p[0, 3])) / fx
            if baseline == 0:
                raise CalibrationError(
                    "right camera_info: P[0,3] equals the left one, so the baseline is 0; "
                    "P[0,3] of the right camera must be -fx * baseline (or pass the baseline explicitly)"
                )
            if baseline < 0:
                raise CalibrationError(
                    f"baseline (P_left[0,3] - P_right[0,3]) / fx is {baseline:.6g} m < 0: "
                    "left and right camera_info look swapped"
                )
        return cls(fx=fx, fy=fy, cx=cx, cy=cy, baseline=baseline, doffs=cx_r - cx,
                   width=left.width, height=left.height)

    def resized(self, width: int, height: int) -> StereoCamera:
        """The rig seen through images resized to ``width`` x ``height``: cx' = (cx + 0.5) * sx - 0.5."""
        width, height = int(width), int(height)
        if width <= 0 or height <= 0:
            raise ValueError(f"resized: size must be > 0, got {width}x{height}")
        sx, sy = width / self.width, height / self.height
        return StereoCamera(
            fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
            baseline=self.baseline, doffs=self.doffs * sx, width=width, height=height,
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> StereoCamera:
        """The rig after cropping both images to ``[x0, x0 + width) x [y0, y0 + height)``."""
        x0, y0, width, height = int(x0), int(y0), int(width), int(height)
        inside = x0 >= 0 and y0 >= 0 and x0 + width <= self.width and y0 + height <= self.height
        if width <= 0 or height <= 0 or not inside:
            raise ValueError(
                f"cropped: window x0={x0} y0={y0} {width}x{height} is empty or leaves the "
                f"{self.width}x{self.height} image"
            )
        return StereoCamera(fx=self.fx, fy=self.fy, cx=self.cx - x0, cy=self.cy - y0,
                            baseline=self.baseline, doffs=self.doffs, width=width, height=height)

    def padded(self, left: int, top: int, right: int, bottom: int) -> StereoCamera:
        """The rig after padding both images by the given pixel counts on each side."""
        left, top, right, bottom = int(left), int(top), int(right), int(bottom)
        if min(left, top, right, bottom) < 0:
            raise ValueError(f"padded: padding must be >= 0, got {(left, top, right, bottom)}")
        return StereoCamera(fx=self.fx, fy=self.fy, cx=self.cx + left, cy=self.cy + top,
                            baseline=self.baseline, doffs=self.doffs,
                            width=self.width + left + right, height=self.height + top + bottom)

    def disparity_to_depth(self, disparity: Any, min_depth: float | None = None,
                           max_depth: float | None = None) -> Any:
        """Depth in metres (same array type) from left-view disparity in px at this size; NaN invalid."""
        return disparity_to_depth(disparity, self.fx, self.baseline, self.doffs, min_depth, max_depth)

    def depth_to_disparity(self, depth: Any) -> Any:
        """Left-view disparity in px at this size from depth in metres; NaN invalid."""
        return depth_to_disparity(depth, self.fx, self.baseline, self.doffs)

    def depth_to_points(self, depth: np.ndarray, colour: np.ndarray | None = None,
                        stride: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
        """Organised cloud of a (height, width) depth map; see the module function."""
        return depth_to_points(depth, self.fx, self.fy, self.cx, self.cy, colour, stride)

    def left_info(self, frame_id: str = "") -> CameraInfoData:
        """CameraInfo of the left rectified camera at this size: P[0,3] = 0, R = I, no distortion."""
        k = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        return CameraInfoData(width=self.width, height=self.height, k=k, p=np.hstack([k, np.zeros((3, 1))]),
                              r=np.eye(3), d=(0.0,) * 5, frame_id=frame_id)

    def right_info(self, frame_id: str = "") -> CameraInfoData:
        """CameraInfo of the right rectified camera: cx + doffs, P[0,3] = -fx * baseline."""
        k = np.array([[self.fx, 0.0, self.cx + self.doffs], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        p = np.hstack([k, np.array([[-self.fx * self.baseline], [0.0], [0.0]])])
        return CameraInfoData(width=self.width, height=self.height, k=k, p=p, r=np.eye(3),
                              d=(0.0,) * 5, frame_id=frame_id)


def _is_tensor(value: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def _float_array(value: Any) -> np.ndarray:
    """float32 stays float32, float64 stays float64, anything else becomes float64 (float16 -> float32)."""
    array = np.asarray(value)
    if array.dtype == np.float16:
        return array.astype(np.float32)
    if not np.issubdtype(array.dtype, np.floating):
        return array.astype(np.float64)
    return array


def _reciprocal_scaled(values: Any, numerator: float, offset: float, lower: float | None,
                       upper: float | None) -> Any:
    """numerator / (values + offset); NaN where the sum is <= 0 or non-finite, or outside [lower, upper]."""
    if _is_tensor(values):
        torch = sys.modules["torch"]
        x = values if values.is_floating_point() else values.double()
        denom = x + offset
        valid = torch.isfinite(denom) & (denom > 0)
        out = numerator / torch.where(valid, denom, torch.ones_like(denom))
        if lower is not None:
            valid &= out >= lower
        if upper is not None:
            valid &= out <= upper
        return torch.where(valid, out, torch.full_like(out, float("nan")))
    x = _float_array(values)
    denom = x + x.dtype.type(offset)
    valid = np.isfinite(denom) & (denom > 0)
    out = x.dtype.type(numerator) / np.where(valid, denom, x.dtype.type(1))
    if lower is not None:
        valid &= out >= lower
    if upper is not None:
        valid &= out <= upper
    result = np.where(valid, out, x.dtype.type(np.nan))
    return result[()] if result.ndim == 0 else result


def disparity_to_depth(disparity: Any, fx: float, baseline: float, doffs: float = 0.0,
                       min_depth: float | None = None, max_depth: float | None = None) -> Any:
    """Depth ``Z = fx * baseline / (disparity + doffs)`` in the units of ``baseline``.

    disparity: array or tensor of any shape, px, left view; NaN where invalid.
    Returns the same kind (numpy float32 for float32 input, tensors keep dtype and device); NaN
    where ``disparity + doffs <= 0``, non-finite, or the depth is outside [min_depth, max_depth].
    """
    fx = _check_finite_positive(fx, "fx")
    baseline = _check_finite_positive(baseline, "baseline")
    return _reciprocal_scaled(disparity, fx * baseline, float(doffs), min_depth, max_depth)


def depth_to_disparity(depth: Any, fx: float, baseline: float, doffs: float = 0.0) -> Any:
    """Left-view disparity ``d = fx * baseline / Z - doffs`` in px; NaN where depth is <= 0 or non-finite."""
    fx = _check_finite_positive(fx, "fx")
    baseline = _check_finite_positive(baseline, "baseline")
    return _reciprocal_scaled(depth, fx * baseline, 0.0, None, None) - doffs


def resize_disparity(disparity: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize a (H, W) disparity map to (height, width) and scale its values by ``width / W``.

    Bilinear (cv2.INTER_LINEAR, half-pixel centres like ``StereoCamera.resized``) where all source
    pixels contributing to an output pixel are valid; elsewhere the nearest source pixel's value
    (cv2.INTER_NEAREST_EXACT), so NaN (invalid, any non-finite value) never bleeds into valid pixels
    and valid regions do not shrink. Returns float32.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    if disparity.ndim != 2 or disparity.size == 0:
        raise ValueError(f"resize_disparity: expected a non-empty (H, W) array, got shape {disparity.shape}")
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"resize_disparity: size must be > 0, got {width}x{height}")
    scale = np.float32(width / disparity.shape[1])
    valid = np.isfinite(disparity)
    size = (width, height)
    if valid.all():
        return cv2.resize(disparity, size, interpolation=cv2.INTER_LINEAR) * scale
    filled = np.where(valid, disparity, np.float32(0))
    linear = cv2.resize(filled, size, interpolation=cv2.INTER_LINEAR)
    weight = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
    nearest = cv2.resize(np.where(valid, disparity, np.float32(np.nan)), size,
                         interpolation=cv2.INTER_NEAREST_EXACT)
    # All four bilinear taps valid <=> weight 1 (up to float rounding in cv2's weights).
    fully_valid = weight > 0.999
    return np.where(fully_valid, linear / np.maximum(weight, 1e-6), nearest).astype(np.float32) * scale


def depth_to_points(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                    colour: np.ndarray | None = None,
                    stride: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """Back-project a depth map into an organised cloud in the left optical frame.

    depth: (H, W) metres, NaN / <= 0 / inf invalid. colour: optional (H, W, 3) uint8.
    stride: keep pixels (v, u) = (stride * i, stride * j); each keeps its true pixel coordinates.
    Returns points (H', W', 3) float32 (x right, y down, z forward; all three NaN where invalid),
    H' = ceil(H / stride), and colours (H', W', 3) uint8 decimated the same way (or None).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth_to_points: depth must be (H, W), got shape {depth.shape}")
    stride = int(stride)
    if stride < 1:
        raise ValueError(f"depth_to_points: stride must be >= 1, got {stride}")
    fx = _check_finite_positive(fx, "fx")
    fy = _check_finite_positive(fy, "fy")
    z = depth[::stride, ::stride].astype(np.float32)
    valid = np.isfinite(z) & (z > 0)
    z[~valid] = np.nan
    # per-column / per-row ray slopes, so the per-pixel work is two multiplications
    slope_x = ((np.arange(0, depth.shape[1], stride) - cx) / fx).astype(np.float32)
    slope_y = ((np.arange(0, depth.shape[0], stride) - cy) / fy).astype(np.float32)
    points = np.empty((*z.shape, 3), dtype=np.float32)
    np.multiply(z, slope_x[None, :], out=points[..., 0])
    np.multiply(z, slope_y[:, None], out=points[..., 1])
    points[..., 2] = z
    colours = None
    if colour is not None:
        colour = np.asarray(colour)
        if colour.shape != (*depth.shape, 3) or colour.dtype != np.uint8:
            raise ValueError(
                f"depth_to_points: colour must be {(*depth.shape, 3)} uint8, "
                f"got {colour.shape} {colour.dtype}"
            )
        colours = np.ascontiguousarray(colour[::stride, ::stride])
    return points, colours


def project_points(points: np.ndarray, fx: float, fy: float, cx: float,
                   cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of (..., 3) points in the optical frame; NaN where z <= 0 or non-finite."""
    points = _float_array(points)
    if points.shape[-1:] != (3,):
        raise ValueError(f"project_points: points must be (..., 3), got shape {points.shape}")
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    valid = np.isfinite(z) & (z > 0)
    z_safe = np.where(valid, z, 1)
    nan = points.dtype.type(np.nan)
    u = np.where(valid, fx * x / z_safe + cx, nan).astype(points.dtype)
    v = np.where(valid, fy * y / z_safe + cy, nan).astype(points.dtype)
    return u, v
