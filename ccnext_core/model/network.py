"""CCNeXt: shared ConvNeXt-Pico encoder with cross-attention between the views, ICEP decoder.

``model(left, right)``: two (B, 3, H, W) float images in [0, 1] of one rectified pair, H and W
divisible by 32 -> the raw sigmoid maps (no conversion):
  * single decoder: ``{0: (B, 1, H, W), 1: (B, 1, H/2, W/2), 2: (B, 1, H/4, W/4), 3: (B, 1, H/8, W/8)}``,
    the first input view's (``left``) map;
  * dual decoder (training): ``{"left": {0..3}, "right": {0..3}}``, "left" for the first input image
    (the reference's frame 0, ``("disp", s)``), "right" for the second (``("disp_s", s)``).
Turn a sigmoid into disparity px with ``ccnext_core.model.convention.sigmoid_to_disparity`` and
``model.convention``.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from ccnext_core.errors import ModelInputError

from .attention import CrossAttention
from .config import ATTENTION_SCALES, CCNeXtConfig, GeometricWindow
from .convention import DisparityConvention
from .convnext import WIDTHS, ConvNeXtPico
from .decoder import ICEPDecoder
from .fastpath import fuse_for_inference, fused_dtype_that_runs

IMAGE_MEAN = 0.45  # monodepth2 normalisation used by the reference, not ImageNet's
IMAGE_STD = 0.225
SIZE_MULTIPLE = 32
MIN_SIZE = 64  # the H/32 map must be >= 2 px for the decoder's reflection padding


def check_stereo_input(left: torch.Tensor, right: torch.Tensor) -> None:
    """Raise ModelInputError unless both are equal-shaped float (B, 3, H, W), H and W multiples of 32
    and >= 64."""
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, torch.Tensor):
            raise ModelInputError(f"{name} must be a torch.Tensor, got {type(image).__name__}")
        if image.dim() != 4 or image.shape[1] != 3:
            raise ModelInputError(f"{name} must be (B, 3, H, W), got {tuple(image.shape)}")
        if not image.is_floating_point():
            raise ModelInputError(f"{name} must be a float tensor in [0, 1], got {image.dtype}")
    if left.shape != right.shape:
        raise ModelInputError(f"left and right differ in shape: {tuple(left.shape)} vs {tuple(right.shape)}")
    height, width = left.shape[-2:]
    if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE or min(height, width) < MIN_SIZE:
        raise ModelInputError(f"image size {width}x{height} (WxH): both must be multiples of "
                              f"{SIZE_MULTIPLE} and at least {MIN_SIZE}; resize or pad first")


class StereoEncoder(nn.Module):
    """Backbone applied to both views (shared weights, one batch of 2B) with cross-attention after
    stages 0, 1, 2. Returns five levels per view: 64 @ H/2 (stem), 64 @ H/4, 128 @ H/8, 256 @ H/16,
    512 @ H/32; levels 1-3 are the stage outputs *before* attention (attention only feeds the next stage).
    """

    def __init__(self, config: CCNeXtConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = ConvNeXtPico()
        self.attention = nn.ModuleList(
            CrossAttention(c, banded=config.banded_attention, tile=config.attention_block)
            for c in WIDTHS[:3])

    def forward(self, left: torch.Tensor,
                right: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        batch, input_width = left.shape[0], left.shape[-1]
        x = (torch.cat([left, right]) - IMAGE_MEAN) / IMAGE_STD  # the stem casts to its precision
        stem, x = self.backbone.stem(x)
        features = [stem]
        x = self.backbone.stem_norm(x)
        for index, stage in enumerate(self.backbone.stages):
            x = stage(x)
            features.append(x)
            if index < len(self.attention):
                width = x.shape[-1]
                radius = self.config.window_radius(width, input_width, ATTENTION_SCALES[index])
                if radius < 0:
                    raise ModelInputError(
                        f"window fraction {self.config.window_fraction} leaves no key on the {width}-column "
                        f"attention map of a {input_width}-px-wide input; use a wider input")
                x = self.attention[index].forward_stacked(x, radius)
        return [f[:batch] for f in features], [f[batch:] for f in features]


class CCNeXt(nn.Module):
    """The whole network; ``convention`` records how its sigmoid maps to disparity (see convention.py)."""

    def __init__(self, config: CCNeXtConfig | None = None,
                 convention: DisparityConvention | None = None) -> None:
        super().__init__()
        self.config = config or CCNeXtConfig()
        self.convention = convention or DisparityConvention()
        self.encoder = StereoEncoder(self.config)
        self.decoder = ICEPDecoder(branches=2 if self.config.decoder == "dual" else 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> dict:
        check_stereo_input(left, right)
        outputs = [{s: sigma.float() for s, sigma in branch.items()}
                   for branch in self.decoder(*self.encoder(left, right))]
        if self.config.decoder == "dual":
            return {"left": outputs[0], "right": outputs[1]}
        return outputs[0]

    def set_attention_window(self, window_fraction: float | None = None,
                             geometric_window: GeometricWindow | None = None) -> None:
        """Change the attention window from the next call on (weights unchanged): a ``geometric_window``
        selects the paper's Eq. 1 mode, None the fraction mode (``window_fraction`` if given)."""
        changes: dict = {"geometric_window": geometric_window}
        if window_fraction is not None:
            changes["window_fraction"] = window_fraction
        self.config = dataclasses.replace(self.config, **changes)
        self.encoder.config = self.config


def to_single_view(model: CCNeXt) -> CCNeXt:
    """Dual (training) model -> single (inference) model with branch 0's weights, outputs identical to
    the dual model's "left" maps. A single model is returned as an independent copy."""
    single = CCNeXt(dataclasses.replace(model.config, decoder="single"), model.convention)
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("decoder.branches.1.")}
    single.load_state_dict(state, strict=True)
    param = next(model.parameters())
    return single.to(param.device).train(model.training)


def fast_inference_copy(model: CCNeXt, dtype: torch.dtype | None = None) -> CCNeXt:
    """An eval-mode copy for CPU inference: banded attention, channels_last, backbone and decoder
    weights in ``dtype`` (bf16 uses AMX / AVX512-BF16 where present), attention kept in fp32.
    ``dtype=None``: bf16 where this torch can run it on this CPU, else fp32
    (fastpath.fused_dtype_that_runs; whether bf16 is also fast there is runtime.hardware.choose_precision's
    call).

    The modules are replaced by the fused, frozen forms of ``fastpath.py`` (BatchNorm / LayerNorm
    affine / layer scale folded into convolutions, GELU, ReLU, sigmoid and residual adds fused into
    them, no concatenations in the decoder), so the copy is for inference only. Same inputs and
    outputs as ``model`` (outputs fp32); sigmoid differences against the fp32 model are bf16 rounding
    (measured by ``ccnext-bench model``). ``dtype=torch.float32`` keeps full precision.
    """
    if dtype is None:
        dtype = fused_dtype_that_runs()
    # Built outside inference mode (also when called inside it): the fused weights must be normal
    # tensors, whose version counters the packed-weight cache reads.
    with torch.inference_mode(False), torch.no_grad():
        config = dataclasses.replace(model.config, banded_attention=True)
        fast = CCNeXt(config, model.convention)
        fast.load_state_dict(model.state_dict())  # copies into the new, normal parameters
        param = next(model.parameters())
        fast = fast.to(param.device).eval()
        fuse_for_inference(fast, dtype)
        return fast.to(memory_format=torch.channels_last).requires_grad_(False)
