"""Depth filters through DepthProcessor: defaults bit-identical, hole filling with its confidence cap,
the temporal filter's state and warm-up, depth/uncertainty, live changes, and ccnext-bag process."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402

from ccnext_core.stereo.confidence import matcher_lr_confidence  # noqa: E402
from ccnext_core.stereo.geometry import StereoCamera  # noqa: E402
from ccnext_core.stereo.sgbm import SgbmMatcher  # noqa: E402
from ccnext_core.stereo.uncertainty import SGBM_MODEL  # noqa: E402
from ccnext_ros.conversions import camera_info_to_data, image_to_array  # noqa: E402
from ccnext_ros.params import ParameterError, build_config, live_update  # noqa: E402
from ccnext_ros.processor import DepthProcessor, OutputSelection  # noqa: E402

SECOND = 1_000_000_000
REPO = Path(__file__).resolve().parents[2]
BASE = {"disparity_range": scene.SGBM_RANGE, "correlation_window_size": 5}
GAP = slice(80, 84)   # the hole the test backend leaves


class HoleBackend:
    """Constant `disparity` with NaN in the first 10 columns and in columns GAP (of the unmirrored view)."""

    name = "holes"

    def __init__(self, disparity=float(scene.DISPARITY)):
        self.disparity = disparity

    def compute(self, left, right):
        out = np.full(left.shape[:2], self.disparity, dtype=np.float32)
        out[:, :10] = np.nan
        out[:, GAP] = np.nan
        return out


def _pair(processor, stamp_ns, seed=0, fx=scene.FX):
    for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp_ns, fx=fx), strict=True):
        processor.add_info(side, info)
    left, right = scene.pair_msgs(stamp_ns, seed)
    processor.add_image("left", left, 10)
    return processor.add_image("right", right, 20)


def _disparity(out):
    return image_to_array(out.disparity.image)


def test_defaults_are_bit_identical_to_the_plain_pipeline():
    config = build_config(BASE)
    processor = DepthProcessor(config)
    matcher = SgbmMatcher(config.backend.sgbm)
    infos = [camera_info_to_data(m) for m in scene.camera_info_msgs()]
    camera = StereoCamera.from_camera_infos(*infos)
    for i, seed in enumerate((0, 1, 2)):
        out = processor.process(_pair(processor, (i + 1) * SECOND // 10, seed),
                                OutputSelection(confidence=True))
        left, right = scene.stereo_arrays(seed)
        disparity = matcher.compute(left, right)
        depth = camera.disparity_to_depth(disparity, config.min_depth, config.max_depth).astype(np.float32)
        assert np.array_equal(image_to_array(out.depth), depth, equal_nan=True)
        shown = np.where(np.isfinite(depth), disparity, np.nan)
        assert np.array_equal(_disparity(out), shown, equal_nan=True)
        expected = matcher_lr_confidence(matcher.compute, left, right, disparity, pad_px=scene.SGBM_RANGE)
        assert np.array_equal(image_to_array(out.confidence), expected)
        assert out.uncertainty is None
    assert processor.warmup_frames == 0


def test_holes_are_filled_with_capped_confidence_and_min_confidence_removes_them():
    processor = DepthProcessor(build_config({**BASE, "fill_holes_max_px": 8}), HoleBackend())
    out = processor.process(_pair(processor, SECOND), OutputSelection(confidence=True))
    disparity, confidence = _disparity(out), image_to_array(out.confidence)
    assert (disparity[:, GAP] == scene.DISPARITY).all() and np.isnan(disparity[:, :10]).all()
    assert (confidence[:, GAP] <= 0.5).all() and (confidence[:, GAP] > 0).all()
    assert (confidence[:, 100:120] > 0.5).all()                     # matched pixels keep their confidence
    strict_config = build_config({**BASE, "fill_holes_max_px": 8, "min_confidence": 0.6})
    strict = DepthProcessor(strict_config, HoleBackend())
    strict_disparity = _disparity(strict.process(_pair(strict, SECOND)))
    assert np.isnan(strict_disparity[:, GAP]).all() and np.isfinite(strict_disparity[:, 100:120]).all()
    short = DepthProcessor(build_config({**BASE, "fill_holes_max_px": 3}), HoleBackend())
    assert np.isnan(_disparity(short.process(_pair(short, SECOND)))[:, GAP]).all()   # a 4-px run stays


def test_temporal_filter_averages_and_resets_on_a_new_calibration():
    backend = HoleBackend(12.0)
    config = build_config({**BASE, "temporal_alpha": 0.4, "temporal_hold_frames": 2})
    processor = DepthProcessor(config, backend)
    assert processor.warmup_frames == 2 + 11
    first = _disparity(processor.process(_pair(processor, SECOND)))
    backend.disparity = 12.1
    second = _disparity(processor.process(_pair(processor, SECOND + SECOND // 10)))
    assert first[5, 50] == 12.0 and second[5, 50] == pytest.approx(0.4 * 12.1 + 0.6 * 12.0)
    backend.disparity = 12.2
    third = _disparity(processor.process(_pair(processor, SECOND + 2 * SECOND // 10, fx=scene.FX * 1.01)))
    assert third[5, 50] == pytest.approx(12.2)                           # new calibration: not averaged
    assert processor._temporal.reset_reason == "new calibration"


def test_uncertainty_output_follows_depth_and_the_model():
    config = build_config(BASE)
    processor = DepthProcessor(config)
    out = processor.process(_pair(processor, SECOND), OutputSelection(uncertainty=True))
    depth, sigma = image_to_array(out.depth), image_to_array(out.uncertainty)
    assert out.uncertainty.encoding == "32FC1" and out.uncertainty.header == out.depth.header
    assert np.array_equal(np.isnan(sigma), np.isnan(depth)) and np.isfinite(depth).mean() > 0.5
    valid = np.isfinite(depth)
    floor = depth[valid] ** 2 * SGBM_MODEL.floor_px / (scene.FX * scene.BASELINE)
    assert (sigma[valid] >= floor * (1 - 1e-5)).all()
    # The scene is exact: most pixels agree left-right and sit at the floor.
    assert np.median(sigma[valid] / floor) == pytest.approx(1.0, abs=0.05)


def test_filters_are_live_parameters():
    config = build_config(BASE)
    processor = DepthProcessor(config, HoleBackend())
    assert np.isnan(_disparity(processor.process(_pair(processor, SECOND)))[:, GAP]).all()
    processor.reconfigure(live_update(config, {"fill_holes_max_px": 16, "temporal_alpha": 0.5,
                                               "temporal_delta": 1.0, "temporal_hold_frames": 1}))
    assert np.isfinite(_disparity(processor.process(_pair(processor, 2 * SECOND)))[:, GAP]).all()
    assert processor.warmup_frames > 1
    for name, value in (("temporal_alpha", 1.5), ("fill_holes_max_px", -1), ("temporal_delta", 2)):
        with pytest.raises(ParameterError, match=name):
            live_update(config, {name: value})


@pytest.mark.timeout(120)
def test_bag_process_writes_uncertainty_and_confidence(tmp_path, capsys):
    from ccnext_core.bags.io import read_images
    from ccnext_ros.bag.cli import main

    out, bag = tmp_path / "out", str(REPO / "bags" / "synthetic_stereo_compressed")
    params = str(REPO / "bags" / "synthetic_stereo.params.yaml")
    assert main(["process", bag, "-o", str(out), "--params-file", params, "--outputs",
                 "depth,uncertainty,confidence", "--param", "fill_holes_max_px=64", "--quiet"]) == 0
    assert "/stereo/depth/uncertainty" in capsys.readouterr().out
    depth, sigma = read_images(out, "/stereo/depth"), read_images(out, "/stereo/depth/uncertainty")
    confidence = read_images(out, "/stereo/confidence")
    assert sorted(depth) == sorted(sigma) == sorted(confidence) and len(depth) == 6
    for stamp in depth:
        assert np.array_equal(np.isnan(sigma[stamp]), np.isnan(depth[stamp]))
    assert main(["process", bag, "-o", str(tmp_path / "x"), "--outputs", "depth,colour"]) == 2
