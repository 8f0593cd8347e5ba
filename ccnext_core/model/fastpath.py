"""Eval-only fused modules of the fast CPU path (built by ``network.fast_inference_copy``).

Each module here is made from a trained module of convnext.py / attention.py / decoder.py and computes
the same function in eval mode, with the algebra folded ahead of time and the elementwise work fused
into the convolutions:

* ConvNeXt block: LayerNorm's affine folded into fc1, GELU fused into fc1, layer scale ``gamma``
  folded into fc2 and the residual add fused into fc2 (one oneDNN primitive each);
* stem: LayerNorm affine folded into the 1x1 expansion, GELU fused into it; downsample: LayerNorm
  affine folded into the 2x2 conv (no padding, so the fold is exact);
* cross-attention: V and W BatchNorms folded once (not per call), banded kernel (attention.py);
* decoder: fusion conv(cat[l, r]) split as conv_l(l) + conv_r(r) with the add and ReLU fused (no
  concatenation), upconv(cat[x, F]) split likewise, each intra-skip block (two 1x1 convs and two
  BatchNorms, no nonlinearity between) folded into one 1x1 conv with the residual add fused, and
  the heads' sigmoid fused.

Folding is done in fp32, then weights are cast to the fast path's dtype, except where bf16 measurably
cost accuracy (``ccnext-bench model``, sigma against the faithful path): the stem's 3-channel input
conv, the backbone's residual stream, the attention and the sigmoid heads stay fp32. Convolution
weights are packed into oneDNN's layout once per input shape. The modules are frozen
(``requires_grad`` False) and ignore ``train()``: they always compute eval-mode BatchNorm. Where
oneDNN is not available the same folded weights run through plain ``torch.nn.functional`` ops.
"""

from __future__ import annotations

import weakref

import torch
import torch.nn.functional as F
from torch import nn

from ccnext_core.errors import ModelInputError

from .attention import CrossAttention, banded_attention, fused_stacked_attention
from .convnext import BottleneckStem, ConvNeXtBlock, Downsample
from .decoder import DECODER_CHANNELS, SCALES, SKIP_LEVELS, DecoderBranch, ICEPDecoder, SkipBlock


def probe_onednn_bf16() -> bool | None:
    """torch's own answer to "can oneDNN run bf16 kernels on this CPU" (it reads CPUID, so an emulated
    CPU answers for itself); None where this torch has no oneDNN or no such probe."""
    if not torch.backends.mkldnn.is_available():
        return None
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(probe()) if callable(probe) else None


def fused_dtype_that_runs() -> torch.dtype:
    """bf16 where this torch can run the fused bf16 path on this CPU, else fp32 (oneDNN's bf16 kernels
    are what the fused path needs; without oneDNN it runs plain ops, which run bf16 anywhere).
    Whether bf16 is also fast is ``runtime.hardware.choose_precision``'s question, not this one."""
    return torch.float32 if probe_onednn_bf16() is False else torch.bfloat16


ONEDNN_ENABLED = True  # tests switch it off to check the plain-op fallback against the fused kernels


def _onednn_ready(x: torch.Tensor) -> bool:
    return (ONEDNN_ENABLED and x.device.type == "cpu" and torch.backends.mkldnn.is_available()
            and not torch.is_grad_enabled())


# Weights reordered into oneDNN's blocked layout, per (weight, input shape): without it every call
# re-packs its weight (up to 5x the conv itself on the small deep maps, measured). Keyed by the id of
# the frozen weight tensor and dropped when that tensor dies; its storage pointer and version are part
# of the key, so replaced or modified weights are packed afresh. A few shapes per weight are kept: a
# stream has one size, and the row-chunked stem MLP adds one or two chunk shapes.
_PACKED: dict[int, dict[tuple, torch.Tensor]] = {}
_SHAPES_PER_WEIGHT = 4


