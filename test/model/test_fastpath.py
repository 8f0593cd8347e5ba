"""Fused fast-path modules (fastpath.py) against the modules they are built from, in fp32.

Every fold (LayerNorm affine, layer scale, BatchNorm, split concatenations, skip block collapse) and
every fused oneDNN primitive must give the unfused module's result; the plain-op fallback too.
"""

import pytest
import torch
from test_network import _pair, _randomise

from ccnext_core.model import fastpath
from ccnext_core.model.attention import CrossAttention
from ccnext_core.model.convnext import BottleneckStem, ConvNeXtBlock, Downsample
from ccnext_core.model.decoder import DECODER_CHANNELS, ENCODER_CHANNELS, ICEPDecoder
from ccnext_core.model.network import CCNeXt, fast_inference_copy

F32 = torch.float32


@pytest.fixture(params=[True, False], ids=["onednn", "plain_ops"])
def onednn(request, monkeypatch):
    if request.param and not torch.backends.mkldnn.is_available():
        pytest.skip("oneDNN not built in")
    monkeypatch.setattr(fastpath, "ONEDNN_ENABLED", request.param)
    return request.param


def _close(a, b, tol=2e-5):
    scale = max(1.0, b.abs().max().item())
    assert (a.float() - b.float()).abs().max().item() <= tol * scale


def _features(batch, height, width, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, c, height >> i, width >> i, generator=gen)
            for i, c in enumerate(ENCODER_CHANNELS)]


@torch.no_grad()
def test_conv_pointwise_matches_separate_ops(onednn):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 8, 6, 10, generator=gen).to(memory_format=torch.channels_last)
    w, b = torch.randn(16, 8, 3, 3, generator=gen), torch.randn(16, generator=gen)
    other = torch.randn(2, 16, 6, 10, generator=gen).to(memory_format=torch.channels_last)
    conv = torch.nn.functional.conv2d(x, w, b, padding=1)
    _close(fastpath.conv_pointwise(x, w, b, padding=1, unary="gelu"), torch.nn.functional.gelu(conv))
    _close(fastpath.conv_pointwise(x, w, b, padding=1, unary="relu", other=other), torch.relu(conv + other))
    _close(fastpath.conv_pointwise(x, w, None, padding=1, unary="sigmoid"),
           torch.sigmoid(conv - b[:, None, None]))


@torch.no_grad()
def test_fused_backbone_parts_equal_originals(onednn):
    block, down, stem = (_randomise(m).eval()
                         for m in (ConvNeXtBlock(16), Downsample(16, 32), BottleneckStem(16)))
    x = torch.randn(2, 16, 8, 12)
    _close(fastpath.FusedConvNeXtBlock(block, F32)(x), block(x))
    _close(fastpath.FusedDownsample(down, F32)(x), down(x))
    image = torch.randn(2, 3, 16, 24)
    for got, want in zip(fastpath.FusedStem(stem, F32)(image), stem(image), strict=True):
        _close(got, want)


@torch.no_grad()
def test_fused_attention_folds_batch_norms(onednn):
    attention = _randomise(CrossAttention(8, banded=False)).eval()
    x = torch.randn(4, 8, 3, 20)
    _close(fastpath.FusedCrossAttention(attention).forward_stacked(x, 4), attention.forward_stacked(x, 4))


@torch.no_grad()
def test_fused_attention_on_onednn_equals_the_faithful_one_across_tiles(monkeypatch):
    """The oneDNN form (one QKV conv, views met through channel slices, output conv with the residual
    fused) against the faithful module, rows wider than a tile so that every tile and edge is crossed."""
    attention = _randomise(CrossAttention(16, banded=False)).eval()
    fused = fastpath.FusedCrossAttention(attention)
    x = torch.randn(4, 16, 3, 150).contiguous(memory_format=torch.channels_last)
    called = []
    original = fused._onednn_stacked
    monkeypatch.setattr(fused, "_onednn_stacked", lambda *a: called.append(1) or original(*a))
    got = fused.forward_stacked(x, 20)
    assert called == ([1] if torch.backends.mkldnn.is_available() else [])
    _close(got, attention.forward_stacked(x, 20))
    assert got.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("branches", [1, 2])
@torch.no_grad()
def test_fused_decoder_equals_original(onednn, branches):
    decoder = _randomise(ICEPDecoder(branches)).eval()
    left, right = _features(1, 64, 64, seed=1), _features(1, 64, 64, seed=2)
    got, want = fastpath.FusedDecoder(decoder, F32)(left, right), decoder(left, right)
    assert len(got) == branches
    for g, w in zip(got, want, strict=True):
        assert sorted(g) == sorted(w)
        for s in w:
            _close(g[s], w[s])


@torch.no_grad()
def test_skip_block_collapses_to_one_conv():
    decoder = _randomise(ICEPDecoder()).eval()
    skip = decoder.skips["3"]
    x = torch.randn(1, DECODER_CHANNELS[3], 5, 7)
    fused = fastpath.FusedSkip(skip, F32)
    assert fused.weight.shape == (DECODER_CHANNELS[3], DECODER_CHANNELS[3], 1, 1)
    _close(fused(x), skip(x))


