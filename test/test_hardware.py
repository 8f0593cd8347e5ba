"""precision auto: the choice from simulated CPU flags, the override, and the cpuinfo parser."""

import pytest

from ccnext_core.hardware import NATIVE_BF16_ENV, CpuInfo, choose_precision, cpu_info, read_cpuinfo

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