def _packed_weight(weight: torch.Tensor, x: torch.Tensor, padding: list[int], stride: list[int],
                   groups: int) -> torch.Tensor:
    version = -1 if weight.is_inference() else weight._version  # inference tensors have no counter
    # The thread count is part of the key: oneDNN may pick another kernel (and weight layout) for another
    # count, and a weight packed for the first then costs a reorder in every call (a 1280x384 forward with
    # row bands took 0.85x the time of whole maps at 2 threads after one at 1 thread, 1.14x before).
    key = (tuple(x.shape), x.dtype, weight.dtype, weight.data_ptr(), version, torch.get_num_threads())
    cached = _PACKED.get(id(weight))
    if cached is None:
        cached = _PACKED[id(weight)] = {}
        weakref.finalize(weight, _PACKED.pop, id(weight), None)
    packed = cached.get(key)
    if packed is None:
        if len(cached) >= _SHAPES_PER_WEIGHT:
            cached.clear()
        packed = cached[key] = torch._C._nn.mkldnn_reorder_conv2d_weight(
            weight.to_mkldnn(), padding, stride, [1, 1], groups, list(x.shape))
    return packed


def conv_pointwise(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                   padding: int = 0, stride: int = 1, groups: int = 1, unary: str | None = None,
                   other: torch.Tensor | None = None) -> torch.Tensor:
    """``unary(conv2d(x) + other)``: x (B, C_in, H, W), other None or (B, C_out, H', W') like the
    output, unary None | "gelu" (exact, erf) | "relu" | "sigmoid". One oneDNN primitive on the CPU,
    with the weight pre-packed for the input's shape."""
    if _onednn_ready(x):
        pad, step, one = [padding, padding], [stride, stride], [1, 1]
        algorithm = "none" if unary == "gelu" else ""
        weight = _packed_weight(weight, x, pad, step, groups)
        if other is None:
            return torch.ops.mkldnn._convolution_pointwise(
                x, weight, bias, pad, step, one, groups, unary or "none", [], algorithm)
        return torch.ops.mkldnn._convolution_pointwise.binary(
            x, other, weight, bias, pad, step, one, groups, "add", None, unary, [], algorithm or None)
    y = F.conv2d(x, weight, bias, stride, padding, 1, groups)
    if other is not None:
        y = y + other
    if unary is None:
        return y
    return {"gelu": F.gelu, "relu": F.relu, "sigmoid": torch.sigmoid}[unary](y)


# Bytes of the 4C-channel hidden map per band of the row-chunked MLPs (stem and ConvNeXt blocks): about
# the L2 cache of a core. Measured fp32 on a 2-core AMD EPYC (1 MiB L2 a core), bands of 320-10240 px:
# best at 1920 px for C = 64 (2 MB hidden), 960-1920 for C = 128, 480 for C = 256; a stage-0 block at
# 1280x384 took 61 ms on the whole map and 26 ms in 1920-px bands (2 threads).
CHUNK_HIDDEN_BYTES = 2 << 20


