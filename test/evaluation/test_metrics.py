"""Metrics against hand-computed values, the evaluation protocols, and the statistics."""

import numpy as np
import pytest

from ccnext_core.evaluation.metrics import (
    DRIVINGSTEREO,
    KITTI_EIGEN,
    depth_metrics,
    disparity_metrics,
    evaluate_depth,
    evaluate_disparity,
    garg_crop_mask,
)
from ccnext_core.evaluation.stats import compare, format_comparison, read_results


def test_depth_metrics_hand_computed():
    gt = np.array([10.0, 20.0])
    pred = np.array([12.0, 15.0])
    m = depth_metrics(gt, pred)
    # |2|/10 = 0.2, |5|/20 = 0.25
    assert m["abs_rel"] == pytest.approx(0.225)
    # 4/10 = 0.4, 25/20 = 1.25
    assert m["sq_rel"] == pytest.approx(0.825)
    assert m["rmse"] == pytest.approx(np.sqrt((4 + 25) / 2))
    assert m["rmse_log"] == pytest.approx(np.sqrt((np.log(10 / 12) ** 2 + np.log(20 / 15) ** 2) / 2))
    # ratios 1.2 and 1.333: one below 1.25, both below 1.5625
    assert (m["a1"], m["a2"], m["a3"]) == (0.5, 1.0, 1.0)


def test_disparity_metrics_hand_computed():
    gt = np.array([10.0, 100.0, 50.0, 4.0])
    pred = np.array([14.0, 104.0, 50.5, 0.0])
    m = disparity_metrics(gt, pred)
    assert m["epe"] == pytest.approx((4 + 4 + 0.5 + 4) / 4)
    # 4 px on 10 (40 %) is bad; 4 px on 100 (4 %) is not; 0.5 px is not; 4 px on 4 is bad.
    assert m["d1"] == pytest.approx(0.5)


def test_garg_crop_region():
    mask = garg_crop_mask(375, 1242)
    rows = np.flatnonzero(mask.any(1))
    cols = np.flatnonzero(mask.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)


def test_kitti_protocol_masks_and_clamps():
    gt = np.full((375, 1242), 10.0)
    gt[200, 600] = 90.0                     # beyond 80 m: ignored
    gt[10, 600] = 5.0                       # outside the Garg crop: ignored
    gt[201, 600] = 0.0                      # no data
    pred = np.full_like(gt, 10.0)
    pred[202, 600] = 500.0                  # clamped to 80 m
    pred[203, 600] = np.nan                 # backend gave no value
    m = evaluate_depth(gt, pred, KITTI_EIGEN)
    n = garg_crop_mask(375, 1242).sum() - 2  # minus the 90 m and the 0 pixels inside the crop
    assert m["abs_rel"] == pytest.approx(7.0 / (n - 1))
    assert m["density"] == pytest.approx((n - 1) / n)
    m_ds = evaluate_depth(gt, pred, DRIVINGSTEREO)
    # DrivingStereo: no crop, up to 120 m: the 90 m pixel (pred 10) and the 5 m one count, and the
    # 500 m prediction is clamped to 120 m instead.
    total = gt.size - 1 - 1
    assert m_ds["abs_rel"] == pytest.approx((11.0 + 1.0 + 80 / 90) / total)


def test_evaluate_disparity_ignores_missing():
    gt = np.array([[0.0, 10.0], [20.0, 30.0]])
    pred = np.array([[5.0, 10.0], [np.nan, 40.0]])
    m = evaluate_disparity(gt, pred)
    assert m["epe"] == pytest.approx(5.0) and m["d1"] == pytest.approx(0.5)
    assert m["disparity_density"] == pytest.approx(2 / 3)


def write_csv(path, values):
    lines = ["image,abs_rel,rmse"] + [f"img{i},{a},{r}" for i, (a, r) in enumerate(values)]
    path.write_text("\n".join(lines) + "\n")


def test_wilcoxon_bonferroni_comparison(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.exponential(0.1, 40)
    b = a + 0.02 + rng.normal(0, 0.002, 40)            # b is consistently worse in abs_rel
    rmse = rng.exponential(3.0, 40)
    write_csv(tmp_path / "a.csv", zip(a, rmse, strict=True))
    write_csv(tmp_path / "b.csv", zip(b, rmse + rng.normal(0, 1.0, 40), strict=True))
    rows = {c.metric: c for c in compare(read_results(tmp_path / "a.csv"), read_results(tmp_path / "b.csv"))}
    assert rows["abs_rel"].significant and rows["abs_rel"].corrected_p == pytest.approx(
        min(1.0, 2 * rows["abs_rel"].wilcoxon_p))
    assert not rows["rmse"].significant
    assert rows["abs_rel"].median_a == pytest.approx(np.median(a))
    # Exponential samples are not normal: Shapiro-Wilk rejects.
    assert rows["abs_rel"].shapiro_p_a < 0.05
    assert "abs_rel" in format_comparison(list(rows.values()))


def test_comparison_needs_shared_images(tmp_path):
    write_csv(tmp_path / "a.csv", [(0.1, 1.0)])
    with pytest.raises(ValueError, match="share"):
        compare(read_results(tmp_path / "a.csv"), read_results(tmp_path / "a.csv"))