@torch.no_grad()
def test_fast_copy_fp32_equals_faithful_and_is_frozen(onednn):
    faithful = _randomise(CCNeXt()).eval()
    fast = fast_inference_copy(faithful, F32)
    assert not any(p.requires_grad for p in fast.parameters())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())  # all folded
    pair = _pair(batch=1)
    got, want = fast(*pair), faithful(*pair)
    assert max((got[s] - want[s]).abs().max().item() for s in range(4)) <= 1e-5


@torch.no_grad()
def test_packed_weights_follow_the_input_shape():
    faithful = _randomise(CCNeXt()).eval()
    fast = fast_inference_copy(faithful, F32)
    for batch, height, width in ((1, 64, 64), (2, 64, 96), (1, 64, 64)):
        pair = _pair(batch=batch, height=height, width=width)
        got, want = fast(*pair), faithful(*pair)
        assert max((got[s] - want[s]).abs().max().item() for s in range(4)) <= 1e-5


def test_fast_copy_built_inside_inference_mode():
    faithful = _randomise(CCNeXt()).eval()
    pair = _pair(batch=1)
    with torch.inference_mode():
        fast = fast_inference_copy(faithful, F32)
        got, want = fast(*pair), faithful(*pair)
    assert max((got[s] - want[s]).abs().max().item() for s in range(4)) <= 1e-5


@torch.no_grad()
def test_polyphase_conv_equals_upsample_then_conv():
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(1, 5, 6, 7, generator=gen)
    weight, bias = torch.randn(3, 5, 3, 3, generator=gen), torch.randn(3, generator=gen)
    up = torch.nn.functional.interpolate(x, scale_factor=2.0, mode="nearest")
    want = torch.nn.functional.conv2d(fastpath._reflect(up), weight, bias)
    poly_w, poly_b = fastpath._polyphase(weight, bias)
    padded = torch.nn.functional.pad(x, (1, 1, 1, 1), mode="replicate")
    got = torch.nn.functional.pixel_shuffle(torch.nn.functional.conv2d(padded, poly_w, poly_b), 2)
    _close(got, want)


@torch.no_grad()
def test_row_chunked_stem_equals_whole_map(monkeypatch):
    if not torch.backends.mkldnn.is_available():
        pytest.skip("oneDNN not built in")
    stem = _randomise(BottleneckStem(16)).eval()
    fused = fastpath.FusedStem(stem, F32)
    image = torch.randn(2, 3, 32, 48)
    # 24x16 map, 64 hidden channels: one row's hidden map is 24 px * 64 * 4 B, so bands of 1 row, 32 bands
    monkeypatch.setattr(fastpath, "CHUNK_HIDDEN_BYTES", 24 * 64 * 4)
    y = fastpath.conv_pointwise(image, fused.conv_weight, fused.conv_bias, padding=3, stride=2)
    assert len(fastpath._row_chunks(y, fused.expand_weight)) == 32
    for got, want in zip(fused(image), stem(image), strict=True):
        _close(got, want)


@torch.no_grad()
@pytest.mark.parametrize("band_rows, bands", [(1, 22), (3, 8), (5, 6)])
def test_row_chunked_convnext_block_equals_the_reference(monkeypatch, band_rows, bands):
    if not torch.backends.mkldnn.is_available():
        pytest.skip("oneDNN not built in")
    block = _randomise(ConvNeXtBlock(16)).eval()
    fused = fastpath.FusedConvNeXtBlock(block, F32)
    x = torch.randn(2, 16, 11, 13).contiguous(memory_format=torch.channels_last)   # rows not a multiple
    monkeypatch.setattr(fastpath, "CHUNK_HIDDEN_BYTES", band_rows * 13 * 64 * 4)
    y = fastpath.conv_pointwise(x, fused.dw_weight, fused.dw_bias, padding=3, groups=16)
    assert len(fastpath._row_chunks(y, fused.fc1_weight)) == bands
    before = x.clone()
    _close(fused(x), block(x))
    assert torch.equal(x, before)   # the residual is added to a copy, never to the caller's tensor
    monkeypatch.setattr(fastpath, "CHUNK_HIDDEN_BYTES", 6 * 13 * 64 * 4)   # < 2 bands per image: whole map
    assert fastpath._row_chunks(y, fused.fc1_weight) is None


@pytest.mark.parametrize("mode", ["reflect", "replicate"])
@pytest.mark.parametrize("shape", [(1, 4, 5, 7), (2, 3, 2, 2), (1, 16, 9, 1)])
@pytest.mark.parametrize("channels_last", [True, False])
def test_elu_padded_equals_elu_then_pad(mode, shape, channels_last):
    y = torch.randn(*shape, generator=torch.Generator().manual_seed(4))
    if channels_last:
        y = y.contiguous(memory_format=torch.channels_last)
    pad = (1, 1, 1, 1)
    if mode == "reflect" and min(shape[2:]) < 2:
        with pytest.raises(RuntimeError):
            torch.nn.functional.pad(y, pad, mode=mode)
        with pytest.raises(RuntimeError):
            fastpath._elu_padded(y, mode)
        return
    got = fastpath._elu_padded(y, mode)
    assert got.is_contiguous(memory_format=torch.channels_last)
    want = torch.nn.functional.pad(torch.nn.functional.elu(y), pad, mode=mode)
    # ELU's vector and scalar tails round expm1 apart by an ulp when the output is strided
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
