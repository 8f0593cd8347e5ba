"""Exported runtimes (ONNX Runtime, OpenVINO) against the faithful network, the export cache and
``runtime: auto``. Random weights, 128x64; skipped where the packages are not installed."""

import json

import numpy as np
import pytest
import torch

from ccnext_core.evaluation.bench import randomise_parameters
from ccnext_core.model.network import CCNeXt
from ccnext_core.runtime import export
from ccnext_core.runtime import exported as runtime
from ccnext_core.runtime.backend import BackendError, CCNeXtBackend

pytest.importorskip("onnx")
pytest.importorskip("onnxscript")
pytestmark = pytest.mark.slow  # one ONNX export takes ~10-30 s on 2 cores

W, H = 128, 64


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("ccnext_cache")


@pytest.fixture(scope="module")
def faithful():
    torch.manual_seed(0)
    return randomise_parameters(CCNeXt(), seed=3).eval()


@pytest.fixture(scope="module")
def exported(faithful, cache):
    return export.cached_onnx(faithful, W, H, cache)


def _pair(seed=0):
    gen = torch.Generator().manual_seed(seed)
    return tuple(torch.rand(1, 3, H, W, generator=gen) for _ in range(2))


def test_export_stores_the_convention_and_size(faithful, exported):
    meta = export.read_metadata(exported)
    assert json.loads(meta["convention"]) == {"min_depth": 0.1, "max_depth": 100.0, "virtual_baseline": 0.1,
                                              "fx_normalised": 0.58}
    assert meta["input_size"] == f"{W}x{H}" and meta["weights_sha256"] == export.weights_digest(faithful)
    assert json.loads(meta["config"])["banded_attention"] is True


@pytest.mark.parametrize("name", runtime.EXPORTED)
def test_runtime_equals_the_faithful_network(name, faithful, cache, exported):
    if not runtime.installed(name):
        pytest.skip(f"{name} not installed")
    runner = runtime.build_exported(name, faithful, W, H, directory=cache)
    for seed in (0, 1):
        left, right = _pair(seed)
        with torch.inference_mode():
            want = faithful(left, right)[0]
        got = runner(left, right)[0]
        assert got.shape == want.shape == (1, 1, H, W)
        assert (got - want).abs().max().item() <= 1e-4
    with pytest.raises(Exception, match="runs the export at"):
        runner(*(torch.rand(1, 3, H, 2 * W) for _ in range(2)))


def test_cache_reuses_and_invalidates_on_changed_weights(faithful, cache, exported, monkeypatch):
    calls = []

    def fake_export(model, width, height, path):  # records instead of a second 10-30 s export
        calls.append(path)
        path.write_bytes(b"stand-in")
        return path

    monkeypatch.setattr(export, "export_onnx", fake_export)
    assert export.cached_onnx(faithful, W, H, cache) == exported and calls == []  # same weights: reused
    changed = CCNeXt().eval()
    changed.load_state_dict(faithful.state_dict())
    with torch.no_grad():
        changed.decoder.branches[0].heads[0].conv.bias.add_(0.5)
    assert export.weights_digest(changed) != export.weights_digest(faithful)
    path = export.cached_onnx(changed, W, H, cache)
    assert path != exported and calls == [path]
    assert export.cached_onnx(changed, W, H, cache) == path and calls == [path]
    assert export.cached_onnx(faithful, 2 * W, H, cache) != exported  # another size: another export


def test_backend_runtime_auto_measures_once_then_reads_the_cache(faithful, cache, exported, monkeypatch):
    monkeypatch.setenv("CCNEXT_CACHE_DIR", str(cache))
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    right = np.roll(left, -3, axis=1)
    reference = CCNeXtBackend(faithful, W, H, "cpu", "fp32").compute(left, right)
    # precision fp32: on a CPU with native bf16, precision auto is the bf16 path, which the exported
    # (fp32-only) runtimes never compete with (test_runtime_auto_keeps_torch_for_bf16 below)
    first = CCNeXtBackend(faithful, W, H, "cpu", "fp32", "auto")
    measured = {n for n in first.runtime_timings if n in runtime.RUNTIMES}
    assert "torch" in measured and first.runtime in measured
    assert "runtime " + first.runtime in first.describe()
    assert np.abs(first.compute(left, right) - reference).max() < 1e-2  # px
    choices = json.loads((cache / "runtime-choice.json").read_text())
    assert [v["runtime"] for v in choices.values()] == [first.runtime]
    second = CCNeXtBackend(faithful, W, H, "cpu", "fp32", "auto")
    assert second.runtime == first.runtime and second.runtime_timings == {}  # read, not measured


@pytest.mark.requires_bf16
def test_runtime_auto_keeps_torch_for_bf16(faithful, cache, monkeypatch):
    monkeypatch.setenv("CCNEXT_CACHE_DIR", str(cache))
    backend = CCNeXtBackend(faithful, W, H, "cpu", "bf16", "auto")
    assert backend.runtime == "torch" and backend.runtime_timings == {}


def test_exported_runtime_refuses_low_precision(faithful):
    with pytest.raises(BackendError, match="computes fp32"):
        CCNeXtBackend(faithful, W, H, "cpu", "bf16", "onnxruntime")
    with pytest.raises(BackendError, match="runtime must be"):
        CCNeXtBackend(faithful, W, H, "cpu", "fp32", "tensorflow")


def test_export_cli(tmp_path, faithful, capsys):
    from ccnext_core.model.checkpoint import save_model

    weights = tmp_path / "w.pt"
    save_model(faithful, weights, note="random weights (test)")
    out = str(tmp_path / "m.onnx")
    assert export.main(["onnx", "--weights", str(weights), "--size", "100x64", "-o", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "multiples of 32" in err[0]
    assert export.main(["onnx", "--weights", str(tmp_path / "absent.pt"), "-o", out]) == 2


def test_exported_runtime_takes_precision_auto_as_fp32_on_a_bf16_cpu(faithful, exported, cache, monkeypatch):
    """On a CPU with native bf16, precision auto is bf16 for torch; an exported runtime (fp32 only) asked
    for by name must run, not refuse "use precision fp32 or auto (got auto)" (seen on an AMD EPYC Zen 4)."""
    pytest.importorskip("onnxruntime")
    from ccnext_core.runtime.hardware import NATIVE_BF16_ENV

    monkeypatch.setenv("CCNEXT_CACHE_DIR", str(cache))
    monkeypatch.setenv(NATIVE_BF16_ENV, "1")
    backend = CCNeXtBackend(faithful, W, H, "cpu", "auto", "onnxruntime")
    assert backend.runtime == "onnxruntime" and backend.precision == "fp32"
