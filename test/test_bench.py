"""ccnext-bench smoke tests: the benchmark functions run at a tiny size (no timing assertions)."""

from ccnext_core import bench, hardware


def test_model_benchmark_runs_and_reports(capsys):
    records = bench.bench_model([(128, 64)], runs=1, threads=1, memory=False, runtimes=False)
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


def test_model_benchmark_prints_bf16_as_unsupported_where_it_cannot_run(capsys, monkeypatch):
    monkeypatch.setattr(hardware, "probe_onednn_bf16", lambda: False)  # simulate an AVX2-only CPU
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