def _row_chunks(x: torch.Tensor, weight: torch.Tensor) -> list[tuple] | None:
    """Index tuples of bands of rows, (1, C, rows, W) each (contiguous in channels_last), whose hidden
    map (``weight``'s output channels, fp32) takes about CHUNK_HIDDEN_BYTES, where chunking pays: oneDNN,
    fp32 weights, maps of >= 2 bands per image. Else None."""
    b, _, h, w = x.shape
    if not (_onednn_ready(x) and weight.dtype == torch.float32
            and x.is_contiguous(memory_format=torch.channels_last)):
        return None
    rows = max(1, CHUNK_HIDDEN_BYTES // (weight.shape[0] * weight.element_size() * w))
    if h < 2 * rows:
        return None
    return [(slice(i, i + 1), slice(None), slice(r, r + rows)) for i in range(b) for r in range(0, h, rows)]


def _banded_mlp(y: torch.Tensor, bands: list[tuple], channels: int, eps: float, expand: tuple,
                project: tuple, out: torch.Tensor) -> torch.Tensor:
    """``out += project(GELU(expand(LN_plain(y))))``, one band of rows at a time (in place): the hidden
    map of a band stays in cache instead of a whole-map round trip through memory. expand / project:
    (weight, bias) fp32; out: channels_last, the shape of y."""
    for band in bands:
        h = _layer_norm_plain(y[band], channels, eps)
        h = conv_pointwise(h, *expand, unary="gelu")
        weight = _packed_weight(project[0], h, [0, 0], [1, 1], 1)
        torch.ops.mkldnn._convolution_pointwise_.binary(
            out[band], h, weight, project[1], [0, 0], [1, 1], [1, 1], 1, "add", None, None, [], None)
    return out


def _frozen(tensor: torch.Tensor | None, dtype: torch.dtype) -> nn.Parameter | None:
    if tensor is None:
        return None
    return nn.Parameter(tensor.detach().to(dtype).contiguous(), requires_grad=False)


def _fold_layer_norm_affine(norm: nn.LayerNorm, conv: nn.Conv2d) -> tuple[torch.Tensor, torch.Tensor]:
    """conv(LN(x)) = conv'(LN_plain(x)) for a conv without padding: weight * gamma per input channel,
    bias + sum(weight * beta). Returns (weight, bias) in fp32."""
    weight = conv.weight.detach().float()
    bias = conv.bias.detach().float() if conv.bias is not None else torch.zeros(weight.shape[0])
    gamma, beta = norm.weight.detach().float(), norm.bias.detach().float()
    folded_bias = bias + (weight * beta.reshape(1, -1, 1, 1)).sum(dim=(1, 2, 3))
    return weight * gamma.reshape(1, -1, 1, 1), folded_bias


def _layer_norm_plain(x: torch.Tensor, channels: int, eps: float) -> torch.Tensor:
    """Affine-free LayerNorm over the channels of (B, C, H, W); free permutes for channels_last."""
    return F.layer_norm(x.permute(0, 2, 3, 1), (channels,), None, None, eps).permute(0, 3, 1, 2)


def _fold_batch_norm(weight: torch.Tensor, bias: torch.Tensor | None,
                     bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) of a conv followed by eval-mode ``bn``, fp32."""
    scale = bn.weight.detach().float() / torch.sqrt(bn.running_var.float() + bn.eps)
    bias = bias if bias is not None else torch.zeros(weight.shape[0])
    return (weight * scale.reshape(-1, *([1] * (weight.dim() - 1))),
            (bias - bn.running_mean.float()) * scale + bn.bias.detach().float())


class FusedConvNeXtBlock(nn.Module):
    """``ConvNeXtBlock``: dwconv, LN, fc1+GELU, fc2*gamma (+ residual, in fp32). Returns fp32."""

    def __init__(self, block: ConvNeXtBlock, dtype: torch.dtype) -> None:
        super().__init__()
        self.channels, self.eps = block.norm.normalized_shape[0], block.norm.eps
        self.dw_weight = _frozen(block.conv_dw.weight, dtype)
        self.dw_bias = _frozen(block.conv_dw.bias, dtype)
        fc1_weight, fc1_bias = _fold_layer_norm_affine(block.norm, block.fc1)
        self.fc1_weight, self.fc1_bias = _frozen(fc1_weight, dtype), _frozen(fc1_bias, dtype)
        gamma = block.gamma.detach().float()
        self.fc2_weight = _frozen(block.fc2.weight.detach().float() * gamma.reshape(-1, 1, 1, 1), dtype)
        self.fc2_bias = _frozen(block.fc2.bias.detach().float() * gamma, dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The residual stream stays fp32: rounding it to bf16 after every block roughly doubled the
        # sigma error at scales 2-3 (attention's unscaled softmax amplifies it), for ~5 % of the time.
        x = x.float()
        y = conv_pointwise(x.to(self.dw_weight.dtype), self.dw_weight, self.dw_bias, padding=3,
                           groups=self.channels)
        bands = _row_chunks(y, self.fc1_weight)
        if bands is not None:   # the residual first, each band's MLP added to it in place
            return _banded_mlp(y, bands, self.channels, self.eps, (self.fc1_weight, self.fc1_bias),
                               (self.fc2_weight, self.fc2_bias), x.clone(memory_format=torch.channels_last))
        y = _layer_norm_plain(y, self.channels, self.eps).to(self.fc1_weight.dtype)
        y = conv_pointwise(y, self.fc1_weight, self.fc1_bias, unary="gelu")
        if self.fc2_weight.dtype == torch.float32:
            return conv_pointwise(y, self.fc2_weight, self.fc2_bias, other=x)
        return x + conv_pointwise(y, self.fc2_weight, self.fc2_bias)


class FusedDownsample(nn.Module):
    """``Downsample``: affine-free LN, then the 2x2/2 conv with the LN affine folded in."""

    def __init__(self, down: Downsample, dtype: torch.dtype) -> None:
        super().__init__()
        self.channels, self.eps = down.norm.normalized_shape[0], down.norm.eps
        weight, bias = _fold_layer_norm_affine(down.norm, down.conv)
        self.weight, self.bias = _frozen(weight, dtype), _frozen(bias, dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = _layer_norm_plain(x, self.channels, self.eps).to(self.weight.dtype)  # LN before rounding
        return conv_pointwise(y, self.weight, self.bias, stride=2)


class FusedStem(nn.Module):
    """``BottleneckStem``: conv7x7/2, LN, expand+GELU (affine folded), project, max-pool."""

    def __init__(self, stem: BottleneckStem, dtype: torch.dtype) -> None:
        super().__init__()
        self.channels, self.eps = stem.norm.normalized_shape[0], stem.norm.eps
        # The 3-channel input conv stays in fp32 (its cost is small; in bf16 it was the largest single
        # source of sigma error, measured by ccnext-bench model).
        self.conv_weight = _frozen(stem.conv.weight, torch.float32)
        self.conv_bias = _frozen(stem.conv.bias, torch.float32)
        weight, bias = _fold_layer_norm_affine(stem.norm, stem.expand)
        self.expand_weight, self.expand_bias = _frozen(weight, dtype), _frozen(bias, dtype)
        self.project_weight = _frozen(stem.project.weight, dtype)
        self.project_bias = _frozen(stem.project.bias, dtype)
        self.pool = stem.pool

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.to(self.conv_weight.dtype)
        y = conv_pointwise(x, self.conv_weight, self.conv_bias, padding=3, stride=2)
        bands = _row_chunks(y, self.expand_weight)
        if bands is not None:   # the stem's H/2 maps were memory-bound: 1.75x faster at 640x192, 1 thread
            feature = _banded_mlp(y, bands, self.channels, self.eps, (self.expand_weight, self.expand_bias),
                                  (self.project_weight, self.project_bias),
                                  torch.zeros_like(y, memory_format=torch.channels_last))
        else:
            y = _layer_norm_plain(y, self.channels, self.eps).to(self.expand_weight.dtype)
            y = conv_pointwise(y, self.expand_weight, self.expand_bias, unary="gelu")
            feature = conv_pointwise(y, self.project_weight, self.project_bias)
        return feature, self.pool(feature)


class FusedCrossAttention(nn.Module):
    """Eval-mode ``CrossAttention`` (banded kernel) with its folded projections computed once.
    Only ``forward_stacked`` (the encoder's entry point): (2B, C, H, W) = cat[x1, x2] -> cat[z1, z2].

    With oneDNN the projections are 1x1 convolutions: Q, K and V of both views in one (3C outputs),
    the output projection with its bias and the residual add fused; each view's queries then meet the
    other view's keys as strided channel slices, so nothing is concatenated or swapped. (torch.mm goes
    to MKL, whose sgemm runs at 79 GMAC/s on an AMD EPYC where oneDNN's reaches 181: issue 24.)
    Elsewhere ``attention.fused_stacked_attention`` computes the same."""

    def __init__(self, attention: CrossAttention) -> None:
        super().__init__()
        self.tile = attention.tile
        with torch.no_grad():
            weights = attention.fused_weights()
            q_weight, q_bias, k_weight, v_weight, out_weight, out_bias = weights
            c = q_weight.shape[0]
            qkv_weight = torch.cat([q_weight, k_weight, v_weight]).reshape(3 * c, c, 1, 1)
            qkv_bias = torch.cat([q_bias, torch.zeros(2 * c, dtype=q_bias.dtype)])
        self.weights = nn.ParameterList(_frozen(t, t.dtype) for t in weights)
        self.qkv_weight, self.qkv_bias = _frozen(qkv_weight, q_weight.dtype), _frozen(qkv_bias, q_bias.dtype)
        self.out_weight = _frozen(out_weight.reshape(c, c, 1, 1), out_weight.dtype)
        self.out_bias = _frozen(out_bias, out_bias.dtype)

    def _onednn_stacked(self, x: torch.Tensor, radius: int) -> torch.Tensor:
        """(2B, C, H, W) fp32 -> (2B, C, H, W) channels_last, through oneDNN's 1x1 convolutions."""
        b, c, h, w = x.shape
        x = x.contiguous(memory_format=torch.channels_last)
        rows = conv_pointwise(x, self.qkv_weight, self.qkv_bias).permute(0, 2, 3, 1).reshape(b * h, w, 3 * c)
        q, k, v = rows[..., :c], rows[..., c:2 * c], rows[..., 2 * c:]
        n = b // 2 * h   # rows of the first view
        o = torch.cat([banded_attention(q[:n], k[n:], v[n:], radius, self.tile),
                       banded_attention(q[n:], k[:n], v[:n], radius, self.tile)])
        o = o.reshape(b, h, w, c).permute(0, 3, 1, 2)   # channels_last strides, no copy
        return conv_pointwise(o, self.out_weight, self.out_bias, other=x)

    def forward_stacked(self, x: torch.Tensor, radius: int) -> torch.Tensor:
        if x.dim() != 4 or x.shape[0] % 2:
            raise ModelInputError(f"stacked cross-attention input must be (2B, C, H, W), "
                                  f"got {tuple(x.shape)}")
        # fp32 whatever surrounds it (autocast too): unscaled dot products make the softmax sharp.
        with torch.autocast(x.device.type, enabled=False):
            x32 = x.to(self.weights[0].dtype)
            if _onednn_ready(x32) and x32.dtype == torch.float32:
                z = self._onednn_stacked(x32, radius)
            else:
                z = fused_stacked_attention(x32, tuple(self.weights), radius, self.tile)
        return z.to(x.dtype)


class FusedSkip(nn.Module):
    """``SkipBlock`` x + BN2(conv2(BN1(conv1(x)))) as one 1x1 conv plus the fused residual add."""

    def __init__(self, skip: SkipBlock, dtype: torch.dtype) -> None:
        super().__init__()
        c = skip.conv1.weight.shape[0]
        w1, b1 = _fold_batch_norm(skip.conv1.weight.detach().float().reshape(c, c),
                                  skip.conv1.bias.detach().float(), skip.bn1)
        w2, b2 = _fold_batch_norm(skip.conv2.weight.detach().float().reshape(c, c),
                                  skip.conv2.bias.detach().float(), skip.bn2)
        self.weight = _frozen((w2 @ w1).reshape(c, c, 1, 1), dtype)
        self.bias = _frozen(w2 @ b1 + b2, dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.weight.dtype)
        return conv_pointwise(x, self.weight, self.bias, other=x)


def _reflect(x: torch.Tensor) -> torch.Tensor:
    return F.pad(x, (1, 1, 1, 1), mode="reflect")


def _elu_padded(y: torch.Tensor, mode: str) -> torch.Tensor:
    """``F.pad(F.elu(y), (1, 1, 1, 1), mode)`` for mode "reflect" | "replicate": (B, C, H, W) ->
    (B, C, H + 2, W + 2), channels_last. ELU writes straight into the padded map's interior and only the
    border is copied, so the full-size unpadded ELU map is never allocated and copied (the decoder's
    elementwise passes between its convs were memory-bound)."""
    b, c, h, w = y.shape
    if mode == "reflect" and min(h, w) < 2:  # F.pad raises, as the reference's padding would
        return F.pad(F.elu(y), (1, 1, 1, 1), mode=mode)
    out = torch.empty((b, c, h + 2, w + 2), dtype=y.dtype, device=y.device, memory_format=torch.channels_last)
    torch.ops.aten.elu.out(y, 1.0, 1, 1, out=out[:, :, 1:-1, 1:-1])
    source = 2 if mode == "reflect" else 1  # the row / column the border repeats
    out[:, :, 0, 1:-1] = out[:, :, source, 1:-1]
    out[:, :, -1, 1:-1] = out[:, :, -1 - source, 1:-1]
    out[:, :, :, 0] = out[:, :, :, source]  # full height: corners as F.pad makes them
    out[:, :, :, -1] = out[:, :, :, -1 - source]
    return out


# Which 3x3 tap (dim 2) of a conv over reflect-pad(upsample2(x)) lands on which offset (dim 1: rows
# i-1, i, i+1) of replicate-pad(x), for output phase a (dim 0: even / odd rows); columns alike.
_PHASE_TAPS = torch.tensor([[[1.0, 0, 0], [0, 1, 1], [0, 0, 0]], [[0, 0, 0], [1, 1, 0], [0, 0, 1]]])


def _polyphase(weight: torch.Tensor, bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """conv3x3(reflect_pad(nearest_up2(x))) = pixel_shuffle(conv3x3'(replicate_pad(x)), 2): (O, I, 3, 3)
    -> (4 O, I, 3, 3) at the low resolution, channel o*4 + 2a + b = output phase (a, b) of channel o.
    Exact: the reflected border row of an upsampled map repeats its edge row, as replicate padding does."""
    out_channels, in_channels = weight.shape[:2]
    phases = torch.einsum("apy,bqx,oiyx->oabipq", _PHASE_TAPS, _PHASE_TAPS, weight.detach().float())
    return (phases.reshape(4 * out_channels, in_channels, 3, 3),
            None if bias is None else bias.detach().float().repeat_interleave(4))


class FusedDecoderBranch(nn.Module):
    """``DecoderBranch`` without concatenations: every conv over cat[a, b] runs as conv_a(a) + conv_b(b).

    In fp32 the nearest x2 upsampling is never materialised either: the convs that read it (the next
    level's first upconv and the sigmoid head) run at the low resolution in polyphase form (``_polyphase``)
    followed by a pixel shuffle, so no upsampled or padded full-resolution map is written (the decoder's
    H/2 and H maps were memory-bound). bf16 keeps the upsample-then-conv form it was measured with.
    """

    def __init__(self, branch: DecoderBranch, dtype: torch.dtype) -> None:
        super().__init__()
        self.polyphase = dtype == torch.float32
        self.fusion_left, self.fusion_right = nn.ParameterList(), nn.ParameterList()
        for conv in branch.fusion:
            c = conv.weight.shape[1] // 2
            self.fusion_left.append(_frozen(conv.weight[:, :c], dtype))
            self.fusion_right.append(_frozen(conv.weight[:, c:], dtype))
        self.up_weights, self.up_biases = nn.ParameterDict(), nn.ParameterDict()
        self.skip_weights = nn.ParameterDict()  # upconv i_1's weights on the fusion feature F_i
        for name, block in branch.upconvs.items():
            weight, bias = block.conv.weight, block.conv.bias
            if name.endswith("_1") and name != "4_1":
                c = DECODER_CHANNELS[int(name[0])]  # input cat[x, F_i]: the decoder channels come first
                self.skip_weights[name] = _frozen(weight[:, c:], dtype)
                weight = weight[:, :c]
            elif name.endswith("_0") and name != "4_0" and self.polyphase:  # reads the upsampled level i+1
                weight, bias = _polyphase(weight, bias)
            self.up_weights[name] = _frozen(weight, dtype)
            self.up_biases[name] = _frozen(bias, dtype)
        # Heads (C -> 1, a few % of the decoder's work) stay fp32: a bf16 sigmoid map alone is off by
        # up to 2e-3 (its ulp is 2^-8 near 0.5), and bf16 logits by as much through the slope.
        heads = [(h.conv.weight, h.conv.bias) for h in branch.heads]
        if self.polyphase:
            heads = [_polyphase(w, b) for w, b in heads]
        self.head_weights = nn.ParameterList(_frozen(w, torch.float32) for w, _ in heads)
        self.head_biases = nn.ParameterList(_frozen(b, torch.float32) for _, b in heads)

    def _up_conv(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                 unary: str | None = None, padded: torch.Tensor | None = None) -> torch.Tensor:
        """conv3x3(reflect_pad(nearest_up2(x))) (then ``unary``), polyphase in fp32, where ``padded``
        is replicate_pad(x) when the caller has it (made once per level for the head and the next level)."""
        if self.polyphase:
            if padded is None:
                padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
            y = conv_pointwise(padded, weight, bias, unary=unary)
            return F.pixel_shuffle(y, 2).contiguous(memory_format=torch.channels_last)
        return conv_pointwise(_reflect(F.interpolate(x, scale_factor=2.0, mode="nearest")), weight, bias,
                              unary=unary)

    def forward(self, left: list[torch.Tensor], right: list[torch.Tensor],
                skips: nn.ModuleDict) -> dict[int, torch.Tensor]:
        dtype = self.fusion_left[0].dtype
        fused = [conv_pointwise(r.to(dtype), w_r, None, padding=1,
                                other=conv_pointwise(l.to(dtype), w_l, None, padding=1), unary="relu")
                 for l, r, w_l, w_r in zip(left, right, self.fusion_left, self.fusion_right, strict=True)]
        out: dict[int, torch.Tensor] = {}
        x = fused[4]  # level i's input; levels below 4 read it upsampled x2 (done by _up_conv)
        padded = None  # replicate_pad(x), shared by the head and the next level (polyphase only)
        for i in range(4, -1, -1):
            if i == 4:
                y = conv_pointwise(_reflect(x), self.up_weights["4_0"], self.up_biases["4_0"])
            else:
                y = self._up_conv(x, self.up_weights[f"{i}_0"], self.up_biases[f"{i}_0"], padded=padded)
            name = f"{i}_1"
            partial = None  # upconv i_1 over cat[x, F_i] = conv_x(x) + conv_F(F_i)
            if i < 4:
                partial = conv_pointwise(_reflect(fused[i]), self.skip_weights[name], None)
            y = conv_pointwise(_elu_padded(y, "reflect"), self.up_weights[name], self.up_biases[name],
                               other=partial)
            if i in SKIP_LEVELS:
                x = skips[str(i)](F.elu(y))
                padded = F.pad(x, (1, 1, 1, 1), mode="replicate") if self.polyphase else None
            elif self.polyphase:
                padded = _elu_padded(y, "replicate")
                x = padded[:, :, 1:-1, 1:-1]
            else:
                x = F.elu(y)
            if i in SCALES:
                out[i] = self._up_conv(x.float(), self.head_weights[i], self.head_biases[i], unary="sigmoid",
                                       padded=padded)
        return dict(sorted(out.items()))


class FusedDecoder(nn.Module):
    """``ICEPDecoder`` with fused branches and folded skip blocks; same forward contract."""

    def __init__(self, decoder: ICEPDecoder, dtype: torch.dtype) -> None:
        super().__init__()
        self.skips = nn.ModuleDict({name: FusedSkip(s, dtype) for name, s in decoder.skips.items()})
        self.branches = nn.ModuleList(FusedDecoderBranch(b, dtype) for b in decoder.branches)

    def forward(self, left: list[torch.Tensor], right: list[torch.Tensor]) -> list[dict[int, torch.Tensor]]:
        return [branch(left, right, self.skips) for branch in self.branches]


def fuse_for_inference(model: nn.Module, dtype: torch.dtype) -> None:
    """Replace, in place, the backbone, attention and decoder modules of an eval-mode ``CCNeXt`` by
    their fused forms (backbone/decoder weights in ``dtype``, attention in its own precision)."""
    backbone = model.encoder.backbone
    backbone.stem = FusedStem(backbone.stem, dtype)
    backbone.stem_norm.to(dtype)
    for stage in backbone.stages:
        if stage.downsample is not None:
            stage.downsample = FusedDownsample(stage.downsample, dtype)
        stage.blocks = nn.Sequential(*(FusedConvNeXtBlock(b, dtype) for b in stage.blocks))
    model.encoder.attention = nn.ModuleList(FusedCrossAttention(a) for a in model.encoder.attention)
    model.decoder = FusedDecoder(model.decoder, dtype)
