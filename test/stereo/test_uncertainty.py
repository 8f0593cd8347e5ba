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


def _scripts():
    import sys

    if str(REPO / "scripts") not in sys.path:
        sys.path.insert(0, str(REPO / "scripts"))


@pytest.mark.timeout(120)
def test_sgbm_uncertainty_on_a_generated_frame_no_fit_used():
    """The shipped fit is on real KITTI odometry frames, so sigma_z is loose on the clean generated
    frames (99.1 % of the odd ones within 2 sigma_z) and within the goal through real_camera (96.5 %)."""
    pytest.importorskip("rclpy")
    _scripts()
    from depth_filter_data import SAMPLE_PARAMS, generated_frames, real_camera, run_processor

    from ccnext_ros.params import load_params_file
    from ccnext_ros.processor import OutputSelection

    frame = generated_frames()[7]
    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    config = load_params_file(SAMPLE_PARAMS)
    [clean] = run_processor([frame], config, outputs)
    [camera] = run_processor([real_camera(frame, seed=257)], config, outputs)
    share, count = coverage(clean["depth"], clean["uncertainty"], frame.depth_gt)
    assert count > 50_000 and 0.85 <= share <= 0.998
    share, count = coverage(camera["depth"], camera["uncertainty"], frame.depth_gt)
    assert count > 50_000 and 0.85 <= share <= 0.98
    assert np.array_equal(np.isnan(clean["uncertainty"]), np.isnan(clean["depth"]))
    assert SGBM_MODEL.scale == 1.0


@pytest.mark.timeout(120)
def test_sgbm_model_is_what_fit_uncertainty_prints_on_kitti_odometry(shared_dir, capsys):
    """SGBM_MODEL is reproducible: scripts/fit_uncertainty.py on the shared KITTI odometry 07 frames."""
    pytest.importorskip("rclpy")
    folder = shared_dir / "data" / "kitti_odometry_07"
    if not (folder / "image_depth_annotated").is_dir():
        pytest.skip(f"{folder} has no annotated depth")
    _scripts()
    import fit_uncertainty

    assert fit_uncertainty.main(["--odometry", str(folder)]) == 0
    [line] = [x for x in capsys.readouterr().out.splitlines() if x.startswith("SGBM_MODEL = ")]
    m = SGBM_MODEL
    assert line == (f"SGBM_MODEL = DisparityNoiseModel(floor_px={m.floor_px:.3f}, lr_gain={m.lr_gain:.3f}, "
                    f"lr_cap_px={m.lr_cap_px:.2f}, lr_missing_px={m.lr_missing_px:.3f}, "
                    f"unchecked_px={m.unchecked_px:.3f}, filled_px={m.filled_px:.3f}, "
                    f"filled_jump_gain={m.filled_jump_gain:.3f})")


@pytest.mark.timeout(120)
def test_kitti_ground_truth_sits_a_quarter_pixel_off_the_images_with_no_matcher(shared_dir):
    """Most of sgbm's 0.33 px median shortfall on KITTI 2015 000005 is in the data, not the matcher
    (scripts/diagnose_disparity_offset.py): with no matcher, the images agree best 0.25 px below the
    ground truth disparity, while on a generated frame (exact depth) the same measure gives 0."""
    folder = shared_dir / "data" / "kitti_stereo2015_000005"
    _scripts()
    from depth_filter_data import generated_frames, kitti_frame
    from diagnose_disparity_offset import gt_disparity, matcher_free_offset

    generated = generated_frames()[7]
    assert abs(matcher_free_offset(generated, gt_disparity(generated))) < 0.02
    kitti = kitti_frame(folder)
    assert -0.35 < matcher_free_offset(kitti, gt_disparity(kitti)) < -0.15


def _motorcycle():
    pytest.importorskip("skimage", reason="scikit-image (scripts/setup.sh) ships the Middlebury pair")
    _scripts()
    from depth_filter_data import middlebury_motorcycle

    return middlebury_motorcycle()


def test_sgbm_is_unbiased_on_middlebury_motorcycle():
    """On a real pair with structured-light ground truth sgbm reads no 0.3 px short (measured -0.007 px
    median), and the matcher-free offset is +0.06 px: the KITTI offset is KITTI's, not sgbm's."""
    frame = _motorcycle()
    from depth_filter_data import KITTI_PARAMS
    from diagnose_disparity_offset import gt_disparity, matcher_free_offset, sgbm_difference

    from ccnext_ros.params import load_params_file

    median, _, count = sgbm_difference([frame], load_params_file(KITTI_PARAMS).backend.sgbm)
    assert count > 200_000 and abs(median) < 0.1
    assert abs(matcher_free_offset(frame, gt_disparity(frame))) < 0.12


@pytest.mark.timeout(120)
def test_sgbm_uncertainty_on_middlebury_held_out():
    """Middlebury 2014 Motorcycle (quarter size, doffs 31 px) is never seen by the fit: 94.6 % within
    2 sigma_z (88.1 % with the earlier fit on generated scenes only)."""
    pytest.importorskip("rclpy")
    frame = _motorcycle()
    from depth_filter_data import KITTI_PARAMS, run_processor

    from ccnext_ros.params import load_params_file
    from ccnext_ros.processor import OutputSelection

    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    [result] = run_processor([frame], load_params_file(KITTI_PARAMS), outputs)
    share, count = coverage(result["depth"], result["uncertainty"], frame.depth_gt)
    assert count > 200_000 and 0.85 <= share <= 0.98


@pytest.mark.timeout(120)
def test_sgbm_uncertainty_on_kitti_held_out(shared_dir):
    """KITTI 2015 000005 is never seen by the fit (KITTI odometry 07). Measured 84.8 % within 2 sigma_z
    (docs/DEPTH_NODE.md; 61.6 % with the earlier fit on generated scenes only)."""
    pytest.importorskip("rclpy")
    _scripts()
    from depth_filter_data import KITTI_PARAMS, kitti_frame, run_processor

    from ccnext_ros.params import load_params_file
    from ccnext_ros.processor import OutputSelection

    frame = kitti_frame(shared_dir / "data" / "kitti_stereo2015_000005")
    outputs = OutputSelection(disparity=False, points=False, uncertainty=True)
    [result] = run_processor([frame], load_params_file(KITTI_PARAMS), outputs)
    share, count = coverage(result["depth"], result["uncertainty"], frame.depth_gt)
    assert count > 40_000 and 0.80 <= share <= 0.98


def test_fit_uncertainty_names_a_folder_without_annotations(tmp_path, capsys):
    _scripts()
    import fit_uncertainty

    assert fit_uncertainty.main(["--odometry", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {tmp_path} has no image_depth_annotated folder"]
