"""CCNeXt model tests on small inputs: sizes, parameter counts, gradients, input errors, dual -> single."""

import dataclasses

import pytest
import torch

from ccnext_core.errors import ModelInputError
from ccnext_core.model.config import CCNeXtConfig, GeometricWindow
from ccnext_core.model.network import CCNeXt, fast_inference_copy, to_single_view

H, W = 64, 128


def _count(module):
    return sum(p.numel() for p in module.parameters())


def _pair(batch=2, height=H, width=W, seed=0):
    gen = torch.Generator().manual_seed(seed)
    shape = (batch, 3, height, width)
    return torch.rand(shape, generator=gen), torch.rand(shape, generator=gen)


def _randomise(model, seed=0):
    """Every parameter and BN statistic random, so zero-initialised blocks are not identities."""
    gen = torch.Generator().manual_seed(seed)
    for name, p in model.named_parameters():
        if p.dim() == 1:
            p.data = (1.0 if name.endswith("weight") else 0.0) + 0.2 * torch.randn(p.shape, generator=gen)
        else:
            p.data = torch.randn(p.shape, generator=gen) / p[0].numel() ** 0.5
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.data = 0.1 * torch.randn(m.running_mean.shape, generator=gen)
            m.running_var.data = 0.5 + torch.rand(m.running_var.shape, generator=gen)
    return model


def test_parameter_counts_match_reference():
    single, dual = CCNeXt(), CCNeXt(CCNeXtConfig(decoder="dual"))
    assert _count(single.encoder) == 8_918_848
    assert _count(single.encoder.backbone) == 8_571_200
    assert _count(single.encoder.attention) == 347_648
    assert _count(single.decoder) == 9_271_764
    assert _count(dual.decoder) == 18_368_808
    assert sum(_count(f) for f in single.decoder.branches[0].fusion) == 6_340_608


