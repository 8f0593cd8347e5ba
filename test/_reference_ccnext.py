"""Independent functional re-implementation of the authors' CCNeXt forward pass, for tests only.

It reads the authors' state-dict layout by key name (ConvnextCAEncoder + IDEP_Skip) and follows
REFERENCE_FACTS.md step by step with plain torch.nn.functional calls: each view runs through the encoder
on its own, W_CA computes the full w x w score matrix and masks it with the mask built by the
reference's two loops, the decoder follows IDEP_Skip's layer order. Nothing here imports ccnext_core, so
it is an oracle for the package's own modules and its key remapping.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

DEPTHS = (2, 2, 6, 2)
UPCONV_ORDER = [(i, j) for i in range(4, -1, -1) for j in (0, 1)]


def reference_mask(width: int, percentage: float) -> torch.Tensor:
    """(width, width) bool built with the reference's two loops: row j allows j-max_w+1 .. j+max_w-1."""
    max_w = int(width * percentage)
    mask = torch.zeros(width, width)
    for j in range(width):  # first loop (after the row flip): ones at columns j-max_w+1 .. j
        for k in range(max(0, j - max_w + 1), j + 1):
            mask[j, k] = 1
    for j in range(width):  # second loop: also columns j .. j+max_w-1
        for k in range(j, min(width, j + max_w)):
            mask[j, k] = 1
    return mask.bool()


def _ln(x, sd, p):
    return F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), sd[p + "weight"], sd[p + "bias"], 1e-6
                        ).permute(0, 3, 1, 2)


def _conv(x, sd, p, **kw):
    return F.conv2d(x, sd[p + "weight"], sd.get(p + "bias"), **kw)


def _bn(x, sd, p):
    return F.batch_norm(x, sd[p + "running_mean"], sd[p + "running_var"], sd[p + "weight"], sd[p + "bias"],
                        training=False, eps=1e-5)


def _stage(x, sd, n):
    p = f"encoder.stages_{n}."
    if n > 0:
        x = _conv(_ln(x, sd, p + "downsample.0."), sd, p + "downsample.1.", stride=2)
    for m in range(DEPTHS[n]):
        b = f"{p}blocks.{m}."
        y = _conv(x, sd, b + "conv_dw.", padding=3, groups=x.shape[1])
        y = _conv(F.gelu(_conv(_ln(y, sd, b + "norm."), sd, b + "mlp.fc1.")), sd, b + "mlp.fc2.")
        x = x + y * sd[b + "gamma"].reshape(1, -1, 1, 1)
    return x


def _w_ca(x1, x2, sd, p, percentage):
    b, c, h, w = x1.shape
    mask = torch.stack([reference_mask(w, percentage)] * h)  # (H, w, w)
    mask = torch.cat([mask] * b)  # stacked B times per forward

    def rows(t):
        return t.permute(0, 2, 3, 1).reshape(b * h, w, c)

    def direction(xq, xk):
        q, k = rows(_conv(xq, sd, p + "Q.")), rows(_conv(xk, sd, p + "K."))
        v = rows(_bn(_conv(xk, sd, p + "V.0."), sd, p + "V.1."))
        scores = torch.bmm(q, k.transpose(1, 2)).masked_fill(~mask, -math.inf)
        o = torch.bmm(torch.softmax(scores, -1), v).reshape(b, h, w, c).permute(0, 3, 1, 2)
        return xq + _bn(_conv(o, sd, p + "W.0."), sd, p + "W.1.")

    return direction(x1, x2), direction(x2, x1)


