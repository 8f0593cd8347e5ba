"""Windowed cross-attention: band geometry, banded fast path vs the dense reference form."""

import pytest
import torch
from _reference_ccnext import reference_mask

from ccnext_core.errors import ModelInputError
from ccnext_core.model.attention import CrossAttention, band_mask, banded_attention, dense_band_attention
from ccnext_core.model.config import CCNeXtConfig, GeometricWindow


def _rows(n, w, c, seed):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(n, w, c, generator=gen) for _ in range(3)]


def _randomise_bn(module, seed=0):
    gen = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.weight.data = 1 + 0.3 * torch.randn(m.weight.shape, generator=gen)
            m.bias.data = 0.1 * torch.randn(m.bias.shape, generator=gen)
            m.running_mean.data = 0.1 * torch.randn(m.running_mean.shape, generator=gen)
            m.running_var.data = 0.5 + torch.rand(m.running_var.shape, generator=gen)


@pytest.mark.parametrize("width", [8, 20, 40, 80, 160])
@pytest.mark.parametrize("fraction", [0.26, 0.5, 1.0])
def test_band_mask_matches_reference_loops(width, fraction):
    radius = CCNeXtConfig(window_fraction=fraction).window_radius(width, 16 * width, 4)
    assert torch.equal(band_mask(width, radius, torch.device("cpu")), reference_mask(width, fraction))


def test_reference_band_widths_from_facts():
    # REFERENCE_FACTS 1.1 table at 1280x384: allowed |k - j| <= 82, 40, 19 on widths 320, 160, 80.
    config = CCNeXtConfig()
    assert [config.window_radius(w, 1280, s) for w, s in ((320, 2), (160, 3), (80, 4))] == [82, 40, 19]
    assert int(band_mask(320, 82, torch.device("cpu"))[160].sum()) == 165


@pytest.mark.parametrize(("width", "radius", "tile"), [
    (40, 9, 32), (37, 3, 8), (16, 15, 4), (16, 0, 4), (8, 100, 32), (64, 16, 64), (33, 5, 1),
])
def test_banded_equals_dense_rows(width, radius, tile):
    q, k, v = _rows(6, width, 8, seed=width + radius)
    dense = dense_band_attention(q, k, v, radius)
    banded = banded_attention(q, k, v, radius, tile)
    assert banded.shape == dense.shape
    assert (banded - dense).abs().max() <= 1e-5
    # Border columns: the first and last queries see only max_w keys; check them separately.
    assert (banded[:, [0, -1]] - dense[:, [0, -1]]).abs().max() <= 1e-5


def test_banded_equals_dense_on_reference_sized_rows():
    # ca_1 at 1280x384: rows 320 wide, |k - j| <= 82; strided inputs (channel slices of a fused QKV).
    gen = torch.Generator().manual_seed(3)
    qkv = torch.randn(12, 320, 24, generator=gen)
    q, k, v = qkv.split(8, dim=-1)
    assert (banded_attention(q, k, v, 82, 32) - dense_band_attention(q, k, v, 82)).abs().max() <= 1e-5


def test_attention_ignores_keys_outside_band():
    q, k, v = _rows(2, 30, 4, seed=1)
    radius = 4
    base = banded_attention(q, k, v, radius)
    k2, v2 = k.clone(), v.clone()
    k2[:, radius + 1] += 5.0
    v2[:, radius + 1] += 5.0
    changed = banded_attention(q, k2, v2, radius)
    assert torch.equal(base[:, 0], changed[:, 0])  # column radius+1 is outside query 0's band
    assert not torch.allclose(base[:, 1], changed[:, 1])  # ... and inside query 1's


def test_negative_radius_is_rejected():
    q, k, v = _rows(1, 8, 2, seed=0)
    with pytest.raises(ModelInputError, match="no key"):
        banded_attention(q, k, v, -1)
    with pytest.raises(ModelInputError, match="no key"):
        dense_band_attention(q, k, v, -1)


def _module_pair(channels, tile=8):
    dense = CrossAttention(channels, banded=False)
    torch.manual_seed(0)
    for p in dense.parameters():
        p.data = torch.randn_like(p) * 0.3
    _randomise_bn(dense)
    banded = CrossAttention(channels, banded=True, tile=tile)
    banded.load_state_dict(dense.state_dict())
    return dense, banded


@pytest.mark.parametrize("training", [False, True])
def test_cross_attention_banded_equals_dense(training):
    dense, banded = _module_pair(16)
    dense.train(training)
    banded.train(training)
    gen = torch.Generator().manual_seed(5)
    x1, x2 = torch.randn(2, 16, 4, 24, generator=gen), torch.randn(2, 16, 4, 24, generator=gen)
    z_dense = dense(x1, x2, 6)
    z_banded = banded(x1, x2, 6)
    for a, b in zip(z_dense, z_banded, strict=True):
        # fp32 sums in another order: relative to the values' size (1.0014e-05 absolute was seen once
        # when the suite ran in another order, with the same inputs)
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    # The module really mixes the views (not an identity after randomising its BatchNorms).
    assert (z_dense[0] - x1).abs().max() > 1e-2


def test_cross_attention_is_identity_at_init():
    module = CrossAttention(8).eval()
    x1, x2 = torch.randn(1, 8, 2, 16), torch.randn(1, 8, 2, 16)
    z1, z2 = module(x1, x2, 3)
    assert torch.equal(z1, x1) and torch.equal(z2, x2)


def test_geometric_window_radius():
    window = GeometricWindow(baseline=0.54, fx_normalised=0.58, min_depth=2.0)
    config = CCNeXtConfig(geometric_window=window)
    # Eq. 1 at input width 1280: B fx / D_min = 0.54 * 742.4 / 2 = 200.45 px, / 2^s per scale.
    assert config.window_radius(320, 1280, 2) == 51
    assert config.window_radius(160, 1280, 3) == 26
    assert config.window_radius(80, 1280, 4) == 13
    near = CCNeXtConfig(geometric_window=GeometricWindow(0.54, 0.58, 0.1))
    assert near.window_radius(80, 1280, 4) == 79  # clipped to the full row
    assert CCNeXtConfig.from_dict(config.to_dict()) == config


def test_geometric_window_banded_equals_dense():
    config = CCNeXtConfig(geometric_window=GeometricWindow(0.54, 0.58, 3.0))
    radius = config.window_radius(32, 128, 2)
    assert 0 < radius < 31
    q, k, v = _rows(3, 32, 8, seed=9)
    assert (banded_attention(q, k, v, radius, 8) - dense_band_attention(q, k, v, radius)).abs().max() <= 1e-5


def test_invalid_window_configs():
    with pytest.raises(ValueError):
        CCNeXtConfig(window_fraction=0.0)
    with pytest.raises(ValueError):
        GeometricWindow(baseline=0.5, fx_normalised=0.58, min_depth=0.0)


def test_attention_runs_in_fp32_under_bf16_autocast():
    _, banded = _module_pair(16)
    banded.eval()
    x1, x2 = torch.randn(1, 16, 2, 24).bfloat16(), torch.randn(1, 16, 2, 24).bfloat16()
    want = banded(x1.float(), x2.float(), 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = banded(x1, x2, 6)
    # The same fp32 computation, only its result rounded to the caller's bf16.
    for a, b in zip(got, want, strict=True):
        assert a.dtype == torch.bfloat16
        assert torch.equal(a, b.bfloat16())
