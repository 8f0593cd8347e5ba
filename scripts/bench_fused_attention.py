#!/usr/bin/env python3
"""The fused fp32 network with its cross-attention on oneDNN (1x1 convolutions, the default) against the
same network with the attention's projections as torch matmuls (the form before issue 24), interleaved in
one process so that load hits both alike. Prints the CPU, the load, medians per pair and their ratio.

    python scripts/bench_fused_attention.py --sizes 640x192,1280x384 --threads 1,2 --runs 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from ccnext_core.cli import parse_sizes  # noqa: E402
from ccnext_core.evaluation.bench import build_paths, stereo_pair, time_call, to_tensor  # noqa: E402
from ccnext_core.model import fastpath  # noqa: E402
from ccnext_core.model.attention import fused_stacked_attention  # noqa: E402
from ccnext_core.model.network import fast_inference_copy  # noqa: E402
from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402


def _matmul_form(module: fastpath.FusedCrossAttention):
    """``module``'s attention computed by attention.fused_stacked_attention (torch matmuls)."""
    return lambda x, radius: fused_stacked_attention(x, tuple(module.weights), radius, module.tile)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="640x192,1280x384")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--runs", type=int, default=10)
    args = parser.parse_args(argv)
    faithful, _ = build_paths(None)
    onednn = fast_inference_copy(faithful, torch.float32)
    matmul = fast_inference_copy(faithful, torch.float32)
    for module in matmul.modules():
        if isinstance(module, fastpath.FusedCrossAttention):
            module._onednn_stacked = _matmul_form(module)
    print(f"CPU {read_cpuinfo()[0]!r}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} "
          "at start")
    print("| size | threads | attention as torch matmuls | attention on oneDNN | ratio "
          "| max abs sigma diff |")
    print("|---|---|---|---|---|---|")
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for width, height in parse_sizes(args.sizes):
            left, right = (to_tensor(v) for v in stereo_pair(width, height))
            times: dict[str, list[float]] = {"matmul": [], "onednn": []}
            with torch.inference_mode():
                for model in (matmul, onednn):
                    model(left, right)
                for _ in range(args.runs):
                    times["matmul"].append(time_call(matmul, left, right))
                    times["onednn"].append(time_call(onednn, left, right))
                a, b = matmul(left, right), onednn(left, right)
            diff = max((a[s] - b[s]).abs().max().item() for s in a)
            m, o = (statistics.median(times[k]) for k in ("matmul", "onednn"))
            print(f"| {width}x{height} | {threads} | {1e3 * m:.0f} ms | {1e3 * o:.0f} ms | {m / o:.2f}x | "
                  f"{diff:.1e} |", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
