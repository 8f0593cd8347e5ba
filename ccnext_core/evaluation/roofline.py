"""The arithmetic limit of the CPU and the network's share of it.

``count_macs`` counts the multiply-accumulates a module's forward performs (convolutions, matrix
products, attention), from torch's own FLOP counter (``torch.utils.flop_counter.FlopCounterMode``,
which reads the shapes of every conv / mm / bmm / attention call: 2 FLOPs per MAC), so the figure
follows the model, not a typed-in number. ``matmul_peak`` measures the machine's matrix-multiply
rate in one precision (fp32 sgemm, bf16, int8 through torch's quantized linear kernel, fbgemm / oneDNN,
uint8 x int8 requantized to uint8) at the torch thread count in force: the
best of a few square products, in GMAC/s, or the reason torch cannot run that precision here.
Effective GMAC/s of a path = the network's MACs / its latency; its share of the peak of the
precision it runs says how far it is from the arithmetic limit.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

PEAK_SIZE = 2048  # square matrices: large enough for a blocked GEMM to reach its plateau
PEAK_REPEATS = 3


def count_macs(module: torch.nn.Module, *inputs: object) -> int:
    """Multiply-accumulates of one ``module(*inputs)`` (no grad): conv, linear, matmul, attention.

    Elementwise work (norms, activations, adds, resizes) is not counted. Runs the forward once."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        module(*inputs)
    return counter.get_total_flops() // 2


@dataclasses.dataclass(frozen=True)
class Peak:
    """A measured matrix-multiply rate: ``gmacs`` (1e9 MAC/s, > 0) or None with ``reason``."""

    precision: str  # "fp32" | "bf16" | "int8"
    gmacs: float | None
    size: int
    reason: str = ""

    def describe(self) -> str:
        if self.gmacs is None:
            return f"{self.precision}: unsupported on this CPU: {self.reason}"
        return f"{self.precision} {self.gmacs:.0f} GMAC/s (matmul {self.size}^2, best of {PEAK_REPEATS})"


_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "int8": torch.int8}


def product_call(precision: str, size: int) -> Callable[[], torch.Tensor]:
    """One (size x size) @ (size x size) product in ``precision``, operands made ahead."""
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(size, size, generator=gen), torch.randn(size, size, generator=gen)
    if precision == "int8":  # torch's int8 GEMM for inference (torch._int_mm is a naive loop on CPU)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # quantized tensors are deprecated, still run
            qa = torch.quantize_per_tensor(a, 0.05, 64, torch.quint8)
            qb = torch.quantize_per_tensor(b, 0.05, 0, torch.qint8)
            packed = torch.ops.quantized.linear_prepack(qb, None)
        return lambda: torch.ops.quantized.linear(qa, packed, 0.1, 0)
    a, b = a.to(_DTYPES[precision]), b.to(_DTYPES[precision])
    return lambda: torch.mm(a, b)


def matmul_peak(precision: str = "fp32", size: int = PEAK_SIZE, repeats: int = PEAK_REPEATS) -> Peak:
    """Best-of-``repeats`` rate of a (size x size) @ (size x size) product in ``precision``, after one
    warm-up, at the current ``torch.get_num_threads()``. A precision torch cannot run here
    (RuntimeError from its kernels) gives ``gmacs`` None and torch's message as the reason."""
    if precision not in _DTYPES:
        raise ValueError(f"precision must be one of {sorted(_DTYPES)}, got {precision!r}")
    if size < 1 or repeats < 1:
        raise ValueError(f"size and repeats must be >= 1, got {size}, {repeats}")
    try:
        product = product_call(precision, size)
        with torch.inference_mode():
            product()
            best = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                product()
                best = min(best, time.perf_counter() - start)
    except (RuntimeError, NotImplementedError) as err:
        return Peak(precision, None, size, str(err).strip().splitlines()[0])
    return Peak(precision, size**3 / max(best, 1e-9) / 1e9, size)


def share_of_peak(macs: int, seconds: float, peak: Peak) -> float | None:
    """(macs / seconds) / peak as a fraction (1.0 = the measured matmul peak); None without a peak."""
    if peak.gmacs is None or seconds <= 0:
        return None
    return macs / seconds / 1e9 / peak.gmacs
