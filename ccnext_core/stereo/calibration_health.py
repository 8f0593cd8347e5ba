"""Calibration health of a rectified stereo pair: can its camera_infos and images give metric depth?

`check_calibration(left, right, image_size, left_rgb, right_rgb)` runs four checks and returns a
`CalibrationHealth`; each failed check carries its figure and the likely cause in one line:

    baseline    B = (P_left[0,3] - P_right[0,3]) / fx is in [0.01, 5] m and > 0: sensor_msgs/CameraInfo
                documents P_right[0,3] = -fx * B for the right camera of a rectified pair
    intrinsics  left and right fx, fy and cy agree within 0.5 %
    size        each camera_info's width x height is the images' size
    rows        sparse feature matches between the rectified left and right images (Shi-Tomasi corners
                + pyramidal Lucas-Kanade, kept when the backward track returns within 0.5 px) have a
                median vertical offset <= 1 px: a rectified pair has its matches on the same row

The rows check needs the images and `LIMITS.min_matches` matches; with fewer (a blank wall) it is
reported as not checked, never as a failure. Pure numpy / OpenCV, no ROS; cost at KITTI size:
`scripts/bench_calibration_check.py`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import CameraInfoData


@dataclass(frozen=True)
class HealthLimits:
    """Thresholds of the checks."""

    min_baseline_m: float = 0.01
    max_baseline_m: float = 5.0
    intrinsics_rtol: float = 0.005      # 0.5 %
    max_row_offset_px: float = 1.0
    min_matches: int = 20               # fewer feature matches: rows not checked
    max_features: int = 200
    max_track_error_px: float = 0.5     # forward-backward tracking disagreement that rejects a match


LIMITS = HealthLimits()


@dataclass(frozen=True)
class CheckResult:
    """One check: `figure` is what was measured ("0.5327 m"), `problem` the failure's one line."""

    name: str               # "baseline", "intrinsics", "size", "rows"
    ok: bool
    figure: str
    problem: str = ""


@dataclass(frozen=True)
class CalibrationHealth:
    """The checks of one calibration (and one pair for the rows check)."""

    checks: tuple[CheckResult, ...]

    @property
    def ok(self) -> bool:
        return all(check.ok for check in self.checks)

    @property
    def problems(self) -> tuple[str, ...]:
        return tuple(check.problem for check in self.checks if not check.ok)

    def check(self, name: str) -> CheckResult | None:
        return next((check for check in self.checks if check.name == name), None)

    def summary(self) -> str:
        """One line: the problems joined, or "calibration ok" with the figures."""
        if not self.ok:
            return "; ".join(self.problems)
        return "calibration ok: " + ", ".join(f"{check.name} {check.figure}" for check in self.checks)


@dataclass(frozen=True)
class RowOffset:
    """Vertical offset right - left of feature matches: median px (None with no match) and the count."""

    median_px: float | None
    matches: int


def check_baseline(left: CameraInfoData, right: CameraInfoData, baseline: float | None = None,
                   limits: HealthLimits = LIMITS) -> CheckResult:
    """The baseline from the P matrices (or the `baseline` parameter when given, > 0)."""
    low, high = limits.min_baseline_m, limits.max_baseline_m
    if baseline is not None and baseline > 0:
        figure = f"{baseline:.4g} m (baseline parameter)"
        if low <= baseline <= high:
            return CheckResult("baseline", True, figure)
        return CheckResult("baseline", False, figure, f"baseline parameter {baseline:.4g} m is outside "
                           f"[{low:g}, {high:g}] m: it must be in metres")
    fx = left.intrinsics()[0]
    tx_left = float(left.p[0, 3]) if np.any(left.p) else 0.0
    tx_right = float(right.p[0, 3]) if np.any(right.p) else 0.0
    b = (tx_left - tx_right) / fx if fx else 0.0
    figure = f"{b:.4g} m"
    if b == 0:
        return CheckResult("baseline", False, figure, "baseline 0 m: the right camera_info's P[0,3] "
                           f"({tx_right:g}) equals the left one; it must be -fx * B (the driver left it "
                           "unset?); set the baseline parameter or fix the calibration")
    if b < 0:
        return CheckResult("baseline", False, figure, f"baseline {b:.4g} m has the wrong sign: "
                           f"P_right[0,3] = {tx_right:g} must be -fx * B < 0 (sensor_msgs/CameraInfo); "
                           "left and right are swapped, or P[0,3] has the wrong sign")
    if b < low:
        return CheckResult("baseline", False, figure, f"baseline {b:.4g} m is below {low:g} m: P_right[0,3] "
                           f"= {tx_right:g} looks like -B in metres, but it must be -fx * B (px x m)")
    if b > high:
        return CheckResult("baseline", False, figure, f"baseline {b:.4g} m is above {high:g} m: "
                           f"P_right[0,3] = {tx_right:g} looks like -fx * B with B in millimetres; "
                           "it must be metres")
    return CheckResult("baseline", True, figure)


