"""Which arithmetic the CCNeXt backend runs on this machine (``precision: auto``), and which it can run.

Two separate questions. *Can* this torch run the fused bf16 path at all: its oneDNN kernels need bf16
support that torch probes itself (``torch.ops.mkldnn._is_mkldnn_bf16_supported()``, from CPUID; on x86
AVX512BW/VL/DQ or AVX-NE-CONVERT). An AVX2-only CPU (AMD Zen 1-3, Intel before Ice Lake client) cannot:
there ``precision: bf16`` is refused at start (``ensure_runs``) and ``auto`` never picks it. *Is* it fast:
the fused bf16 fast path is only fast where the CPU computes bf16 natively (AMX-BF16 or AVX512-BF16).
Elsewhere oneDNN emulates bf16 and the bf16 path is *slower* than the faithful fp32 network (measured
on a Skylake-SP class Xeon, issue 10: 1129-1219 ms vs 665-689 ms at 640x192), so ``auto`` picks the
fused fp32 path there. On CUDA ``auto`` is fp16 autocast.

``cpu_info()`` reads the CPU model and flags from /proc/cpuinfo and asks torch's cpuinfo probes
(the ISA torch's kernels and oneDNN dispatch to). ``choose_precision`` is a pure function of a
``CpuInfo``, so tests simulate any CPU. The environment variable ``CCNEXT_NATIVE_BF16`` (``1`` or
``0``) overrides the "fast" detection, for a CPU the probes misjudge; it never makes bf16 runnable.

The flags are x86 names and are read on x86 only: elsewhere, and under qemu-user where /proc/cpuinfo
is the host's, they would describe another CPU (an AMX host would make an emulated aarch64 pick bf16),
so there the model is the machine name (e.g. "aarch64") and only torch's probes count.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from typing import TYPE_CHECKING

from ccnext_core.errors import CCNeXtError

if TYPE_CHECKING:
    pass

NATIVE_BF16_ENV = "CCNEXT_NATIVE_BF16"
NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
X86_MACHINES = ("x86_64", "amd64", "i386", "i686")
ISA_FLAGS = ("avx2", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16",
             "amx_int8")


class UnsupportedPrecisionError(CCNeXtError, ValueError):
    """The precision asked for cannot run on this CPU with this torch (a configuration error)."""


@dataclass(frozen=True)
class CpuInfo:
    """model: /proc/cpuinfo "model name" ("unknown" if unreadable); flags: its ISA flags of interest;
    capability: ``torch.backends.cpu.get_cpu_capability()`` (e.g. "AVX512"); torch_native_bf16: torch's
    own probe (AVX512-BF16 or AMX tiles), None where torch lacks it; onednn_bf16: torch's probe of
    whether its oneDNN can run bf16 kernels at all (``model.fastpath.probe_onednn_bf16``), None where not
    probed or torch has no oneDNN; override: CCNEXT_NATIVE_BF16 as True/False, None when unset."""

    model: str = "unknown"
    flags: frozenset[str] = frozenset()
    capability: str = "unknown"
    torch_native_bf16: bool | None = None
    override: bool | None = None
    onednn_bf16: bool | None = None

    @property
    def bf16_runs(self) -> bool:
        """True unless torch's probe says its oneDNN cannot run bf16 here (then the fused bf16 path
        fails inside torch). Without oneDNN the fused path runs plain ops, which run bf16 anywhere."""
        return self.onednn_bf16 is not False

    def bf16_missing(self) -> str:
        """Why the fused bf16 path cannot run here ("" where it can): the capability torch lacks."""
        if self.bf16_runs:
            return ""
        probe = "torch.ops.mkldnn._is_mkldnn_bf16_supported()"
        return (f"torch's oneDNN has no bf16 support on this CPU ({probe} is False; torch capability "
                f"{self.capability}; x86 needs AVX512BW/VL/DQ or AVX-NE-CONVERT, ARM64 the BF16 extension)")

    @property
    def native_bf16(self) -> bool:
        """True where bf16 matmuls/convolutions run natively (the override wins when set)."""
        if self.override is not None:
            return self.override
        return bool(self.torch_native_bf16) or any(f in self.flags for f in NATIVE_BF16_FLAGS)

    def describe(self) -> str:
        isa = " ".join(f for f in ISA_FLAGS if f in self.flags) or "none of " + "/".join(ISA_FLAGS[:2])
        source = f"{NATIVE_BF16_ENV}={int(self.override)}" if self.override is not None else "detected"
        return (f"CPU {self.model}; ISA {isa}; torch capability {self.capability}; "
                f"native bf16 {'yes' if self.native_bf16 else 'no'} ({source}); "
                f"bf16 runs {'yes' if self.bf16_runs else 'no'}")


@dataclass(frozen=True)
class PrecisionChoice:
    """What the backend runs. requested: the parameter value; precision: "fp32" | "bf16" | "fp16";
    fused: True for the fused CPU copy (network.fast_inference_copy), False for the faithful modules
    (under autocast when precision is not fp32); reason: one line for the start-up log."""

    requested: str
    precision: str
    fused: bool
    reason: str

    def describe(self) -> str:
        path = "fused fast path" if self.fused else ("faithful network" if self.precision == "fp32"
                                                     else "autocast")
        return f"precision {self.requested} -> {self.precision} {path} ({self.reason})"


def _parse_override(value: str | None) -> bool | None:
    if value is None or value.strip() == "":
        return None
    text = value.strip().lower()
    if text in ("1", "true", "yes"):
        return True
    if text in ("0", "false", "no"):
        return False
    raise ValueError(f"{NATIVE_BF16_ENV} must be 1 or 0, got {value!r}")


def read_cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str, frozenset[str]]:
    """(model name, flags) of the first processor in ``path``; ("unknown", empty) where unreadable."""
    model, flags = "unknown", frozenset()
    try:
        with open(path) as cpuinfo:
            for line in cpuinfo:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model == "unknown":
                    model = " ".join(value.split())
                elif key == "flags" and not flags:
                    flags = frozenset(value.split())
                if model != "unknown" and flags:
                    break
    except OSError:
        pass
    return model, flags


def cpu_info(environ: dict | None = None) -> CpuInfo:
    """This machine's CpuInfo (see module docstring); ValueError for a malformed override."""
    import torch

    from ccnext_core.model import fastpath

    machine = platform.machine()
    model, flags = read_cpuinfo() if machine.lower() in X86_MACHINES else (machine or "unknown", frozenset())
    native = None
    names = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    probes = [getattr(torch.cpu, name, None) for name in names]
    if all(callable(p) for p in probes):
        native = any(bool(p()) for p in probes)
    env = os.environ if environ is None else environ
    return CpuInfo(model=model, flags=frozenset(f for f in flags if f in ISA_FLAGS),
                   capability=torch.backends.cpu.get_cpu_capability(), torch_native_bf16=native,
                   override=_parse_override(env.get(NATIVE_BF16_ENV)),
                   onednn_bf16=fastpath.probe_onednn_bf16())


