"""The arithmetic limit of the CPU and the network's share of it.

``count_macs`` counts the multiply-accumulates a module's forward performs (convolutions, matrix
products, attention), from torch's own FLOP counter (``torch.utils.flop_counter.FlopCounterMode``,
which reads the shapes of every conv / mm / bmm / attention call: 2 FLOPs per MAC), so the figure
follows the model, not a typed-in number. ``matmul_peak`` measures the machine's matrix-multiply
rate in one precision (fp32 sgemm, bf16, int8 through torch's quantized linear kernel, fbgemm / oneDNN,
uint8 x int8 requantized to uint8) at the torch thread count in force: the
best of a few square products, in GMAC/s, or the reason torch cannot run that precision here. fp32
and bf16 are timed through both of torch's GEMM engines, ``torch.mm`` (MKL or OpenBLAS) and oneDNN
(the engine the fused network's convolutions run on), and the faster one is the peak: MKL runs its
AVX2 code on AMD CPUs (79 GMAC/s against oneDNN's 181 on a 2-core AMD EPYC, issue 24), so torch.mm
alone would understate the limit there.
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
    engine: str = "torch.mm"   # the faster GEMM engine, whose rate this is
    others: str = ""           # the other engines' rates, for the record

    def describe(self) -> str:
        if self.gmacs is None:
            return f"{self.precision}: unsupported on this CPU: {self.reason}"
        others = f"; {self.others}" if self.others else ""
        return (f"{self.precision} {_rate(self.gmacs)} GMAC/s ({self.engine} {self.size}^2, best of "
                f"{PEAK_REPEATS}{others})")


def _rate(gmacs: float) -> str:
    """A rate with the digits it needs (a slow emulated kernel must not print as 0)."""
    return f"{gmacs:.0f}" if gmacs >= 10 else f"{gmacs:.2g}"


_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "int8": torch.int8}


ENGINES = ("torch.mm", "oneDNN")


def product_call(precision: str, size: int, engine: str = "torch.mm") -> Callable[[], torch.Tensor]:
    """One (size x size) @ (size x size) product in ``precision`` through ``engine`` ("torch.mm", or
    "oneDNN": its linear primitive on oneDNN tensors, fp32 / bf16 only), operands made ahead. Call it
    under ``torch.inference_mode``."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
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
    if engine == "oneDNN":
        if not torch.backends.mkldnn.is_available():
            raise RuntimeError("this torch has no oneDNN")
        da, db = a.to_mkldnn(), b.to_mkldnn()
        return lambda: torch._C._nn.mkldnn_linear(da, db, None)
    return lambda: torch.mm(a, b)


def matmul_peak(precision: str = "fp32", size: int = PEAK_SIZE, repeats: int = PEAK_REPEATS) -> Peak:
    """Best-of-``repeats`` rate of a (size x size) @ (size x size) product in ``precision``, after one
    warm-up, at the current ``torch.get_num_threads()``, through the faster of torch's GEMM engines
    (fp32 / bf16: torch.mm and oneDNN; int8: the quantized linear kernel). A precision torch cannot run
    here (RuntimeError from its kernels) gives ``gmacs`` None and torch's message as the reason."""
    if precision not in _DTYPES:
        raise ValueError(f"precision must be one of {sorted(_DTYPES)}, got {precision!r}")
    if size < 1 or repeats < 1:
        raise ValueError(f"size and repeats must be >= 1, got {size}, {repeats}")
    rates: dict[str, float] = {}
    reason = ""
    for engine in ENGINES if precision != "int8" else ENGINES[:1]:
        try:
            rates[engine] = size**3 / max(time_product(product_call(precision, size, engine), repeats),
                                          1e-9) / 1e9
        except (RuntimeError, NotImplementedError) as err:
            reason = reason or str(err).strip().splitlines()[0]
    if not rates:
        return Peak(precision, None, size, reason)
    engine = max(rates, key=rates.__getitem__)
    others = "; ".join(f"{name} {_rate(rate)}" for name, rate in rates.items() if name != engine)
    return Peak(precision, rates[engine], size, engine=engine, others=others)


def time_product(product: Callable[[], torch.Tensor], repeats: int = PEAK_REPEATS) -> float:
    """Best seconds of ``repeats`` calls of ``product`` after one warm-up, under inference mode."""
    with torch.inference_mode():
        product()
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            product()
            best = min(best, time.perf_counter() - start)
    return best


def share_of_peak(macs: int, seconds: float, peak: Peak) -> float | None:
    """(macs / seconds) / peak as a fraction (1.0 = the measured matmul peak); None without a peak."""
    if peak.gmacs is None or seconds <= 0:
        return None
    return macs / seconds / 1e9 / peak.gmacs
