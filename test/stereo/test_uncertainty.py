"""Depth uncertainty: the sigma_z formula, the sigma_d cases, and the calibration on a generated frame."""

from pathlib import Path

import numpy as np
import pytest

from ccnext_core.stereo.uncertainty import (
    SGBM_MODEL,
    DisparityNoiseModel,
    coverage,
    depth_sigma,
    disparity_sigma,
)

REPO = Path(__file__).resolve().parents[2]
MODEL = DisparityNoiseModel(floor_px=0.2, lr_gain=1.0, lr_cap_px=2.0, lr_missing_px=3.0, unchecked_px=0.4,
                            filled_px=1.5, filled_jump_gain=0.1)


def test_sigma_z_is_z_squared_sigma_d_over_f_b_and_matches_the_disparity_step():
    fx, baseline, sigma_d = 700.0, 0.5, 0.25
    depth = np.array([[2.0, 10.0, np.nan]], dtype=np.float32)
    sigma_z = depth_sigma(depth, np.full(depth.shape, sigma_d, np.float32), fx, baseline)
    assert sigma_z[0, :2] == pytest.approx(depth[0, :2] ** 2 * sigma_d / (fx * baseline))
    assert np.isnan(sigma_z[0, 2])
    # First order: the depth change of a sigma_d step in disparity.
    d = fx * baseline / depth[0, 1]
    step = fx * baseline / (d - 0.01) - fx * baseline / (d + 0.01)
    assert sigma_z[0, 1] == pytest.approx(step / 0.02 * sigma_d, rel=1e-3)
    with pytest.raises(ValueError):
        depth_sigma(depth, sigma_z, fx, 0.0)


def test_sigma_d_cases():
    diff = np.array([[0.0, 1.0, 5.0, np.nan]], dtype=np.float32)
    sigma = disparity_sigma(MODEL, diff.shape, diff)
    assert sigma[0].tolist() == pytest.approx([0.2, 1.2, 2.2, 3.0])     # floor, grown, capped, no right value
    assert disparity_sigma(MODEL, (1, 2))[0].tolist() == pytest.approx([0.4, 0.4])   # no LR pass
    filled = np.array([[False, True, False, False]])
    jump = np.array([[np.nan, 10.0, np.nan, np.nan]], dtype=np.float32)
    held = np.array([[False, False, True, False]])
    sigma = disparity_sigma(MODEL.scaled(2.0), diff.shape, diff, filled, jump, held)
    assert sigma[0].tolist() == pytest.approx([0.4, 5.0, 0.8, 6.0])


def test_coverage_counts_pixels_with_truth():
    depth = np.array([[1.0, 2.0, 3.0, np.nan]])
    share, count = coverage(depth, np.full(depth.shape, 0.1), np.array([[1.15, 2.3, np.nan, 1.0]]))
    assert (share, count) == (0.5, 2)


@pytest.mark.timeout(120)
def test_sgbm_uncertainty_is_calibrated_on_a_generated_frame_the_fit_did_not_use():
    pytest.importorskip("rclpy")
    import sys

    sys.path.insert(0, str(REPO / "scripts"))
    from depth_filter_data import SAMPLE_PARAMS, generated_frames, run_processor

    from ccnext_ros.params import load_params_file
    from ccnext_ros.processor import OutputSelection

    frame = generated_frames()[7]                      # odd: scripts/fit_uncertainty.py fits on even ones
    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    [result] = run_processor([frame], load_params_file(SAMPLE_PARAMS), outputs)
    share, count = coverage(result["depth"], result["uncertainty"], frame.depth_gt)
    assert count > 50_000 and 0.85 <= share <= 0.98
    assert np.array_equal(np.isnan(result["uncertainty"]), np.isnan(result["depth"]))
    assert SGBM_MODEL.scale == 1.0


@pytest.mark.timeout(120)
def test_sgbm_uncertainty_on_kitti_held_out_is_the_documented_lower_bound(shared_dir):
    """KITTI 2015 000005 is never seen by the fit. Measured 61.6 % within 2 sigma_z (docs/DEPTH_NODE.md):
    below the goal's 85 %, above the first version's 48 %: this guards against falling back; the upper
    bound is the goal's (more than 98 % would mean sigma_z is too loose)."""
    pytest.importorskip("rclpy")
    import sys

    sys.path.insert(0, str(REPO / "scripts"))
    from depth_filter_data import KITTI_PARAMS, kitti_frame, run_processor

    from ccnext_ros.params import load_params_file
    from ccnext_ros.processor import OutputSelection

    frame = kitti_frame(shared_dir / "data" / "kitti_stereo2015_000005")
    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    [result] = run_processor([frame], load_params_file(KITTI_PARAMS), outputs)
    share, count = coverage(result["depth"], result["uncertainty"], frame.depth_gt)
    assert count > 40_000 and 0.55 <= share <= 0.98
