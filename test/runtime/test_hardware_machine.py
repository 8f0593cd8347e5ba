"""cpu_info reads /proc/cpuinfo's x86 flags on x86 only: under qemu-user /proc/cpuinfo is the host's,
so an emulated aarch64 on an AMX host must not believe it has AMX (and pick the bf16 fused path)."""

from __future__ import annotations

from ccnext_core.runtime import hardware

AMX_HOST = ("Intel(R) Xeon(R) Platinum 8480+", frozenset({"avx2", "avx512f", "amx_tile", "amx_bf16"}))


def test_host_flags_are_ignored_off_x86(monkeypatch):
    monkeypatch.setattr(hardware, "read_cpuinfo", lambda path="/proc/cpuinfo": AMX_HOST)
    monkeypatch.setattr("platform.machine", lambda: "aarch64")
    cpu = hardware.cpu_info(environ={})
    assert cpu.model == "aarch64" and cpu.flags == frozenset()
    assert cpu.native_bf16 is bool(cpu.torch_native_bf16)
    if not cpu.native_bf16:
        assert hardware.choose_precision("auto", "cpu", cpu).precision == "fp32"


def test_x86_reads_the_flags(monkeypatch):
    monkeypatch.setattr(hardware, "read_cpuinfo", lambda path="/proc/cpuinfo": AMX_HOST)
    monkeypatch.setattr("platform.machine", lambda: "x86_64")
    cpu = hardware.cpu_info(environ={})
    assert cpu.model == AMX_HOST[0] and "amx_bf16" in cpu.flags and cpu.native_bf16
