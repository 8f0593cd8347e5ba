"""precision auto: the choice from simulated CPU flags, the override, and the cpuinfo parser."""

import pytest

from ccnext_core.runtime.hardware import (
    NATIVE_BF16_ENV,
    CpuInfo,
    UnsupportedPrecisionError,
    choose_precision,
    cpu_info,
    ensure_runs,
    read_cpuinfo,
)

SKYLAKE = CpuInfo(model="Intel(R) Xeon(R) Processor @ 2.00GHz",
                  flags=frozenset({"avx2", "avx512f", "avx512bw", "avx512vl"}), capability="AVX512",
                  torch_native_bf16=False)
SAPPHIRE_RAPIDS = CpuInfo(model="Intel(R) Xeon(R) Platinum 8480+", capability="AVX512",
                          flags=frozenset({"avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16"}))
COOPER_LAKE = CpuInfo(flags=frozenset({"avx512f", "avx512_bf16"}))
AVX2_ONLY = CpuInfo(flags=frozenset({"avx2"}), capability="AVX2")


@pytest.mark.parametrize("cpu, precision", [(SKYLAKE, "fp32"), (AVX2_ONLY, "fp32"),
                                            (SAPPHIRE_RAPIDS, "bf16"), (COOPER_LAKE, "bf16")])
def test_auto_fuses_bf16_only_where_bf16_is_native(cpu, precision):
    choice = choose_precision("auto", "cpu", cpu)
    assert (choice.precision, choice.fused) == (precision, True)
    assert choice.describe().startswith(f"precision auto -> {precision} fused fast path")


def test_torch_probe_counts_as_native_and_override_wins():
    assert CpuInfo(torch_native_bf16=True).native_bf16
    amx_off = CpuInfo(flags=SAPPHIRE_RAPIDS.flags, override=False)
    assert choose_precision("auto", "cpu", amx_off).precision == "fp32"
    assert choose_precision("auto", "cpu", CpuInfo(flags=SKYLAKE.flags, override=True)).precision == "bf16"


def test_auto_without_onednn_and_on_cuda():
    assert choose_precision("auto", "cpu", SAPPHIRE_RAPIDS, onednn=False).precision == "fp32"
    cuda = choose_precision("auto", "cuda", SKYLAKE)
    assert (cuda.precision, cuda.fused) == ("fp16", False)


@pytest.mark.parametrize("requested, device, fused", [("fp32", "cpu", False), ("bf16", "cpu", True),
                                                      ("bf16", "cuda", False), ("fp16", "cuda", False)])
def test_explicit_precisions_keep_their_meaning(requested, device, fused):
    choice = choose_precision(requested, device, SKYLAKE)
    assert (choice.precision, choice.fused) == (requested, fused)


def test_read_cpuinfo_and_override_parsing(tmp_path, monkeypatch):
    text = "processor\t: 0\nmodel name\t: Test  CPU\nflags\t\t: fpu avx2 avx512f amx_bf16\n\nprocessor\t: 1\n"
    path = tmp_path / "cpuinfo"
    path.write_text(text)
    assert read_cpuinfo(str(path)) == ("Test CPU", frozenset({"fpu", "avx2", "avx512f", "amx_bf16"}))
    assert read_cpuinfo(str(tmp_path / "absent")) == ("unknown", frozenset())
    assert cpu_info({NATIVE_BF16_ENV: "0"}).override is False
    assert cpu_info({NATIVE_BF16_ENV: "1"}).native_bf16
    with pytest.raises(ValueError, match=NATIVE_BF16_ENV):
        cpu_info({NATIVE_BF16_ENV: "maybe"})
    described = cpu_info({}).describe()
    assert described.startswith("CPU ") and "native bf16" in described


AVX2_UNDER_TORCH = CpuInfo(flags=frozenset({"avx2"}), capability="AVX2", torch_native_bf16=False,
                           onednn_bf16=False)


def test_can_run_is_separate_from_is_fast():
    assert CpuInfo().bf16_runs and CpuInfo(onednn_bf16=True).bf16_runs  # unprobed: assumed to run
    assert not AVX2_UNDER_TORCH.bf16_runs
    assert CpuInfo(onednn_bf16=True).bf16_missing() == ""
    missing = AVX2_UNDER_TORCH.bf16_missing()
    assert "_is_mkldnn_bf16_supported() is False" in missing and "torch capability AVX2" in missing
    assert "bf16 runs no" in AVX2_UNDER_TORCH.describe() and "bf16 runs yes" in SKYLAKE.describe()
    # Flags (or the override) saying "fast" never make bf16 runnable where torch's probe says it is not:
    # e.g. an AMX host's /proc/cpuinfo read under an emulated AVX2 CPU.
    for fast_but_not_running in (CpuInfo(flags=SAPPHIRE_RAPIDS.flags, onednn_bf16=False),
                                 CpuInfo(override=True, onednn_bf16=False)):
        choice = choose_precision("auto", "cpu", fast_but_not_running)
        assert (choice.precision, choice.fused) == ("fp32", True)
        assert "torch cannot run bf16" in choice.reason


def test_explicit_bf16_that_cannot_run_is_refused_with_the_fix():
    choice = choose_precision("bf16", "cpu", AVX2_UNDER_TORCH)
    with pytest.raises(UnsupportedPrecisionError) as raised:
        ensure_runs(choice, AVX2_UNDER_TORCH)
    message = str(raised.value)
    assert len(message.splitlines()) == 1 and message.startswith("precision bf16 cannot run here: ")
    assert "_is_mkldnn_bf16_supported" in message and message.endswith("use precision auto or fp32")
    for requested, device in (("auto", "cpu"), ("fp32", "cpu"), ("bf16", "cuda")):  # CUDA bf16: autocast
        ensure_runs(choose_precision(requested, device, AVX2_UNDER_TORCH), AVX2_UNDER_TORCH)
    ensure_runs(choose_precision("bf16", "cpu", SAPPHIRE_RAPIDS), SAPPHIRE_RAPIDS)


@pytest.mark.parametrize("probe, dtype", [(True, "bfloat16"), (False, "float32"), (None, "bfloat16")])
def test_fused_dtype_follows_torchs_probe(monkeypatch, probe, dtype):
    torch = pytest.importorskip("torch")
    from ccnext_core.model import fastpath
    from ccnext_core.runtime import hardware

    monkeypatch.setattr(fastpath, "probe_onednn_bf16", lambda: probe)
    assert fastpath.fused_dtype_that_runs() == getattr(torch, dtype)
    assert hardware.cpu_info({}).onednn_bf16 is probe


def test_cpu_info_asks_torch_itself():
    torch = pytest.importorskip("torch")
    onednn = torch.backends.mkldnn.is_available()
    expected = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()) if onednn else None
    assert cpu_info({}).onednn_bf16 is expected