def test_single_outputs_shapes_and_range():
    model = _randomise(CCNeXt()).eval()
    with torch.no_grad():
        out = model(*_pair())
    assert sorted(out) == [0, 1, 2, 3]
    for s, sigma in out.items():
        assert sigma.shape == (2, 1, H // 2**s, W // 2**s)
        assert torch.isfinite(sigma).all()
        assert ((sigma > 0) & (sigma < 1)).all()


def test_dual_every_parameter_gets_a_gradient():
    model = _randomise(CCNeXt(CCNeXtConfig(decoder="dual"))).train()
    out = model(*_pair())
    assert sorted(out) == ["left", "right"]
    for view in out.values():
        assert sorted(view) == [0, 1, 2, 3]
        assert view[0].shape == (2, 1, H, W)
    loss = sum(sigma.mean() for view in out.values() for sigma in view.values())
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    # The key bias adds the same q.b_k to every score of a query: softmax is invariant to it, so its
    # gradient is zero up to rounding (in the reference too). Every other parameter must be reached.
    key_bias = {f"encoder.attention.{i}.key.bias" for i in range(3)}
    grads = dict(model.named_parameters())
    assert [n for n, p in grads.items() if n not in key_bias and not p.grad.abs().sum() > 0] == []
    largest = max(p.grad.abs().max().item() for p in model.parameters())
    assert all(grads[n].grad.abs().max().item() < 1e-4 * largest for n in key_bias)


def test_fresh_dual_model_trains_with_finite_gradients():
    # At initialisation (zero BN gammas, layer scale 1e-6) every parameter is still reached by autograd.
    model = CCNeXt(CCNeXtConfig(decoder="dual")).train()
    out = model(*_pair(height=64, width=64))
    sum(s.mean() for v in out.values() for s in v.values()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_views_are_not_interchangeable():
    model = _randomise(CCNeXt(CCNeXtConfig(decoder="dual"))).eval()
    with torch.no_grad():
        out = model(*_pair(batch=1, width=64))
    assert not torch.allclose(out["left"][0], out["right"][0])


@pytest.mark.parametrize(("left_shape", "right_shape", "match"), [
    ((1, 3, 64, 100), (1, 3, 64, 100), "multiples of 32"),
    ((1, 3, 50, 128), (1, 3, 50, 128), "multiples of 32"),
    ((1, 3, 32, 128), (1, 3, 32, 128), "at least 64"),
    ((1, 1, 64, 128), (1, 1, 64, 128), r"\(B, 3, H, W\)"),
    ((3, 64, 128), (3, 64, 128), r"\(B, 3, H, W\)"),
    ((1, 3, 64, 128), (1, 3, 64, 96), "differ in shape"),
])
def test_bad_inputs_are_rejected(left_shape, right_shape, match):
    model = CCNeXt().eval()
    with pytest.raises(ModelInputError, match=match):
        model(torch.rand(left_shape), torch.rand(right_shape))


def test_integer_images_are_rejected():
    with pytest.raises(ModelInputError, match="float"):
        CCNeXt()(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_too_narrow_for_window_fraction_is_rejected():
    # 128 px wide: the last attention map is 8 columns, int(8 * 0.1) = 0 keys (the reference gives NaN).
    with pytest.raises(ModelInputError, match="no key"):
        CCNeXt(CCNeXtConfig(window_fraction=0.1)).eval()(*_pair(batch=1))


def test_to_single_view_is_lossless():
    dual = _randomise(CCNeXt(CCNeXtConfig(decoder="dual"))).eval()
    single = to_single_view(dual)
    assert single.config.decoder == "single" and not single.training
    assert _count(single.decoder) == 9_271_764
    pair = _pair(batch=1, width=64)
    with torch.no_grad():
        want, got = dual(*pair)["left"], single(*pair)
    for s in range(4):
        assert torch.equal(want[s], got[s])


@pytest.mark.parametrize("config", [
    CCNeXtConfig(),
    CCNeXtConfig(window_fraction=0.5),
    CCNeXtConfig(geometric_window=GeometricWindow(baseline=0.54, fx_normalised=0.58, min_depth=4.0)),
], ids=["fraction-0.26", "fraction-0.5", "geometric"])
def test_network_banded_equals_dense(config):
    dense = _randomise(CCNeXt(dataclasses.replace(config, banded_attention=False))).eval()
    banded = CCNeXt(dataclasses.replace(config, banded_attention=True, attention_block=8)).eval()
    banded.load_state_dict(dense.state_dict())
    pair = _pair(batch=1)
    with torch.no_grad():
        a, b = dense(*pair), banded(*pair)
    assert max((a[s] - b[s]).abs().max().item() for s in range(4)) <= 1e-5


def test_window_choice_changes_the_output():
    model = _randomise(CCNeXt()).eval()
    pair = _pair(batch=1)
    with torch.no_grad():
        narrow = model(*pair)[0]
        model.set_attention_window(window_fraction=1.0)
        wide = model(*pair)[0]
    assert model.config.window_fraction == 1.0
    assert (narrow - wide).abs().max() > 1e-4


def test_channels_last_input_gives_same_result():
    model = _randomise(CCNeXt()).eval()
    left, right = _pair(batch=1)
    with torch.no_grad():
        a = model(left, right)[0]
        b = model(left.to(memory_format=torch.channels_last), right.to(memory_format=torch.channels_last))[0]
    assert (a - b).abs().max() <= 1e-5


def test_fast_inference_copy_matches_faithful_model():
    faithful = _randomise(CCNeXt(CCNeXtConfig(banded_attention=False))).eval()
    pair = _pair(batch=1)
    with torch.no_grad():
        want = faithful(*pair)
        fp32_model = fast_inference_copy(faithful, torch.float32)
        fp32 = fp32_model(*pair)
    assert fp32_model.config.banded_attention and not fp32_model.training
    assert next(fp32_model.decoder.parameters()).dtype == torch.float32
    assert max((fp32[s] - want[s]).abs().max().item() for s in range(4)) <= 1e-5


@pytest.mark.requires_bf16
def test_fast_inference_copy_in_bf16_is_close_to_faithful():
    faithful = _randomise(CCNeXt(CCNeXtConfig(banded_attention=False))).eval()
    pair = _pair(batch=1)
    with torch.no_grad():
        want = faithful(*pair)
        bf16_model = fast_inference_copy(faithful, torch.bfloat16)
        bf16 = bf16_model(*pair)
    assert bf16_model.config.banded_attention and not bf16_model.training
    assert next(bf16_model.decoder.parameters()).dtype == torch.bfloat16
    assert next(bf16_model.encoder.attention.parameters()).dtype == torch.float32
    assert next(faithful.decoder.parameters()).dtype == torch.float32  # the original is untouched
    assert all(bf16[s].dtype == torch.float32 and torch.isfinite(bf16[s]).all() for s in range(4))
    assert max((bf16[s] - want[s]).abs().max().item() for s in range(4)) <= 5e-2


@pytest.mark.parametrize("runs, dtype", [(True, torch.bfloat16), (False, torch.float32),
                                         (None, torch.bfloat16)])
def test_fast_inference_copy_defaults_to_what_this_cpu_can_run(monkeypatch, runs, dtype):
    from ccnext_core.model import fastpath

    monkeypatch.setattr(fastpath, "probe_onednn_bf16", lambda: runs)  # None: torch without oneDNN
    fast = fast_inference_copy(CCNeXt().eval())  # built only: bf16 kernels run at the first call
    assert next(fast.decoder.parameters()).dtype == dtype
    assert next(fast.encoder.attention.parameters()).dtype == torch.float32
