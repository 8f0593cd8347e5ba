#!/usr/bin/env python3
"""Bytes and build time of one points2 cloud at KITTI size (1242x375) for points_voxel_size 0, 0.05
and 0.2 m, measured side by side (alternating rounds, medians). The depth is sgbm's on the KITTI
Stereo 2015 pair 000005 (../shared, or --pair-dir), else the exact depth of a generated street scene
of the same size. Build = back-projection + (voxel grid) + PointCloud2 message, with rgb, as
DepthProcessor does it. Prints the CPU and the load average beside the figures.

    python scripts/bench_points.py
    python scripts/bench_points.py --pair-dir /path/to/kitti_stereo2015_000005 --rounds 20
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

DEFAULT_PAIR = REPO.parent / "shared" / "data" / "kitti_stereo2015_000005"
VOXEL_SIZES = (0.0, 0.05, 0.2)


def kitti_depth(pair_dir: Path) -> tuple:
    """(left rgb, depth m, StereoCamera) of the KITTI 2015 pair through sgbm (range 128, window 5)."""
    from ccnext_core.evaluation.evaluate import read_rgb
    from ccnext_core.stereo.calibration import parse_kitti_cam_to_cam
    from ccnext_core.stereo.geometry import StereoCamera
    from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher

    left, right = read_rgb(pair_dir / "stereo_left.png"), read_rgb(pair_dir / "stereo_right.png")
    infos = parse_kitti_cam_to_cam((pair_dir / "Calib.txt").read_text(), width=left.shape[1],
                                   height=left.shape[0])
    camera = StereoCamera.from_camera_infos(*infos)
    disparity = SgbmMatcher(SgbmConfig(disparity_range=128, correlation_window_size=5)).compute(left, right)
    depth = camera.disparity_to_depth(disparity, 0.1, 100.0).astype(np.float32)
    return left, depth, camera, "KITTI 2015 000005, sgbm"


def generated_depth() -> tuple:
    from ccnext_core.scenes.sample import SceneConfig, camera_infos, render_frame
    from ccnext_core.stereo.geometry import StereoCamera

    config = SceneConfig(width=1242, height=375, fx=721.54, fy=721.54, cx=609.6, cy=172.9, supersample=1)
    frame = render_frame(config, 5)
    camera = StereoCamera.from_camera_infos(*camera_infos(config))
    return frame.left, frame.depth.astype(np.float32), camera, "generated street scene, exact depth"


def build(camera: object, depth: np.ndarray, left: np.ndarray, voxel_size: float) -> object:
    from ccnext_ros.conversions import points_to_cloud
    from ccnext_ros.processor import voxel_cloud

    points, colours = camera.depth_to_points(depth, left, 1)
    if voxel_size > 0:
        return voxel_cloud(points, colours, voxel_size, None)
    return points_to_cloud(points, colours, None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pair-dir", type=Path, default=DEFAULT_PAIR, help="KITTI 2015 pair folder")
    parser.add_argument("--rounds", type=int, default=10, help="builds per voxel size (default 10)")
    args = parser.parse_args(argv)
    if (args.pair_dir / "stereo_left.png").is_file():
        left, depth, camera, source = kitti_depth(args.pair_dir)
    else:
        left, depth, camera, source = generated_depth()
    times = {size: [] for size in VOXEL_SIZES}
    cpu_times = {size: [] for size in VOXEL_SIZES}
    clouds = {}
    for _ in range(args.rounds):
        for size in VOXEL_SIZES:
            start, cpu_start = time.perf_counter(), time.process_time()
            clouds[size] = build(camera, depth, left, size)
            times[size].append(time.perf_counter() - start)
            cpu_times[size].append(time.process_time() - cpu_start)
    valid = int(np.isfinite(depth).sum())
    print(f"points2 at {depth.shape[1]}x{depth.shape[0]} ({source}; {valid} valid depths, "
          f"{100 * valid / depth.size:.0f} %), rgb on, point_stride 1, {args.rounds} rounds")
    print(f"CPU: {read_cpuinfo()[0]}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print("build time: wall clock (median, min) and this process's CPU time (median; less inflated "
          "by other processes on a shared machine)")
    print(f"{'points_voxel_size':>18} {'points':>9} {'bytes':>11} {'wall med ms':>12} {'wall min ms':>12} "
          f"{'CPU med ms':>11}")
    for size in VOXEL_SIZES:
        cloud = clouds[size]
        print(f"{size:>16.2f} m {cloud.width * cloud.height:>9} {len(cloud.data):>11} "
              f"{1e3 * statistics.median(times[size]):>12.1f} {1e3 * min(times[size]):>12.1f} "
              f"{1e3 * statistics.median(cpu_times[size]):>11.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
