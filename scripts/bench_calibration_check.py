#!/usr/bin/env python3
"""Cost of the calibration health check at KITTI size (1242x375, KITTI Stereo 2015 pair 000005 from
../shared or --pair-dir): the full check (camera_info checks + feature matches for the rows) when it
is due, and DepthProcessor's test for "not due" that every other pair pays, beside sgbm's time for
the same pair. Medians of alternating rounds; prints the CPU and the load average.

    python scripts/bench_calibration_check.py [--pair-dir DIR] [--rounds 10]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

DEFAULT_PAIR = REPO.parent / "shared" / "data" / "kitti_stereo2015_000005"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pair-dir", type=Path, default=DEFAULT_PAIR, help="KITTI 2015 pair folder")
    parser.add_argument("--rounds", type=int, default=10)
    args = parser.parse_args(argv)
    if not (args.pair_dir / "stereo_left.png").is_file():
        print(f"error: {args.pair_dir}: no KITTI pair (stereo_left.png, stereo_right.png, Calib.txt)",
              file=sys.stderr)
        return 1

    from ccnext_core.evaluation.evaluate import read_rgb
    from ccnext_core.stereo.calibration import parse_kitti_cam_to_cam
    from ccnext_core.stereo.calibration_health import check_calibration
    from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import DepthProcessor

    left, right = read_rgb(args.pair_dir / "stereo_left.png"), read_rgb(args.pair_dir / "stereo_right.png")
    size = (left.shape[1], left.shape[0])
    infos = parse_kitti_cam_to_cam((args.pair_dir / "Calib.txt").read_text(), width=size[0], height=size[1])
    sgbm = SgbmMatcher(SgbmConfig(disparity_range=128, correlation_window_size=5))
    processor = DepthProcessor(build_config({}), sgbm)
    processor._check_health(0, *infos, size, left, right)       # the calibration is known from here on
    rounds = {"full check (due)": [], "not-due test": [], "sgbm pair": []}
    for i in range(args.rounds):
        start = time.perf_counter()
        health = check_calibration(*infos, size, left, right)
        rounds["full check (due)"].append(time.perf_counter() - start)
        start = time.perf_counter()
        processor._check_health(1 + i, *infos, size, left, right)   # 1 ns later: not due
        rounds["not-due test"].append(time.perf_counter() - start)
        start = time.perf_counter()
        sgbm.compute(left, right)
        rounds["sgbm pair"].append(time.perf_counter() - start)
    assert processor.calibration_checks == 1
    print(f"calibration health at {size[0]}x{size[1]} (KITTI 2015 000005), {args.rounds} rounds: "
          f"{health.summary()}")
    print(f"CPU: {read_cpuinfo()[0]}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for name, values in rounds.items():
        median, fastest = 1e3 * statistics.median(values), 1e3 * min(values)
        print(f"{name:>18}: median {median:9.3f} ms, min {fastest:9.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