def reference_encoder(left, right, sd, percentage=0.26):
    """-> (features_left[5], features_right[5]) of ConvnextCAEncoder."""

    def stem(img):
        x = (img - 0.45) / 0.225
        x = _conv(x, sd, "encoder.stem_0.0.", stride=2, padding=3)
        x = _conv(_ln(x, sd, "encoder.stem_0.1."), sd, "encoder.stem_0.2.")
        return _conv(F.gelu(x), sd, "encoder.stem_0.4.")

    fl, fr = [stem(left)], [stem(right)]
    xl = _ln(F.max_pool2d(fl[0], 3, 2, 1), sd, "encoder.stem_1.")
    xr = _ln(F.max_pool2d(fr[0], 3, 2, 1), sd, "encoder.stem_1.")
    for n in range(4):
        xl, xr = _stage(xl, sd, n), _stage(xr, sd, n)
        fl.append(xl)
        fr.append(xr)
        if n < 3:
            xl, xr = _w_ca(xl, xr, sd, f"ca_{n + 1}.", percentage)
    return fl, fr


def _conv_block(x, sd, p, elu=True):
    x = _conv(F.pad(x, (1, 1, 1, 1), mode="reflect"), sd, p)
    return F.elu(x) if elu else x


def reference_reduced_decoder(fl, fr, sd):
    """IDEP_Skip -> {scale: sigmoid}."""
    fused = [F.relu(F.conv2d(torch.cat([fl[i], fr[i]], 1), sd[f"middle.{i}.weight"], padding=1))
             for i in range(5)]
    skip_index = {4: 0, 3: 1, 2: 2}
    outputs = {}
    x = fused[4]
    for i in range(4, -1, -1):
        x = _conv_block(x, sd, f"decoder.{3 + UPCONV_ORDER.index((i, 0))}.conv.conv.")
        if i < 4:
            x = torch.cat([x, fused[i]], 1)
        x = _conv_block(x, sd, f"decoder.{3 + UPCONV_ORDER.index((i, 1))}.conv.conv.")
        if i >= 2:
            s = f"decoder.{skip_index[i]}."
            x = x + _bn(_conv(_bn(_conv(x, sd, s + "g.0."), sd, s + "g.1."), sd, s + "W.0."), sd, s + "W.1.")
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        if i <= 3:
            outputs[i] = torch.sigmoid(_conv_block(x, sd, f"decoder.{13 + i}.conv.", elu=False))
    return outputs


def convert_single_decoder(dual_sd):
    """The reference's convert_single_decoder.py mapping (dual -> reduced state dict)."""
    reduced = {k: v for k, v in dual_sd.items()
               if k.startswith("decoder.") and int(k.split(".")[1]) <= 12}
    for s, d in enumerate((23, 25, 27, 29)):
        for name in ("weight", "bias"):
            reduced[f"decoder.{13 + s}.conv.{name}"] = dual_sd[f"decoder.{d}.conv.{name}"]
    for i in range(5):
        reduced[f"middle.{i}.weight"] = dual_sd[f"middle.{2 * i}.weight"]
    return reduced


def randomise(state, seed=0):
    """A copy of ``state`` with every tensor random but well-conditioned (BN/LN/gamma included)."""
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for key, value in state.items():
        shape = value.shape
        if not value.is_floating_point():
            out[key] = value.clone()
        elif key.endswith("running_var"):
            out[key] = 0.5 + torch.rand(shape, generator=gen)
        elif key.endswith("running_mean") or key.endswith("bias"):
            out[key] = 0.1 * torch.randn(shape, generator=gen)
        elif key.endswith("gamma"):
            out[key] = 0.2 + 0.5 * torch.rand(shape, generator=gen)
        elif len(shape) == 1:  # LayerNorm / BatchNorm weights
            out[key] = 1.0 + 0.3 * torch.randn(shape, generator=gen)
        else:
            fan_in = math.prod(shape[1:])
            out[key] = torch.randn(shape, generator=gen) / math.sqrt(fan_in)
    return out


def read_key_list(path):
    """checkpoint_keys/*.txt -> {key: zeros of that shape} (int64 for num_batches_tracked)."""
    state = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        key, shape = line.split(" ", 1)
        dims = [int(d) for d in shape.strip("[]").split(",") if d]
        dtype = torch.int64 if key.endswith("num_batches_tracked") else torch.float32
        state[key] = torch.zeros(dims, dtype=dtype)
    return state
