#!/usr/bin/env python3
"""Forwards with glibc's malloc as it starts against ``runtime.memory.retain_freed_memory`` (freed blocks
kept in the heap for the next forward): two worker processes with the same network and pair, driven in
alternation round by round, so that load hits both alike (the setting is process-wide and cannot be
undone, hence two processes). Prints the CPU, the load, median ms and minor page faults per forward, the
ratio (and its spread by round) and whether the two gave the same disparity.

    python scripts/bench_freed_memory.py --sizes 640x192,1280x384 --threads 1,2 --paths fp32,faithful
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import statistics
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ccnext_core.cli import parse_sizes  # noqa: E402
from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

PATHS = ("fp32", "bf16", "faithful")


def _worker(connection: Connection, retain: bool, path: str, threads: int) -> None:
    """Build the network, then answer ("forward", width, height) with (seconds, minor faults, sigma_0 sum)
    until ("stop",)."""
    from ccnext_core.runtime.memory import retain_freed_memory

    retained = retain_freed_memory() if retain else False
    import torch

    from ccnext_core.evaluation.bench import build_paths, stereo_pair, to_tensor
    from ccnext_core.model.network import fast_inference_copy

    torch.set_num_threads(threads)
    faithful, _ = build_paths(None)
    model = faithful if path == "faithful" else fast_inference_copy(
        faithful, torch.bfloat16 if path == "bf16" else torch.float32)
    connection.send(retained)
    pairs: dict[tuple[int, int], tuple] = {}
    while (message := connection.recv())[0] == "forward":
        size = message[1:]
        if size not in pairs:
            pairs[size] = tuple(to_tensor(v) for v in stereo_pair(*size))
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        with torch.inference_mode():
            start = time.perf_counter()
            out = model(*pairs[size])
            seconds = time.perf_counter() - start
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        connection.send((seconds, faults, float(out[0].double().sum())))


def _start(retain: bool, path: str, threads: int):
    parent, child = multiprocessing.get_context("spawn").Pipe()
    process = multiprocessing.get_context("spawn").Process(target=_worker,
                                                           args=(child, retain, path, threads))
    process.start()
    return process, parent, parent.recv()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="640x192,1280x384")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--paths", default="fp32", help=f"comma list of {', '.join(PATHS)}")
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        sizes = parse_sizes(args.sizes)
        threads = [int(t) for t in args.threads.split(",")]
    except ValueError as err:
        parser.error(str(err))
    paths = args.paths.split(",")
    if bad := [p for p in paths if p not in PATHS]:
        parser.error(f"--paths: unknown {', '.join(bad)} (known: {', '.join(PATHS)})")
    if args.runs < 1 or args.warmup < 0 or any(t < 1 for t in threads):
        parser.error("--runs and --threads must be >= 1, --warmup >= 0")
    print(f"CPU {read_cpuinfo()[0]!r}, {os.cpu_count()} cores; "
          f"load average {os.getloadavg()[0]:.2f} at start")
    print("| path | size | threads | glibc as it starts | retained | ratio (by round) | faults per forward "
          "(as it starts / retained) | same disparity |")
    print("|---|---|---|---|---|---|---|---|")
    for path in paths:
        for count in threads:
            workers = [_start(retain, path, count) for retain in (False, True)]
            if not workers[1][2]:
                print(f"| {path} | - | {count} | retain_freed_memory is not available here (not glibc) |")
                for process, connection, _ in workers:
                    connection.send(("stop",))
                    process.join()
                continue
            for width, height in sizes:
                results: list[list[tuple]] = [[], []]
                for round_ in range(args.warmup + args.runs):
                    order = (0, 1) if round_ % 2 == 0 else (1, 0)
                    for index in order:
                        workers[index][1].send(("forward", width, height))
                        answer = workers[index][1].recv()
                        if round_ >= args.warmup:
                            results[index].append(answer)
                start, kept = ([r[0] for r in rs] for rs in results)
                ratios = sorted(a / b for a, b in zip(start, kept, strict=True))
                faults = [statistics.median(r[1] for r in rs) for rs in results]
                same = results[0][-1][2] == results[1][-1][2]
                print(f"| {path} | {width}x{height} | {count} | {1e3 * statistics.median(start):.0f} ms | "
                      f"{1e3 * statistics.median(kept):.0f} ms | "
                      f"{statistics.median(start) / statistics.median(kept):.2f}x "
                      f"({ratios[0]:.2f}-{ratios[-1]:.2f}) "
                      f"| {faults[0]:.0f} / {faults[1]:.0f} | {'yes' if same else 'NO'} |", flush=True)
            for process, connection, _ in workers:
                connection.send(("stop",))
                process.join()
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
