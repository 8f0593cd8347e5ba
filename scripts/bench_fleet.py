#!/usr/bin/env python3
"""Throughput of `ccnext-bag process` over a fleet: serial vs --jobs 2 vs --ray (local), Ray's
start-up and per-task overhead, and the time to resume after the driver was killed half-way.

    .venv/bin/python scripts/bench_fleet.py [--copies 8] [--long-seconds 60] [--rounds 1]

Inputs: ``--copies`` copies of bags/synthetic_stereo (20 pairs of 640x192 each) plus one generated
bag of ``--long-seconds`` s (1 Hz, 256x96). Every mode runs the same CLI in a subprocess (sgbm,
bags/synthetic_stereo.params.yaml, depth + disparity outputs), the modes interleaved round by
round so that they share the machine's load; the load average is printed beside each run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "synthetic_stereo"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
CLI = [sys.executable, "-m", "ccnext_ros.bag.cli", "process"]


def load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def make_inputs(root: Path, copies: int, long_seconds: int) -> Path:
    from ccnext_core.scenes.sample import SceneConfig, write_sample_bag

    inputs = root / "inputs"
    for i in range(copies):
        shutil.copytree(SAMPLE, inputs / f"sample_{i}")
    scene = SceneConfig(width=256, height=96, fx=144.3, fy=144.3, cx=127.5, cy=47.5, frames=long_seconds,
                        rate_hz=1.0, supersample=1)
    write_sample_bag(inputs / "long", scene)
    return inputs


def run(inputs: Path, out: Path, extra: list[str]) -> tuple[float, int]:
    """Wall seconds of one CLI run and the pairs it wrote (from its manifest)."""
    if out.exists():
        shutil.rmtree(out)
    start = time.perf_counter()
    result = subprocess.run([*CLI, str(inputs), "-o", str(out), "--params-file", str(PARAMS),
                             "--outputs", "depth,disparity", "--quiet", *extra],
                            capture_output=True, text=True)
    wall = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"error: {' '.join(extra) or 'serial'} failed: {result.stderr.strip()[-400:]}")
    pairs = sum(json.loads(line)["pairs_out"] for line in (out / "manifest.jsonl").open())
    return wall, pairs


def ray_overhead(tasks: int = 20) -> tuple[float, float]:
    """(seconds of ray.init for a local 2-CPU instance, median ms of one no-op task round trip)."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import logging

    import ray

    start = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
    startup = time.perf_counter() - start

    @ray.remote(num_cpus=1)
    def nothing(settings: object) -> None:
        return None

    settings = ray.put({"values": {}})
    ray.get([nothing.remote(settings) for _ in range(4)])   # workers started
    rounds = []
    for _ in range(tasks):
        begin = time.perf_counter()
        ray.get(nothing.remote(settings))
        rounds.append(time.perf_counter() - begin)
    ray.shutdown()
    return startup, 1e3 * statistics.median(rounds)


def resume(inputs: Path, out: Path, total: int) -> tuple[int, int, float, float]:
    """Kill the driver (SIGKILL) once half the inputs are in the manifest, rerun; returns (inputs
    finished before the kill, inputs the rerun redid, seconds to the kill, rerun seconds)."""
    if out.exists():
        shutil.rmtree(out)
    args = [*CLI, str(inputs), "-o", str(out), "--params-file", str(PARAMS), "--outputs", "depth,disparity",
            "--quiet", "--jobs", "2"]
    manifest = out / "manifest.jsonl"
    start = time.perf_counter()
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not (manifest.exists() and manifest.read_text().count("\n") >= total // 2):
        if process.poll() is not None:
            raise SystemExit("error: the run finished before half-way")
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    killed_at = time.perf_counter() - start
    done = manifest.read_text().count("\n")
    start = time.perf_counter()
    result = subprocess.run(args, capture_output=True, text=True)
    rerun = time.perf_counter() - start
    redone = sum(line.split()[-1] == "ok" for line in result.stdout.splitlines()[1:total + 1])
    return done, redone, killed_at, rerun


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=8)
    parser.add_argument("--long-seconds", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    print(f"CPU: {read_cpuinfo()[0]}, {len(os.sched_getaffinity(0))} cores; load average at start {load()}")
    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as tmp:
        root = Path(tmp)
        inputs = make_inputs(root, args.copies, args.long_seconds)
        total = args.copies + 1
        modes = {"serial": [], "--jobs 2": ["--jobs", "2"], "--ray (local, 2 CPUs)": ["--ray", "--jobs", "2"]}
        walls: dict[str, list[float]] = {name: [] for name in modes}
        for round_ in range(args.rounds):
            for name, extra in modes.items():
                wall, pairs = run(inputs, root / "out", extra)
                walls[name].append(wall)
                print(f"round {round_ + 1} {name:<22} {wall:7.1f} s  {pairs / wall:6.2f} pairs/s  "
                      f"({pairs} pairs; load {load()})", flush=True)
        serial = statistics.median(walls["serial"])
        for name in modes:
            wall = statistics.median(walls[name])
            print(f"{name:<22} median {wall:7.1f} s  speed-up vs serial {serial / wall:4.2f}x")
        startup, per_task = ray_overhead()
        print(f"ray: local instance start-up {startup:.1f} s, per-task round trip {per_task:.1f} ms "
              f"(no-op task; load {load()})")
        done, redone, killed_at, rerun = resume(inputs, root / "resume", total)
        print(f"resume: driver killed at {killed_at:.1f} s with {done}/{total} inputs in the manifest; "
              f"the rerun redid {redone} inputs in {rerun:.1f} s (load {load()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
