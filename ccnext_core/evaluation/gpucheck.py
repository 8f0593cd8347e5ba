"""GPU check (run by scripts/gpu_check.sh): every GPU runtime against the CPU fp32 network, and latency.

    python -m ccnext_core.evaluation.gpucheck [--sizes 640x192,1280x384] [--runs 10] [--no-onnx] [--allow-cpu]

Random weights (every parameter and BN statistic randomised, like ``ccnext-bench``). For each size:
the CPU fp32 network gives the reference scale-0 sigmoid; on the CUDA device it times torch fp32,
torch fp16 and bf16 autocast (``precision`` fp32 / fp16 / bf16 of the ccnext backend) and ONNX Runtime
with the CUDA / TensorRT execution providers when the installed onnxruntime has them; each output must
be within ``TOLERANCE`` of the reference (max |sigma difference|). Prints one table per size and exits
0 when all pass, 1 when one fails, 3 when torch sees no CUDA device (``--allow-cpu`` runs the same
checks on the CPU instead: for testing this script without a GPU).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from collections.abc import Callable

import torch

TOLERANCE = 1e-2
NO_DEVICE = 3


def _timed(call: Callable[[], torch.Tensor], runs: int, device: str) -> tuple[float, torch.Tensor]:
    """(median seconds, last output) over ``runs`` calls after two warm-ups, synchronised on CUDA."""
    def sync() -> None:
        if device == "cuda":
            torch.cuda.synchronize()

    for _ in range(2):
        out = call()
    sync()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        out = call()
        sync()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def _torch_paths(model: torch.nn.Module, left: torch.Tensor, right: torch.Tensor,
                 device: str) -> dict[str, Callable[[], torch.Tensor]]:
    def run(dtype: torch.dtype | None) -> Callable[[], torch.Tensor]:
        def call() -> torch.Tensor:
            with torch.inference_mode(), torch.autocast(device, dtype=dtype or torch.float32,
                                                        enabled=dtype is not None):
                return model(left, right)[0].float()
        return call

    paths = {"torch fp32": run(None), "torch bf16 autocast": run(torch.bfloat16)}
    if device == "cuda":
        paths["torch fp16 autocast"] = run(torch.float16)
    return paths


def _onnx_paths(model: torch.nn.Module, width: int, height: int, left: torch.Tensor, right: torch.Tensor,
                device: str) -> tuple[dict[str, Callable[[], torch.Tensor]], list[str]]:
    from ccnext_core.errors import CCNeXtError
    from ccnext_core.runtime.exported import build_exported, installed

    if not installed("onnxruntime"):
        return {}, ["onnxruntime: not installed"]
    try:
        runner = build_exported("onnxruntime", model, width, height, device)
    except CCNeXtError as err:
        return {}, [f"onnxruntime: {err}"]
    left_cpu, right_cpu = left.cpu(), right.cpu()
    label = "onnxruntime " + "+".join(p.replace("ExecutionProvider", "") for p in runner.providers)
    return {label: lambda: runner(left_cpu, right_cpu)[0]}, []


def check(sizes: list[tuple[int, int]], runs: int, onnx: bool, device: str) -> bool:
    """Print the tables; True when every path is within TOLERANCE of the CPU fp32 reference."""
    from ccnext_core.model.network import CCNeXt

    from .bench import randomise_parameters, stereo_pair, to_tensor

    reference = randomise_parameters(CCNeXt(), seed=0).eval()
    model = copy.deepcopy(reference).to(device)
    name = torch.cuda.get_device_name() if device == "cuda" else "CPU (--allow-cpu)"
    print(f"device {device}: {name}; torch {torch.__version__}; tolerance {TOLERANCE} on sigma (scale 0)")
    passed = True
    for width, height in sizes:
        left_cpu, right_cpu = (to_tensor(v) for v in stereo_pair(width, height))
        with torch.inference_mode():
            want = reference(left_cpu, right_cpu)[0]
        left, right = left_cpu.to(device), right_cpu.to(device)
        paths = _torch_paths(model, left, right, device)
        notes: list[str] = []
        if onnx:
            extra, notes = _onnx_paths(reference, width, height, left, right, device)
            paths.update(extra)
        print(f"\n{width}x{height}, {runs} runs after 2 warm-ups, median")
        print("| path | median ms | fps | max abs sigma diff vs CPU fp32 | result |")
        print("|---|---|---|---|---|")
        for label, call in paths.items():
            median, out = _timed(call, runs, device)
            diff = (out.float().cpu() - want).abs().max().item()
            ok = diff <= TOLERANCE
            passed &= ok
            verdict = "PASS" if ok else "FAIL"
            print(f"| {label} | {median * 1e3:.1f} | {1 / median:.1f} | {diff:.2e} | {verdict} |")
        for note in notes:
            print(f"  left out: {note}")
    return passed


def main(argv: list[str] | None = None) -> int:
    from ccnext_core.cli import parse_sizes

    parser = argparse.ArgumentParser(prog="gpu_check", description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="640x192,1280x384")
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--no-onnx", dest="onnx", action="store_false", help="skip ONNX Runtime")
    parser.add_argument("--allow-cpu", action="store_true",
                        help="run on the CPU when there is no CUDA device (tests this script)")
    args = parser.parse_args(argv)
    try:
        sizes = parse_sizes(args.sizes)
        if args.runs < 1:
            raise ValueError("--runs must be >= 1")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if torch.cuda.is_available():
        device = "cuda"
    elif args.allow_cpu:
        device = "cpu"
    else:
        print(f"error: torch {torch.__version__} sees no CUDA device (a CPU-only build, or no GPU/driver); "
              "install a CUDA build of torch and rerun", file=sys.stderr)
        return NO_DEVICE
    from ccnext_core.errors import CCNeXtError

    try:
        return 0 if check(sizes, args.runs, args.onnx, device) else 1
    except CCNeXtError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
