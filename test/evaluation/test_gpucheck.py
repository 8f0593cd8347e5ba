"""scripts/gpu_check.sh's Python part without a GPU: argument handling, the no-CUDA exit, the CPU run."""

import pytest
import torch

from ccnext_core.evaluation import gpucheck


def test_bad_arguments_exit_2_with_one_line(capsys):
    assert gpucheck.main(["--sizes", "640by192"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert gpucheck.main(["--runs", "0"]) == 2


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_without_cuda_it_says_so(capsys):
    assert gpucheck.main(["--sizes", "64x64"]) == gpucheck.NO_DEVICE
    assert "sees no CUDA device" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_cpu_fallback_runs_the_checks(capsys):
    torch.set_num_threads(1)
    assert gpucheck.main(["--sizes", "64x64", "--runs", "1", "--no-onnx", "--allow-cpu"]) == 0
    out = capsys.readouterr().out
    assert "| torch fp32 |" in out and "| torch bf16 autocast |" in out and "FAIL" not in out
    assert "| torch fp32 | " in out and "0.00e+00 | PASS" in out  # same weights, same device: identical


@pytest.mark.slow
def test_a_difference_over_the_tolerance_fails(monkeypatch, capsys):
    monkeypatch.setattr(gpucheck, "TOLERANCE", -1.0)  # even an identical output now counts as off
    torch.set_num_threads(1)
    assert gpucheck.check([(64, 64)], runs=1, onnx=False, device="cpu") is False
    assert "FAIL" in capsys.readouterr().out
