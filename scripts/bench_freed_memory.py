#!/usr/bin/env python3
"""Forwards with glibc's malloc as it starts against ``runtime.memory.retain_freed_memory`` (freed blocks
kept in the heap for the next forward): two worker processes with the same network and pair, driven in
alternation round by round, so that load hits both alike (the setting is process-wide and cannot be
undone, hence two processes). Prints the CPU, the load, median ms and minor page faults per forward, the
ratio (and its spread by round) and whether the two gave the same disparity.

    python scripts/bench_freed_memory.py --sizes 640x192,1280x384 --threads 1,2 --paths fp32,faithful

A worker that fails or ends, no answer within ANSWER_S, or Ctrl-C: one ``error:`` line, exit 1 (130 for
Ctrl-C), and every worker ended.
"""

from __future__ import annotations

import argparse
import multiprocessing
import multiprocessing.connection
import os
import resource
import signal
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ccnext_core.cli import parse_sizes, printable  # noqa: E402
from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

PATHS = ("fp32", "bf16", "faithful")
ANSWER_S = 600.0   # building a network or one forward; the faithful 1280x384 one takes seconds


class WorkerError(RuntimeError):
    """A worker failed, ended or did not answer in time."""


def _worker(connection: multiprocessing.connection.Connection, retain: bool, path: str, threads: int) -> None:
    """Build the network, then answer ("forward", width, height) with (seconds, minor faults, sigma_0 sum)
    until ("stop",); ("error", text) for an exception. Ctrl-C is the parent's to handle (it ends this one)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        _serve(connection, retain, path, threads)
    except (EOFError, BrokenPipeError):   # the parent is gone: nothing to answer
        pass
    except Exception as err:  # noqa: BLE001 - every failure goes back as one line, not a traceback here
        connection.send(("error", f"{type(err).__name__}: {err}"))


def _serve(connection: multiprocessing.connection.Connection, retain: bool, path: str, threads: int) -> None:
    from ccnext_core.runtime.memory import retain_freed_memory

    retained = retain_freed_memory() if retain else False
    import torch

    from ccnext_core.evaluation.bench import build_paths, stereo_pair, to_tensor
    from ccnext_core.model.network import fast_inference_copy

    torch.set_num_threads(threads)
    faithful, _ = build_paths(None)
    model = faithful if path == "faithful" else fast_inference_copy(
        faithful, torch.bfloat16 if path == "bf16" else torch.float32)
    connection.send(("ready", retained))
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
        connection.send(("answer", seconds, faults, float(out[0].double().sum())))


class _Worker:
    """One worker process and the parent's end of its pipe."""

    def __init__(self, retain: bool, path: str, threads: int) -> None:
        context = multiprocessing.get_context("spawn")
        self.name = f"{path} worker ({'retained' if retain else 'glibc as it starts'}, {threads} threads)"
        self.connection, child = context.Pipe()
        self.process = context.Process(target=_worker, args=(child, retain, path, threads), daemon=True)
        self.process.start()
        child.close()   # only the worker's: the parent then sees EOF when the worker ends
        self.retained = self.answer("ready")[0]

    def answer(self, kind: str) -> tuple:
        """The worker's next message of `kind`, without its tag; WorkerError when it fails or ends."""
        try:
            if not self.connection.poll(ANSWER_S):
                raise WorkerError(f"{self.name} did not answer in {ANSWER_S:.0f} s")
            message = self.connection.recv()
        except (EOFError, OSError) as err:
            self.process.join(5)
            raise WorkerError(f"{self.name} ended (exit code {self.process.exitcode})") from err
        if message[0] == "error":
            raise WorkerError(f"{self.name} failed: {message[1]}")
        if message[0] != kind:
            raise WorkerError(f"{self.name} answered {message[0]!r}, not {kind!r}")
        return message[1:]

    def send(self, *message: object) -> None:
        try:
            self.connection.send(message)
        except OSError as err:   # the worker is gone (broken pipe)
            self.process.join(5)
            raise WorkerError(f"{self.name} ended (exit code {self.process.exitcode})") from err

    def end(self) -> None:
        """Stop the worker: asked first, then terminated, then killed."""
        try:
            self.connection.send(("stop",))
        except OSError:
            pass
        self.process.join(5)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.connection.close()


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
    if bad := [f"{w}x{h}" for w, h in sizes if min(w, h) < 64 or w % 32 or h % 32]:
        parser.error(f"--sizes: {', '.join(bad)}: the network takes multiples of 32, at least 64")
    workers: list[_Worker] = []
    try:
        _run(args, sizes, threads, paths, workers)
    except WorkerError as err:
        print(f"error: {printable(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    finally:
        for worker in workers:
            worker.end()
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


def _run(args: argparse.Namespace, sizes: list[tuple[int, int]], threads: list[int], paths: list[str],
         workers: list[_Worker]) -> None:
    """The table; `workers` holds every worker started (the caller ends them, whatever happens)."""
    print(f"CPU {read_cpuinfo()[0]!r}, {os.cpu_count()} cores; load average {os.getloadavg()[0]:.2f} "
          "at start")
    print("| path | size | threads | glibc as it starts | retained | ratio (by round) | faults per forward "
          "(as it starts / retained) | same disparity |")
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for path in paths:
        for count in threads:
            workers[:] = []
            for retain in (False, True):
                workers.append(_Worker(retain, path, count))
            if not workers[1].retained:
                print(f"| {path} | - | {count} | retain_freed_memory is not available here (not glibc) |")
                for worker in workers:
                    worker.end()
                continue
            for width, height in sizes:
                results: list[list[tuple]] = [[], []]
                for round_ in range(args.warmup + args.runs):
                    order = (0, 1) if round_ % 2 == 0 else (1, 0)
                    for index in order:
                        workers[index].send("forward", width, height)
                        answer = workers[index].answer("answer")
                        if round_ >= args.warmup:
                            results[index].append(answer)
                start, kept = ([r[0] for r in rs] for rs in results)
                ratios = sorted(a / b for a, b in zip(start, kept, strict=True))
                faults = [statistics.median(r[1] for r in rs) for rs in results]
                same = results[0][-1][2] == results[1][-1][2]
                ratio = statistics.median(start) / statistics.median(kept)
                print(f"| {path} | {width}x{height} | {count} | {1e3 * statistics.median(start):.0f} ms | "
                      f"{1e3 * statistics.median(kept):.0f} ms | "
                      f"{ratio:.2f}x ({ratios[0]:.2f}-{ratios[-1]:.2f}) "
                      f"| {faults[0]:.0f} / {faults[1]:.0f} | {'yes' if same else 'NO'} |", flush=True)
            for worker in workers:
                worker.end()


if __name__ == "__main__":
    sys.exit(main())
