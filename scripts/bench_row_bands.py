#!/usr/bin/env python3
"""The fused fp32 network with its MLPs (stem and ConvNeXt blocks) in row bands sized to the L2 cache (the
default, fastpath.CHUNK_HIDDEN_BYTES) against the same network on whole maps, interleaved in one process so
that load hits both alike. Prints the CPU, the load, medians per pair, their ratio (and its spread by round).

    python scripts/bench_row_bands.py --sizes 640x192,1280x384 --threads 1,2 --runs 8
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
from ccnext_core.model.network import fast_inference_copy  # noqa: E402
from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

WHOLE_MAPS = 1 << 62   # a band larger than any map: every MLP on its whole map


def _timed(model: torch.nn.Module, band_bytes: int, left: torch.Tensor, right: torch.Tensor) -> float:
    fastpath.CHUNK_HIDDEN_BYTES = band_bytes
    return time_call(model, left, right)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="640x192,1280x384")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--runs", type=int, default=8)
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")
    bands = fastpath.CHUNK_HIDDEN_BYTES
    faithful, _ = build_paths(None)
    model = fast_inference_copy(faithful, torch.float32)
    print(f"CPU {read_cpuinfo()[0]!r}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} "
          f"at start; bands of {bands >> 20} MiB of hidden map")
    print("| size | threads | whole maps | row bands | ratio (by round) | max abs sigma diff |")
    print("|---|---|---|---|---|---|")
    try:
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            for width, height in parse_sizes(args.sizes):
                left, right = (to_tensor(v) for v in stereo_pair(width, height))
                whole, banded = [], []
                with torch.inference_mode():
                    for band_bytes in (WHOLE_MAPS, bands):   # warm-up: packs each form's weights
                        _timed(model, band_bytes, left, right)
                    for _ in range(args.runs):
                        whole.append(_timed(model, WHOLE_MAPS, left, right))
                        banded.append(_timed(model, bands, left, right))
                    fastpath.CHUNK_HIDDEN_BYTES = WHOLE_MAPS
                    a = model(left, right)
                    fastpath.CHUNK_HIDDEN_BYTES = bands
                    b = model(left, right)
                diff = max((a[s] - b[s]).abs().max().item() for s in a)
                ratios = sorted(w / r for w, r in zip(whole, banded, strict=True))
                w, r = statistics.median(whole), statistics.median(banded)
                print(f"| {width}x{height} | {threads} | {1e3 * w:.0f} ms | {1e3 * r:.0f} ms | {w / r:.2f}x "
                      f"({ratios[0]:.2f}-{ratios[-1]:.2f}) | {diff:.1e} |", flush=True)
    finally:
        fastpath.CHUNK_HIDDEN_BYTES = bands
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
