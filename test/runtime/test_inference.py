"""CCNeXtBackend and make_backend with a randomly initialised network.

The checkpoint is written by the test from an untrained network: these tests check shapes,
finiteness, the sigmoid convention's range and the width-ratio scaling, never accuracy.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ccnext_core.model.checkpoint import load_model  # noqa: E402
from ccnext_core.runtime.backend import BackendConfig, BackendError, CCNeXtBackend, make_backend  # noqa: E402
from ccnext_core.stereo.geometry import resize_disparity  # noqa: E402
from ccnext_core.stereo.sgbm import SgbmMatcher  # noqa: E402

NET_W, NET_H = 128, 64


@pytest.fixture(scope="module")
def backend(random_checkpoint):
    torch.set_num_threads(1)
    return CCNeXtBackend(load_model(random_checkpoint), NET_W, NET_H, device="cpu", precision="fp32")


def _texture(height, width, seed=1):
    return np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def test_output_shape_range_at_image_resolution(backend):
    left = _texture(72, 150)
    right = np.roll(left, -4, axis=1)
    disparity = backend.compute(left, right)
    assert disparity.shape == (72, 150) and disparity.dtype == np.float32
    assert np.isfinite(disparity).all() and (disparity > 0).all()
    low, high = backend.model.convention.disparity_range(NET_W)
    ratio = 150 / NET_W
    assert disparity.min() >= low * ratio * (1 - 1e-4) and disparity.max() <= high * ratio * (1 + 1e-4)


def test_disparity_scales_with_the_width_ratio_only(backend):
    left, right = _texture(NET_H, NET_W, 2), _texture(NET_H, NET_W, 3)
    at_network_size = backend.compute(left, right)
    # Pixel-repeated images shrink back (INTER_AREA) to exactly the network input above.
    wide = backend.compute(np.repeat(left, 2, axis=1), np.repeat(right, 2, axis=1))
    tall = backend.compute(np.repeat(left, 2, axis=0), np.repeat(right, 2, axis=0))
    assert wide.shape == (NET_H, 2 * NET_W) and tall.shape == (2 * NET_H, NET_W)
    np.testing.assert_allclose(wide, resize_disparity(at_network_size, 2 * NET_W, NET_H), rtol=1e-5)
    assert wide.mean() == pytest.approx(2 * at_network_size.mean(), rel=0.02)
    assert tall.mean() == pytest.approx(at_network_size.mean(), rel=0.02)  # rows need no factor


@pytest.mark.requires_bf16
def test_bf16_autocast_on_cpu(random_checkpoint):
    model = load_model(random_checkpoint)
    left, right = _texture(NET_H, NET_W, 4), _texture(NET_H, NET_W, 5)
    fp32 = CCNeXtBackend(model, NET_W, NET_H, "cpu", "fp32").compute(left, right)
    bf16 = CCNeXtBackend(model, NET_W, NET_H, "cpu", "bf16").compute(left, right)
    assert np.isfinite(bf16).all() and (bf16 > 0).all()
    assert np.median(np.abs(bf16 - fp32) / fp32) < 0.05


def test_bad_settings_are_refused(random_checkpoint):
    model = load_model(random_checkpoint)
    with pytest.raises(BackendError, match="multiple of 32"):
        CCNeXtBackend(model, 100, 64, "cpu")
    with pytest.raises(BackendError, match="fp16"):
        CCNeXtBackend(model, NET_W, NET_H, "cpu", "fp16")
    with pytest.raises(BackendError, match="precision"):
        CCNeXtBackend(model, NET_W, NET_H, "cpu", "int8")


def test_mismatched_pair_is_refused(backend):
    from ccnext_core.errors import ModelInputError

    with pytest.raises(ModelInputError, match="differ in size"):
        backend.compute(_texture(64, 128), _texture(64, 96))


def test_make_backend(random_checkpoint):
    assert isinstance(make_backend(BackendConfig(name="sgbm")), SgbmMatcher)
    ccnext = make_backend(BackendConfig(name="ccnext", weights=str(random_checkpoint), device="cpu",
                                        input_width=NET_W, input_height=NET_H))
    assert isinstance(ccnext, CCNeXtBackend) and ccnext.name == "ccnext"
    assert (ccnext.input_width, ccnext.input_height, ccnext.device) == (NET_W, NET_H, "cpu")
    with pytest.raises(BackendError, match="needs weights"):
        make_backend(BackendConfig(name="ccnext"))
    with pytest.raises(BackendError, match="backend must be"):
        make_backend(BackendConfig(name="magic"))


@pytest.mark.requires_bf16
def test_bf16_on_cpu_runs_the_fused_copy_close_to_fp32(random_checkpoint, backend):
    fast = CCNeXtBackend(load_model(random_checkpoint), NET_W, NET_H, device="cpu", precision="bf16")
    assert fast.model is not backend.model
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.model.modules())  # folded
    left = _texture(NET_H, NET_W, 4)
    right = np.roll(left, -3, axis=1)
    reference, result = backend.compute(left, right), fast.compute(left, right)
    assert np.isfinite(result).all() and (result > 0).all()
    # Compared as inverse depth in training units (a * sigma + b): bf16 keeps sigma within ~1e-2.
    convention = backend.model.convention
    scale = convention.virtual_baseline * convention.fx_normalised * NET_W
    span = 1 / convention.min_depth - 1 / convention.max_depth
    assert np.abs(result - reference).max() / (scale * span) < 2e-2


def test_auto_precision_follows_the_cpu(random_checkpoint, backend, monkeypatch):
    from ccnext_core.model import fastpath
    from ccnext_core.runtime.hardware import NATIVE_BF16_ENV

    left = _texture(NET_H, NET_W, 6)
    right = np.roll(left, -2, axis=1)
    monkeypatch.setenv(NATIVE_BF16_ENV, "0")  # simulate a CPU without native bf16
    auto = CCNeXtBackend(load_model(random_checkpoint), NET_W, NET_H, device="cpu", precision="auto")
    assert (auto.precision, auto.choice.fused) == ("fp32", True)
    assert "fp32 fused fast path" in auto.describe() and "CPU " in auto.describe()
    assert np.abs(auto.compute(left, right) - backend.compute(left, right)).max() < 1e-3  # px
    monkeypatch.setenv(NATIVE_BF16_ENV, "1")
    monkeypatch.setattr(fastpath, "probe_onednn_bf16", lambda: True)  # and one that runs bf16 (not run here)
    native = CCNeXtBackend(load_model(random_checkpoint), NET_W, NET_H, device="cpu", precision="auto")
    assert (native.precision, native.choice.fused) == ("bf16", True)
    assert next(native.model.decoder.parameters()).dtype == torch.bfloat16
    monkeypatch.setenv(NATIVE_BF16_ENV, "perhaps")
    with pytest.raises(BackendError, match=NATIVE_BF16_ENV):
        CCNeXtBackend(load_model(random_checkpoint), NET_W, NET_H, device="cpu", precision="auto")


def test_sgbm_with_a_thread_count_never_imports_torch():
    """An sgbm worker of `ccnext-bag process --jobs` sets num_threads: that must not cost a torch import."""
    import subprocess
    import sys

    code = ("import sys, cv2\n"
            "from ccnext_core.runtime.backend import BackendConfig, make_backend\n"
            "make_backend(BackendConfig(name='sgbm', num_threads=1))\n"
            "print('torch' in sys.modules, cv2.getNumThreads())\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["False", "1"]
