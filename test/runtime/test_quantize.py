"""Int8 static quantization (quantize.py): calibration pairs from a bag, the quantized export against
the fp32 one, and the ``ccnext-export --int8`` command line."""

from pathlib import Path

import numpy as np
import pytest
import torch

from ccnext_core.evaluation.bench import randomise_parameters
from ccnext_core.model.network import CCNeXt
from ccnext_core.runtime import export, quantize

BAGS = Path(__file__).resolve().parents[2] / "bags"
BAG = BAGS / "synthetic_stereo"
W, H = 128, 64


def test_network_input_is_the_backend_tensor():
    rgb = np.random.default_rng(0).integers(0, 256, size=(40, 70, 3), dtype=np.uint8)
    x = quantize.network_input(rgb, W, H)
    assert x.shape == (1, 3, H, W) and x.dtype == np.float32
    assert 0.0 <= x.min() and x.max() <= 1.0
    same = quantize.network_input(np.full((H, W, 3), 255, np.uint8), W, H)
    assert np.all(same == 1.0)


def test_calibration_pairs_are_spread_over_the_bag():
    feeds = quantize.calibration_inputs(BAG, W, H, count=3)
    assert len(feeds) == 3
    for feed in feeds:
        assert set(feed) == {"left", "right"} and feed["left"].shape == (1, 3, H, W)
    assert not np.array_equal(feeds[0]["left"], feeds[-1]["left"])  # first and last pairs differ
    assert len(quantize.calibration_inputs(BAG, W, H, count=10_000)) < 10_000  # all there are


def test_calibration_pairs_per_camera_stamps_by_nearest_stamp():
    # the KITTI-layout sample stamps each camera on its own: no equal stamps, pairs within 20 ms
    feeds = quantize.calibration_inputs(BAGS / "synthetic_kitti_bare.mcap", W, H, count=4)
    assert len(feeds) == 4 and feeds[0]["right"].shape == (1, 3, H, W)


def test_calibration_errors_are_clear(tmp_path):
    with pytest.raises(quantize.QuantizationError, match="calibration pairs must be positive"):
        quantize.calibration_inputs(BAG, W, H, count=0)
    with pytest.raises(quantize.QuantizationError, match="calibration bag"):
        quantize.calibration_inputs(tmp_path / "missing.mcap", W, H)
    with pytest.raises(quantize.QuantizationError, match="no calibration pairs"):
        quantize.quantize_onnx(tmp_path / "a.onnx", tmp_path / "b.onnx", [])


def test_cli_int8_needs_a_calibration_bag(capsys):
    code = export.main(["onnx", "--weights", "unused.pt", "--int8", "-o", "x.onnx"])
    assert code == 2
    assert capsys.readouterr().err.strip() == "error: --int8 and --calibration BAG go together"


@pytest.mark.slow
def test_int8_export_runs_close_to_fp32(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    torch.manual_seed(0)
    model = randomise_parameters(CCNeXt(), seed=3).eval()
    fp32 = export.export_onnx(model, W, H, tmp_path / "fp32.onnx")
    feeds = quantize.calibration_inputs(BAG, W, H, count=2)
    int8 = quantize.quantize_onnx(fp32, tmp_path / "int8.onnx", feeds)
    meta = export.read_metadata(int8)
    assert meta["quantization"].startswith("int8 QDQ")
    assert meta["weights_sha256"] == export.weights_digest(model)
    assert int8.stat().st_size < fp32.stat().st_size / 2
    sessions = {k: ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
                for k, p in (("fp32", fp32), ("int8", int8))}
    ops = {node.op_type for node in onnx.load(str(int8)).graph.node}
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    feed = quantize.calibration_inputs(BAG, W, H, count=1)[0]
    out = {k: s.run(None, feed)[0] for k, s in sessions.items()}
    diff = np.abs(out["int8"] - out["fp32"])
    assert out["int8"].shape == (1, 1, H, W)
    assert diff.mean() < 5e-3 and diff.max() < 5e-2, (diff.mean(), diff.max())


@pytest.mark.slow
def test_the_onnx_export_says_nothing_about_itself(tmp_path, capfd):
    """make bench's tables were buried in torch.onnx's warnings (a model exported in training mode,
    torchvision ops skipped, pytree deprecations): issue 26. The export is quiet now."""
    import warnings

    pytest.importorskip("onnx")
    pytest.importorskip("onnxscript")
    model = randomise_parameters(CCNeXt(), seed=3).eval()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        export.export_onnx(model, W, H, tmp_path / "quiet.onnx")
    assert not caught, [str(w.message)[:200] for w in caught]
    err = capfd.readouterr().err
    assert "training mode" not in err and "torchvision" not in err, err[-2000:]
