"""Frozen configuration of the CCNeXt network (encoder, cross-attention window, decoder)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

DECODERS = ("single", "dual")

# The attention blocks sit after backbone stages 0, 1, 2, whose outputs are at 1/4, 1/8, 1/16 of the input.
ATTENTION_SCALES = (2, 3, 4)


@dataclass(frozen=True)
class GeometricWindow:
    """The paper's Eq. 1 window: Delta_max(s) = B * fx / (D_min * 2^s).

    ``baseline`` in metres (> 0), ``fx_normalised`` = fx / image width of the camera the network looks
    through (KITTI: 721.5377 / 1242 = 0.581), ``min_depth`` in metres (> 0), the nearest depth that must
    be matchable. fx is given normalised so that one config serves every input resolution: at input
    width W, fx = fx_normalised * W px.
    """

    baseline: float
    fx_normalised: float
    min_depth: float

    def __post_init__(self) -> None:
        if not (self.baseline > 0 and self.fx_normalised > 0 and self.min_depth > 0):
            raise ValueError(f"GeometricWindow needs positive baseline, fx_normalised, min_depth: {self}")

    def max_disparity(self, input_width: int, scale: int) -> float:
        """Largest disparity (px of the 1/2^scale feature map) of a point at ``min_depth``."""
        return self.baseline * self.fx_normalised * input_width / (self.min_depth * 2**scale)


@dataclass(frozen=True)
class CCNeXtConfig:
    """Everything that shapes the network; nothing depends on the input resolution.

    Attention window, per attention block on a feature map ``w`` columns wide (input width W, scale s):
      * fraction mode (``geometric_window is None``, the reference and its released weights):
        ``max_w = int(w * window_fraction)``, query column j attends key columns |k - j| <= max_w - 1.
      * geometric mode: |k - j| <= ceil(Delta_max(s)), Delta_max from ``geometric_window`` at width W,
        clipped to w - 1.
    ``banded_attention`` computes only the in-band scores (fast path); False selects the reference's
    dense masked form (full w x w scores, then mask), kept as the oracle. Both give the same result.
    ``decoder``: "single" (inference, one disparity head set, the authors' ``decoder_reduced.pt``) or
    "dual" (training, depth of both views, the authors' ``decoder.pth``).
    """

    decoder: str = "single"
    window_fraction: float = 0.26
    geometric_window: GeometricWindow | None = None
    banded_attention: bool = True
    attention_block: int = 64  # query columns per tile of the banded form (speed only)

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder must be one of {DECODERS}, got {self.decoder!r}")
        if not 0.0 < self.window_fraction <= 1.0:
            raise ValueError(f"window_fraction must be in (0, 1], got {self.window_fraction}")
        if self.attention_block < 1:
            raise ValueError(f"attention_block must be >= 1, got {self.attention_block}")
        if isinstance(self.geometric_window, dict):
            object.__setattr__(self, "geometric_window", GeometricWindow(**self.geometric_window))

    def window_radius(self, feature_width: int, input_width: int, scale: int) -> int:
        """Largest |k - j| a query column j may attend to on a feature map ``feature_width`` wide.

        Returns -1 when no key is allowed (fraction mode on a map too narrow: the reference would
        produce NaN there); the network rejects such inputs.
        """
        if self.geometric_window is None:
            return int(feature_width * self.window_fraction) - 1
        radius = math.ceil(self.geometric_window.max_disparity(input_width, scale))
        return min(radius, feature_width - 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CCNeXtConfig:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"unknown CCNeXtConfig fields: {unknown}")
        return cls(**known)