def check_intrinsics(left: CameraInfoData, right: CameraInfoData,
                     limits: HealthLimits = LIMITS) -> CheckResult:
    """fx, fy and cy of left and right agree within `intrinsics_rtol` (relative to the larger)."""
    (fx, fy, _, cy), (fx_r, fy_r, _, cy_r) = left.intrinsics(), right.intrinsics()
    differences = {}
    for name, a, b in (("fx", fx, fx_r), ("fy", fy, fy_r), ("cy", cy, cy_r)):
        scale = max(abs(a), abs(b))
        differences[name] = (abs(a - b) / scale if scale else 0.0, a, b)
    figure = ", ".join(f"{name} {100 * d:.2f} %" for name, (d, _, _) in differences.items())
    bad = [(name, d, a, b) for name, (d, a, b) in differences.items() if d > limits.intrinsics_rtol]
    if not bad:
        return CheckResult("intrinsics", True, figure)
    parts = ", ".join(f"{name} by {100 * d:.2f} % ({a:.6g} vs {b:.6g})" for name, d, a, b in bad)
    return CheckResult("intrinsics", False, figure, f"left and right differ in {parts}: the camera_infos "
                       "are not of one rectified pair (K of the raw cameras instead of the rectified P?)")


def check_size(left: CameraInfoData, right: CameraInfoData, image_size: tuple[int, int]) -> CheckResult:
    """Both camera_infos have the images' (width, height)."""
    width, height = image_size
    figure = f"{width}x{height}"
    wrong = [f"{side} camera_info is {info.width}x{info.height}" for side, info in
             (("left", left), ("right", right)) if (info.width, info.height) != (width, height)]
    if not wrong:
        return CheckResult("size", True, figure)
    return CheckResult("size", False, figure, f"{' and '.join(wrong)} but the images are {width}x{height}: "
                       "the camera_info is of another resolution (binning, or images resized without "
                       "scaling the camera_info)")


def row_offset(left_rgb: np.ndarray, right_rgb: np.ndarray, limits: HealthLimits = LIMITS) -> RowOffset:
    """Median vertical offset (px, right minus left, + = right image lower) of sparse matches.

    left_rgb, right_rgb: (H, W, 3) or (H, W) uint8 of one rectified pair. Corners of the left image
    are tracked into the right one with pyramidal Lucas-Kanade (5 levels: disparities up to about
    300 px) and back; a match is kept when both tracks succeed and the backward one returns within
    `max_track_error_px`.
    """
    import cv2

    def grey(image: np.ndarray) -> np.ndarray:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image

    left, right = grey(left_rgb), grey(right_rgb)
    corners = cv2.goodFeaturesToTrack(left, maxCorners=limits.max_features, qualityLevel=0.01,
                                      minDistance=7, blockSize=7)
    if corners is None:
        return RowOffset(None, 0)
    lk = {"winSize": (11, 11), "maxLevel": 4,
          "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)}
    tracked, found, _ = cv2.calcOpticalFlowPyrLK(left, right, corners, None, **lk)
    back, found_back, _ = cv2.calcOpticalFlowPyrLK(right, left, tracked, None, **lk)
    returned = np.linalg.norm((back - corners).reshape(-1, 2), axis=1) <= limits.max_track_error_px
    good = found.reshape(-1).astype(bool) & found_back.reshape(-1).astype(bool) & returned
    if not good.any():
        return RowOffset(None, 0)
    dy = (tracked - corners).reshape(-1, 2)[good, 1]
    return RowOffset(float(np.median(dy)), int(good.sum()))


def check_rows(left_rgb: np.ndarray, right_rgb: np.ndarray, limits: HealthLimits = LIMITS) -> CheckResult:
    """Feature matches of the rectified pair lie on one row (median |offset| <= max_row_offset_px)."""
    offset = row_offset(left_rgb, right_rgb, limits)
    if offset.median_px is None or offset.matches < limits.min_matches:
        return CheckResult("rows", True,
                           f"not checked ({offset.matches} feature matches, too little texture)")
    figure = f"{offset.median_px:+.2f} px ({offset.matches} matches)"
    if abs(offset.median_px) <= limits.max_row_offset_px:
        return CheckResult("rows", True, figure)
    return CheckResult("rows", False, figure, f"rows differ by {abs(offset.median_px):.1f} px (median of "
                       f"{offset.matches} feature matches): the pair is not rectified or the calibration "
                       "is stale")


def check_calibration(left: CameraInfoData, right: CameraInfoData, image_size: tuple[int, int],
                      left_rgb: np.ndarray | None = None, right_rgb: np.ndarray | None = None,
                      baseline: float | None = None, limits: HealthLimits = LIMITS) -> CalibrationHealth:
    """Every check of one calibration; `image_size` is the images' (width, height). The rows check
    runs when both images are given (rectified, of `image_size`); `baseline` > 0 replaces the one of
    the P matrices, as the node's parameter does."""
    checks = [check_baseline(left, right, baseline, limits), check_intrinsics(left, right, limits),
              check_size(left, right, image_size)]
    if left_rgb is not None and right_rgb is not None:
        checks.append(check_rows(left_rgb, right_rgb, limits))
    return CalibrationHealth(tuple(checks))
