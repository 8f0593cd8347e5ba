"""Depth and disparity error metrics and the evaluation protocols of the paper, as standalone functions.

Depth in metres, disparity in pixels; arrays are numpy. Metric functions take flat arrays of valid
pixels (already masked); :func:`evaluate_depth` applies a :class:`DepthProtocol` first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
DISPARITY_METRICS = ("epe", "d1")


def depth_metrics(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """AbsRel, SqRel, RMSE, RMSE log and delta < 1.25, 1.25^2, 1.25^3 of positive depths (same shape)."""
    gt = np.asarray(gt, dtype=np.float64).ravel()
    pred = np.asarray(pred, dtype=np.float64).ravel()
    if gt.size == 0:
        return dict.fromkeys(DEPTH_METRICS, float("nan"))
    ratio = np.maximum(gt / pred, pred / gt)
    return {
        "abs_rel": float(np.mean(np.abs(gt - pred) / gt)),
        "sq_rel": float(np.mean((gt - pred) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((gt - pred) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


def disparity_metrics(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """End-point error (px) and D1: fraction of pixels with error > 3 px AND > 5 % of the true disparity."""
    gt = np.asarray(gt, dtype=np.float64).ravel()
    pred = np.asarray(pred, dtype=np.float64).ravel()
    if gt.size == 0:
        return dict.fromkeys(DISPARITY_METRICS, float("nan"))
    error = np.abs(gt - pred)
    return {"epe": float(error.mean()), "d1": float(np.mean((error > 3.0) & (error > 0.05 * np.abs(gt))))}


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """(H, W) bool: the Garg et al. crop used by the KITTI Eigen protocol."""
    mask = np.zeros((height, width), dtype=bool)
    rows = slice(int(0.40810811 * height), int(0.99189189 * height))
    mask[rows, int(0.03594771 * width):int(0.96405229 * width)] = True
    return mask


@dataclass(frozen=True)
class DepthProtocol:
    """Which ground-truth pixels count and how predictions are clamped (metres)."""

    name: str
    min_depth: float = 1e-3
    max_depth: float = 80.0
    garg_crop: bool = False


KITTI_EIGEN = DepthProtocol("kitti", 1e-3, 80.0, garg_crop=True)
DRIVINGSTEREO = DepthProtocol("drivingstereo", 1e-3, 120.0, garg_crop=False)
PROTOCOLS = {p.name: p for p in (KITTI_EIGEN, DRIVINGSTEREO)}


def depth_valid_mask(gt_depth: np.ndarray, protocol: DepthProtocol) -> np.ndarray:
    """(H, W) bool: ground truth finite, in (min_depth, max_depth) and inside the protocol's crop."""
    gt = np.asarray(gt_depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt) & (gt > protocol.min_depth) & (gt < protocol.max_depth)
    if protocol.garg_crop:
        mask &= garg_crop_mask(*gt.shape)
    return mask


def evaluate_depth(gt_depth: np.ndarray, pred_depth: np.ndarray, protocol: DepthProtocol) -> dict[str, float]:
    """Depth metrics of one (H, W) prediction under ``protocol``; predictions clamped to [min, max].

    NaN predictions (pixels a backend left invalid) are excluded; ``density`` is the fraction of valid
    ground-truth pixels that had a prediction.
    """
    if gt_depth.shape != pred_depth.shape:
        raise ValueError(f"prediction {pred_depth.shape} and ground truth {gt_depth.shape} differ in size")
    mask = depth_valid_mask(gt_depth, protocol)
    n_gt = int(mask.sum())
    mask &= np.isfinite(pred_depth)
    pred = np.clip(pred_depth[mask], protocol.min_depth, protocol.max_depth)
    result = depth_metrics(gt_depth[mask], pred)
    result["density"] = float(mask.sum() / n_gt) if n_gt else float("nan")
    return result


def evaluate_disparity(gt_disparity: np.ndarray, pred_disparity: np.ndarray) -> dict[str, float]:
    """EPE and D1 of one (H, W) prediction over pixels with ground truth > 0 and a finite prediction."""
    if gt_disparity.shape != pred_disparity.shape:
        raise ValueError(f"prediction {pred_disparity.shape} and ground truth {gt_disparity.shape} differ")
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt_disparity) & (gt_disparity > 0)
    n_gt = int(mask.sum())
    mask &= np.isfinite(pred_disparity)
    result = disparity_metrics(gt_disparity[mask], pred_disparity[mask])
    result["disparity_density"] = float(mask.sum() / n_gt) if n_gt else float("nan")
    return result


def abs_rel_map(gt_depth: np.ndarray, pred_depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 |gt - pred| / gt where ``mask``, NaN elsewhere (the Figure 1 error map)."""
    out = np.full(gt_depth.shape, np.nan, dtype=np.float32)
    out[mask] = np.abs(gt_depth[mask] - pred_depth[mask]) / gt_depth[mask]
    return out