def choose_precision(requested: str, device: str, cpu: CpuInfo, onednn: bool = True) -> PrecisionChoice:
    """Resolve the ``precision`` parameter for ``device`` ("cpu" | "cuda", already resolved).

    fp32 stays the faithful network and bf16 the fused bf16 copy on the CPU (what they always were;
    ``ensure_runs`` refuses the latter where it cannot run); auto: CUDA -> fp16 autocast; CPU with
    native bf16, oneDNN and bf16 that runs -> fused bf16; else fused fp32.
    """
    if requested != "auto":
        fused = device == "cpu" and requested == "bf16"
        return PrecisionChoice(requested, requested, fused, "as configured")
    if device == "cuda":
        return PrecisionChoice(requested, "fp16", False, "CUDA device")
    if cpu.native_bf16 and onednn and cpu.bf16_runs:
        return PrecisionChoice(requested, "bf16", True, "the CPU computes bf16 natively")
    if not onednn:
        why = "torch has no oneDNN"
    elif not cpu.bf16_runs:
        why = "torch cannot run bf16 on this CPU"
    else:
        why = "no native bf16 on this CPU (bf16 would be emulated, slower than fp32)"
    return PrecisionChoice(requested, "fp32", True, why)


def ensure_runs(choice: PrecisionChoice, cpu: CpuInfo) -> None:
    """Raise UnsupportedPrecisionError (one line: the missing capability and the fix) where ``choice``
    is the fused bf16 path and torch cannot run it on this CPU, so it fails at start, not every frame."""
    if choice.fused and choice.precision == "bf16" and not cpu.bf16_runs:
        raise UnsupportedPrecisionError(f"precision {choice.requested} cannot run here: "
                                        f"{cpu.bf16_missing()}; use precision auto or fp32")
