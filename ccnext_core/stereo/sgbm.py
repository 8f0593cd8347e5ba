"""Classical disparity backend: OpenCV semi-global block matching, configured like stereo_image_proc.

Parameter names and defaults follow stereo_image_proc's disparity_node (ROS 2) with
``stereo_algorithm`` = 1 (SGBM): the images are matched in grey (stereo_image_proc converts to
mono8 too), ``full_dp`` selects cv2.STEREO_SGBM_MODE_HH (full two-pass dynamic programming) over
cv2.STEREO_SGBM_MODE_SGBM (the default five-direction single pass), and p1 / p2 are passed to
OpenCV as they are (not scaled by the window area). OpenCV's thread count is global state and is
left alone here; the caller decides it.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, fields

import cv2
import numpy as np

from ccnext_core.errors import ModelInputError

# stereo_image_proc's parameter names (as in a depth_node params file) -> SgbmConfig fields.
PARAMETER_NAMES = {"min_disparity": "min_disparity", "disparity_range": "disparity_range",
                   "correlation_window_size": "correlation_window_size",
                   "uniqueness_ratio": "uniqueness_ratio",
                   "speckle_size": "speckle_size", "speckle_range": "speckle_range",
                   "disp12_max_diff": "disp12_max_diff", "P1": "p1", "P2": "p2", "full_dp": "full_dp",
                   "prefilter_cap": "prefilter_cap"}


@dataclass(frozen=True)
class SgbmConfig:
    """SGBM settings; names, defaults and ranges as stereo_image_proc's disparity_node.

    min_disparity: px, first disparity searched. disparity_range: px, number of disparities
    searched, a multiple of 16. correlation_window_size: px, odd matching window width.
    uniqueness_ratio: % margin the best cost must beat the second best by. speckle_size: px,
    regions smaller than this are invalidated (0 disables). speckle_range: px, disparity variation
    allowed inside one region. disp12_max_diff: px, left-right consistency tolerance (OpenCV's
    SGBM always runs this check and uses 1 px for any value <= 1, so the default 0 acts as 1).
    p1, p2: smoothness penalties for disparity changes of 1 and > 1
    (p2 >= p1). full_dp: full two-pass DP (slower, more memory). prefilter_cap: clip of the
    x-derivative prefilter.
    """

    min_disparity: int = 0
    disparity_range: int = 64
    correlation_window_size: int = 15
    uniqueness_ratio: float = 15.0
    speckle_size: int = 100
    speckle_range: int = 4
    disp12_max_diff: int = 0
    p1: float = 200.0
    p2: float = 400.0
    full_dp: bool = False
    prefilter_cap: int = 31

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first field outside its range."""
        integers = ("min_disparity", "disparity_range", "correlation_window_size", "speckle_size",
                    "speckle_range", "disp12_max_diff", "prefilter_cap")
        for name in integers:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise ValueError(f"SgbmConfig.{name} must be an integer, got {value!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "full_dp" and not (isinstance(value, numbers.Real) and np.isfinite(value)):
                raise ValueError(f"SgbmConfig.{f.name} must be a finite number, got {value!r}")
        if not isinstance(self.full_dp, (bool, np.bool_)):
            raise ValueError(f"SgbmConfig.full_dp must be a bool, got {self.full_dp!r}")
        c = self
        checks = (
            ("min_disparity", -2048 <= c.min_disparity <= 2048, "in [-2048, 2048]"),
            ("disparity_range", 16 <= c.disparity_range <= 4096 and c.disparity_range % 16 == 0,
             "a multiple of 16 in [16, 4096]"),
            ("correlation_window_size", 1 <= c.correlation_window_size <= 255
             and c.correlation_window_size % 2 == 1, "odd and in [1, 255]"),
            ("uniqueness_ratio", 0 <= c.uniqueness_ratio <= 100, "in [0, 100]"),
            ("speckle_size", c.speckle_size >= 0, ">= 0"),
            ("speckle_range", c.speckle_range >= 0, ">= 0"),
            ("disp12_max_diff", c.disp12_max_diff >= 0, ">= 0"),
            ("p1", c.p1 >= 0, ">= 0"),
            ("p2", c.p2 >= c.p1, f">= p1 ({c.p1})"),
            ("prefilter_cap", 1 <= c.prefilter_cap <= 63, "in [1, 63]"),
        )
        for name, ok, requirement in checks:
            if not ok:
                raise ValueError(f"SgbmConfig.{name} must be {requirement}, got {getattr(c, name)!r}")


def _grey(image: np.ndarray, which: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ModelInputError(f"sgbm: {which} image must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 2:
        return image
    raise ModelInputError(f"sgbm: {which} image must be (H, W) or (H, W, 3), got shape {image.shape}")


class SgbmMatcher:
    """Disparity backend over cv2.StereoSGBM. One ``compute`` at a time per instance."""

    name = "sgbm"

    def __init__(self, config: SgbmConfig | None = None) -> None:
        self.config = config if config is not None else SgbmConfig()
        c = self.config
        mode = cv2.STEREO_SGBM_MODE_HH if c.full_dp else cv2.STEREO_SGBM_MODE_SGBM
        self._matcher = cv2.StereoSGBM_create(
            minDisparity=c.min_disparity,
            numDisparities=c.disparity_range,
            blockSize=c.correlation_window_size,
            P1=round(c.p1),
            P2=round(c.p2),
            disp12MaxDiff=c.disp12_max_diff,
            preFilterCap=c.prefilter_cap,
            uniquenessRatio=round(c.uniqueness_ratio),
            speckleWindowSize=c.speckle_size,
            speckleRange=c.speckle_range,
            mode=mode,
        )

    def min_width(self) -> int:
        """Narrowest image px OpenCV's SGBM accepts: wider than max(min_disparity + disparity_range, 0)
        plus half the window (measured on OpenCV 5.1; narrower images raise there)."""
        c = self.config
        return max(c.min_disparity + c.disparity_range, 0) + c.correlation_window_size // 2 + 1

    def disparity_search_range(self, width: int) -> tuple[float, float]:
        """(first, last) disparity px searched, as stereo_image_proc reports them in DisparityImage:
        min_disparity .. min_disparity + disparity_range - 1 (any image width)."""
        c = self.config
        return float(c.min_disparity), float(c.min_disparity + c.disparity_range - 1)

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Left-view disparity of one rectified pair.

        left, right: (H, W, 3) uint8 RGB or (H, W) uint8 grey, same size, at least ``min_width()``
        px wide (else ModelInputError, before OpenCV is called).
        Returns (H, W) float32 px (OpenCV's 1/16 px fixed point divided by 16); NaN where SGBM
        found no match (below min_disparity, filtered by uniqueness / speckle / left-right check,
        or the left border it cannot search) and where the disparity is <= 0 (no finite depth).
        """
        left_grey, right_grey = _grey(left, "left"), _grey(right, "right")
        if left_grey.shape != right_grey.shape:
            raise ModelInputError(
                f"sgbm: left and right images differ in size: {left_grey.shape} vs {right_grey.shape}"
            )
        width, c = left_grey.shape[1], self.config
        if width < self.min_width():
            raise ModelInputError(
                f"sgbm: images {width} px wide are too narrow for min_disparity {c.min_disparity} + "
                f"disparity_range {c.disparity_range} with correlation_window_size "
                f"{c.correlation_window_size} "
                f"(needs at least {self.min_width()} px)")
        raw = self._matcher.compute(left_grey, right_grey)  # int16, disparity * 16
        disparity = raw.astype(np.float32) / np.float32(16.0)
        invalid = (raw < self.config.min_disparity * 16) | (disparity <= 0)
        disparity[invalid] = np.nan
        return disparity
