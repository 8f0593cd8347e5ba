"""ccnext-bench smoke tests: the benchmark functions run at a tiny size (no timing assertions)."""

import pytest

from ccnext_core.evaluation import bench
from ccnext_core.model import fastpath
from ccnext_core.runtime import hardware


def test_model_benchmark_runs_and_reports(capsys):
    records = bench.bench_model([(128, 64)], runs=1, threads=1, memory=False, runtimes=False, peak_size=256)
    (record,) = records
    assert record["size"] == "128x64"
    assert record["faithful_median_s"] > 0 and record["fast_median_s"] > 0 and record["sgbm_median_s"] > 0
    assert 0 <= record["sigma_max_abs_diff"] < 0.1
    labels = list(record["paths"])
    assert labels[0].startswith("faithful") and "(auto)" in labels[1]
    timed = {label.split()[2] for label in labels[1:]}
    # Both fused precisions: timed, or bf16 as a row saying why this CPU cannot run it.
    assert timed | {label.split()[2] for label in record["unsupported"]} == {"fp32", "bf16"}
    assert ("bf16" in timed) == hardware.cpu_info().bf16_runs
    fp32 = next(p for label, p in record["paths"].items() if label.startswith("torch fused fp32"))
    assert fp32["sigma_max_abs_diff"] <= 1e-4
    out = capsys.readouterr().out
    assert "max |sigma_fast - sigma_faithful|" in out and "native bf16" in out
    assert out.count("| torch fused ") == 2 and "| SGBM: " in out
    # the roofline columns: every CCNeXt row carries its GMAC/s and its share of its precision's peak
    assert record["gmac"] > 0 and record["peak_gmacs"]["fp32"] > 0
    assert "| GMAC/s | share of peak |" in out and "matmul peak: fp32 " in out
    for label, path in record["paths"].items():
        assert path["gmacs"] == pytest.approx(record["gmac"] / path["median_s"])
        if "fp32" in label.split():
            assert path["share_of_peak"] == pytest.approx(path["gmacs"] / record["peak_gmacs"]["fp32"])
    rows = [line for line in out.splitlines() if line.startswith(("| faithful", "| torch fused"))]
    assert len(rows) == 3 and all(" of fp32 |" in row or "bf16 |" in row for row in rows)


def test_model_benchmark_prints_bf16_as_unsupported_where_it_cannot_run(capsys, monkeypatch):
    monkeypatch.setattr(fastpath, "probe_onednn_bf16", lambda: False)  # simulate an AVX2-only CPU
    (record,) = bench.bench_model([(128, 64)], runs=1, threads=1, memory=False, runtimes=False)
    assert list(record["paths"]) == ["faithful fp32 (dense attn)", "torch fused fp32 (auto)"]
    assert list(record["unsupported"]) == ["torch fused bf16"]
    assert "_is_mkldnn_bf16_supported() is False" in record["unsupported"]["torch fused bf16"]
    out = capsys.readouterr().out
    assert "precision auto -> torch fused fp32" in out and "bf16 runs no" in out
    rows = [line for line in out.splitlines() if line.startswith("| torch fused bf16 |")]
    assert len(rows) == 1 and "| unsupported on this CPU: torch's oneDNN has no bf16 support" in rows[0]


def test_attention_benchmark_runs_and_matches():
    records = bench.bench_attention([32, 64], runs=1, threads=1, height=4)
    assert [r["width"] for r in records] == [32, 64]
    assert [r["radius"] for r in records] == [7, 15]  # int(w * 0.26) - 1
    assert all(r["max_abs_diff"] <= 1e-4 for r in records)


def test_cli_rejects_bad_sizes(capsys):
    assert bench.main(["model", "--sizes", "640by192", "--runs", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")


def test_stereo_pair_is_shifted():
    left, right = bench.stereo_pair(64, 32, shift=8)
    assert left.shape == right.shape == (32, 64, 3)
    assert (left[:, :-8] == right[:, 8:]).all()


def test_attention_mac_count_matches_reference_facts():
    # REFERENCE_FACTS 4: (1,64,144,320) at window 0.26: conv 1.510 G + matmul 3.775 G dense; in-band
    # scores are 45,994 of 102,400 per row, 1.696 G for the four products.
    dense, banded = bench.attention_macs(64, 144, 320, 82)
    projections = 8 * 144 * 320 * 64 * 64
    assert round(projections / 1e9, 3) == 1.510
    assert round((dense - projections) / 1e9, 3) == 3.775
    assert (banded - projections) == 4 * 144 * 45_994 * 64
    assert round((banded - projections) / 1e9, 3) == 1.696


def test_breakdown_parts_add_up_to_the_network(capsys):
    faithful, fast = bench.build_paths(None)
    left, right = (bench.to_tensor(v) for v in bench.stereo_pair(128, 64))
    parts = bench._component_macs(faithful, left, right)
    assert set(parts) == {"stem", "stage 0", "stage 1", "stage 2", "stage 3", "cross-attention", "decoder"}
    assert all(v > 0 for v in parts.values())
    assert sum(parts.values()) == bench.network_macs(faithful, 128, 64)
    peak = bench.matmul_peak("fp32", 128)
    paths = {"faithful": faithful, "fused": fast}
    medians = bench.print_breakdown(faithful, paths, left, right, peak, runs=1)
    assert set(medians["fused"]) >= set(parts) and all(t >= 0 for t in medians["fused"].values())
    out = capsys.readouterr().out
    assert "| part | GMAC | faithful ms | GMAC/s | share | fused ms | GMAC/s | share |" in out
    assert out.count("| stage ") == 4


def test_interleaved_fp32_peak_follows_the_rounds():
    before = {"fp32": bench.Peak("fp32", 10.0, 100), "bf16": bench.Peak("bf16", None, 100, "no kernel")}
    # 100^3 = 1e6 MACs per product: rounds of 1, 2 and 4 ms are 1, 0.5 and 0.25 GMAC/s
    by_median, by_min = bench.interleaved_peaks(before, [0.001, 0.002, 0.004], 100)
    assert by_median["fp32"].gmacs == pytest.approx(0.5) and by_min["fp32"].gmacs == 10.0
    assert by_median["bf16"] is before["bf16"]
    _, share, fields = bench.roofline_cells("torch fused fp32", 0.004, 0.002, 1_000_000, by_median, by_min)
    assert fields["share_of_peak"] == pytest.approx(0.5)  # 0.25 GMAC/s row against the 0.5 median
    assert fields["share_of_peak_min"] == pytest.approx(0.05)  # its best, 0.5, against the best 10
    assert share == "50% (5%) of fp32"


def test_bf16_without_native_support_is_unsupported_not_a_slow_rate(monkeypatch):
    from ccnext_core.runtime import hardware

    class NoBf16:
        def bf16_missing(self):
            return "torch's oneDNN has no bf16 support on this CPU"

    monkeypatch.setattr(hardware, "cpu_info", lambda *a, **k: NoBf16())
    peaks = bench.measure_peaks(64, ("fp32", "bf16"))
    assert peaks["bf16"].gmacs is None and "unsupported on this CPU" in peaks["bf16"].describe()
    assert peaks["fp32"].gmacs > 0


def test_thread_lists_are_parsed_and_bad_ones_refused(capsys):
    assert bench.parse_thread_counts("1,2") == [1, 2] and bench.parse_thread_counts("4") == [4]
    for bad in ("0", "1,x", ""):
        with pytest.raises(ValueError, match="--threads"):
            bench.parse_thread_counts(bad)
    assert bench.main(["model", "--threads", "0,2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --threads") and err.count("\n") == 1
