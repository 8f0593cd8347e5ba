#!/usr/bin/env python3
"""Several stereo rigs: one depth_node with `rigs` against one single-rig depth_node per rig, side by side.

Issue 25's goals, measured from outside the nodes in one run on this machine:
- memory: peak RSS (VmHWM) of the one process serving every rig vs that of one single-rig process
  (goal with ccnext: <= 1.3x; N single-rig processes take about N x);
- throughput: depth images per second of all rigs, the one process vs the N single-rig processes
  fed the same pairs (goals: ccnext >= 1.15x, sgbm >= 1.0x);
- fairness: each rig's output rate within 20 % of the others' (the one process);
- outputs: sgbm, every depth image of the one process bit-identical to the single-rig node's of the same
  rig and stamp; ccnext fp32, the batched disparity of the rigs' pairs within 1e-5 px of the unbatched.

    python scripts/bench_multi_rig.py --backend sgbm
    python scripts/bench_multi_rig.py --backend ccnext                 # random weights, fp32
    python scripts/bench_multi_rig.py --backend ccnext --max-batch 1,2,3 --seconds 15   # one run per cap
    python scripts/bench_multi_rig.py --backend sgbm --size 160x64 --seconds 3 --warmup 2   # a quick try

Each rig `rN` gets its own textured 640x192 pair (and calibration) at --rate Hz; the single-rig nodes run
in namespaces /rN, so both set-ups read and write the same topic names. Prints the CPU, the load average
(the figures move with it on a shared machine) and one line per goal. DDS stays on this machine (the
variables of scripts/ros_env.sh are set when missing).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds_localhost.xml"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("ROS_DOMAIN_ID", str(90 + os.getpid() % 10))
if (REPO / ".venv").is_dir():
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(
        p for p in (str(REPO / ".venv"), os.environ.get("AMENT_PREFIX_PATH", "")) if p)
sys.path.insert(0, str(REPO))  # the checkout, whether or not the package is pip-installed

import numpy as np  # noqa: E402

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

MAX_BATCH_MAX = 16        # the node's max_batch range is 0-16
MAX_IMAGE_PIXELS = 16_777_216   # the node's default max_image_pixels
RIGS_MAX = 32             # each rig is a node process of the separate set-up


def peak_rss_mib(pid: int) -> float:
    """VmHWM (peak resident set) of a running process and its children (a backend_process child), MiB."""
    total = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            total = int(line.split()[1]) / 1024
            break
    else:
        raise RuntimeError(f"no VmHWM for pid {pid}")
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            try:
                total += peak_rss_mib(int(child))
            except (OSError, RuntimeError):   # ended meanwhile
                pass
    return total


def rig_scene(index: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(left, right RGB, fx px, baseline m) of rig `index`: its own texture, disparity and calibration."""
    import cv2

    noise = np.random.default_rng(index).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    left = cv2.GaussianBlur(noise, (3, 3), 0.7)
    disparity = max(4, width // 32 + 3 * index)
    fx = 0.58 * width * (1 + 0.1 * index)
    return left, np.ascontiguousarray(np.roll(left, -disparity, axis=1)), fx, 0.5


def random_checkpoint(directory: str) -> str:
    import torch

    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt

    torch.manual_seed(0)
    path = os.path.join(directory, "random_untrained.pt")
    save_model(CCNeXt(), path, note="randomly initialised, untrained: for the benchmark only")
    return path


# Each node asks the kernel for a SIGTERM when this benchmark dies (PR_SET_PDEATHSIG, Linux), then runs
# depth_node in the same process: a benchmark killed mid-run (SIGKILL, a closed terminal) left its nodes
# running for good. A parent already gone before the request (ppid changed) ends the node at once.
_ENDS_WITH_PARENT = ("import ctypes, os, signal, sys; parent = int(sys.argv.pop(1)); "
                     "ctypes.CDLL(None).prctl(1, signal.SIGTERM) if sys.platform == 'linux' else None; "
                     "os.getppid() == parent or sys.exit(0); "
                     "os.execv(sys.executable, "
                     "[sys.executable, '-m', 'ccnext_ros.depth_node', *sys.argv[1:]])")


def node_command(args: argparse.Namespace, weights: str, rigs: list[str], namespace: str = "",
                 max_batch: int | None = None, backend_process: str | None = None) -> list[str]:
    command = [sys.executable, "-c", _ENDS_WITH_PARENT, str(os.getpid()), "--ros-args",
               "-p", f"backend:={args.backend}", "-p", f"input_width:={args.input_width}",
               "-p", f"input_height:={args.input_height}", "-p", "image_qos_reliability:=reliable",
               "-p", f"disparity_range:={args.disparity_range}", "-p", "status_period_s:=0.0"]
    if args.backend == "ccnext":
        command += ["-p", f"weights:={weights}", "-p", f"precision:={args.precision}"]
    if rigs:
        command += ["-p", f"rigs:=[{','.join(rigs)}]"]
    if max_batch is not None:
        command += ["-p", f"max_batch:={max_batch}"]
    if backend_process is not None:
        command += ["-p", f"backend_process:={backend_process}"]
    if namespace:
        command += ["-r", f"__ns:={namespace}"]
    return command


def run_setup(args: argparse.Namespace, commands: list[list[str]], rigs: list[str],
              scenes: dict[str, tuple], env: dict[str, str] | None = None) -> dict:
    """Start the node processes, feed every rig at args.rate for warm-up + measured time, and return
    {"rates": {rig: outputs/s}, "rss": [peak MiB per process], "depth": {(rig, stamp): bytes}}."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    from ccnext_core.stereo.geometry import StereoCamera
    from ccnext_ros.conversions import array_to_image, camera_info_data_to_msg, ns_to_stamp, stamp_to_ns

    # stderr into files, not pipes: a pipe nobody reads fills (64 KiB) and then blocks the node's logging
    logs = [tempfile.TemporaryFile("w+") for _ in commands]
    processes = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=log, text=True, cwd=REPO, env=env)
                 for c, log in zip(commands, logs, strict=True)]
    context = rclpy.context.Context()
    rclpy.init(context=context)
    node = Node("bench_multi_rig_driver", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
    received: dict[str, list[int]] = {rig: [] for rig in rigs}
    depth: dict[tuple[str, int], bytes] = {}
    drivers: list[tuple] = []   # (context, node) of each rig's camera driver
    try:
        pubs, messages = {}, {}
        for rig in rigs:
            left, right, fx, baseline = scenes[rig]
            height, width = left.shape[:2]
            camera = StereoCamera(fx=fx, fy=fx, cx=width / 2, cy=height / 2, baseline=baseline, doffs=0.0,
                                  width=width, height=height)
            infos = [camera_info_data_to_msg(info) for info in (camera.left_info(), camera.right_info())]
            messages[rig] = (*infos, array_to_image(left, "rgb8"), array_to_image(right, "rgb8"))
            driver = node
            if not args.one_driver:   # each rig's camera its own driver: its own DDS participant
                driver_context = rclpy.context.Context()
                rclpy.init(context=driver_context)
                driver = Node(f"bench_camera_{rig}", context=driver_context)
                drivers.append((driver_context, driver))
            pubs[rig] = [driver.create_publisher(t, f"/{rig}/{name}", qos) for name, t in (
                ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo),
                ("left/image_rect", Image), ("right/image_rect", Image))]

            def on_depth(msg: Image, rig: str = rig) -> None:
                stamp = stamp_to_ns(msg.header.stamp)
                received[rig].append(time.monotonic_ns())
                depth[(rig, stamp)] = bytes(msg.data)

            node.create_subscription(Image, f"/{rig}/depth", on_depth, 5)
        deadline = time.monotonic() + 120
        while any(p[2].get_subscription_count() == 0 for p in pubs.values()) and time.monotonic() < deadline:
            for process in processes:
                if process.poll() is not None:
                    raise RuntimeError(f"a depth_node exited: {_log_text(logs[processes.index(process)])}")
            executor.spin_once(timeout_sec=0.1)
        period_ns = int(1e9 / args.rate)
        start = time.monotonic_ns()
        measured_from = start + int(args.warmup * 1e9)
        end = measured_from + int(args.seconds * 1e9)
        sent = 0
        while time.monotonic_ns() < end:
            due = start + sent * period_ns
            if time.monotonic_ns() >= due:
                stamp = 1_000_000_000 + sent * period_ns
                for rig in rigs:
                    for publisher, msg in zip(pubs[rig], messages[rig], strict=True):
                        msg.header.stamp = ns_to_stamp(stamp)
                        msg.header.frame_id = f"{rig}_left"
                        publisher.publish(msg)
                sent += 1
            executor.spin_once(timeout_sec=max(0.0, (start + sent * period_ns - time.monotonic_ns()) / 1e9))
        rss = [peak_rss_mib(p.pid) for p in processes]
    finally:
        for process in processes:
            process.send_signal(2)
        for process in processes:
            try:
                process.wait(15)
            except subprocess.TimeoutExpired:
                process.kill()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        for driver_context, driver in drivers:
            driver.destroy_node()
            rclpy.try_shutdown(context=driver_context)
    rates = {rig: sum(measured_from <= t < end for t in times) / args.seconds
             for rig, times in received.items()}
    totals = [line.split("totals: ", 1)[1] for log in logs for line in _log_text(log).splitlines()
              if "totals: " in line]
    lost = sum(line.count("images lost in transport") for log in logs for line in _log_text(log).splitlines())
    return {"rates": rates, "rss": rss, "depth": depth, "totals": totals, "lost_warnings": lost}


def _log_text(log: Any) -> str:
    log.seek(0)
    return log.read().strip()


def batched_difference(args: argparse.Namespace, weights: str, scenes: dict[str, tuple]) -> float:
    """Largest |batched - unbatched| disparity px over the rigs' pairs (ccnext, fp32)."""
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend

    backend = CCNeXtBackend(load_model(weights), args.input_width, args.input_height, "cpu", "fp32")
    lefts = [scene[0] for scene in scenes.values()]
    rights = [scene[1] for scene in scenes.values()]
    together = backend.compute_batch(lefts, rights)
    return max(float(np.max(np.abs(t - backend.compute(left, right))))
               for t, left, right in zip(together, lefts, rights, strict=True))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=("sgbm", "ccnext"), default="sgbm")
    parser.add_argument("--weights", default="", help="ccnext checkpoint (default: random, untrained)")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"),
                        help="the nodes' precision (default: the node's auto); the outputs check is fp32")
    parser.add_argument("--rigs", type=int, default=3)
    parser.add_argument("--size", default="640x192", help="image size WxH (the network input too)")
    parser.add_argument("--rate", type=float, default=5.0, help="pairs per second per rig")
    parser.add_argument("--seconds", type=float, default=30.0, help="measured time after the warm-up")
    parser.add_argument("--warmup", type=float, default=10.0)
    parser.add_argument("--disparity-range", type=int, default=64, help="sgbm disparity_range")
    parser.add_argument("--max-batch", default="", help="the one process's max_batch, one run per value "
                        "(comma-separated, e.g. 1,3; default: the node's default)")
    parser.add_argument("--one-driver", action="store_true", help="publish every rig's images from one DDS "
                        "participant (one driver for all cameras) instead of one per rig")
    parser.add_argument("--separate-env", action="append", default=[], metavar="NAME=VALUE",
                        help="an environment variable of the single-rig processes only (e.g. "
                        "OMP_WAIT_POLICY=PASSIVE); repeatable")
    parser.add_argument("--backend-process", default="", help="the one process's backend_process, one run "
                        "per value (comma-separated, e.g. inline,child; default: the node's default); the "
                        "single-rig processes keep the default")
    args = parser.parse_args(argv)
    # every option checked before anything starts: --size 640, --rate 0 or nan were tracebacks, --rigs 0
    # and --seconds -1 ran nodes that never ended, --max-batch 99 failed in a started node
    try:
        caps = [int(v) for v in args.max_batch.split(",") if v.strip()] or [None]
    except ValueError:
        parser.error(f"--max-batch takes integers, got {args.max_batch!r}")
    if not all(cap is None or 0 <= cap <= MAX_BATCH_MAX for cap in caps):
        parser.error(f"--max-batch takes integers from 0 to {MAX_BATCH_MAX}, got {args.max_batch!r}")
    if any(not item.split("=", 1)[0] for item in args.separate_env) or any(
            "=" not in item for item in args.separate_env):
        parser.error(f"--separate-env takes NAME=VALUE, got {args.separate_env!r}")
    size = re.fullmatch(r"(\d{1,5})x(\d{1,5})", args.size.strip().lower())
    if not size or not (64 <= int(size[1]) and 64 <= int(size[2])
                        and int(size[1]) * int(size[2]) <= MAX_IMAGE_PIXELS):
        parser.error(f"--size takes WIDTHxHEIGHT, each at least 64, at most {MAX_IMAGE_PIXELS} pixels "
                     f"(max_image_pixels), got {args.size!r}")
    if not 1 <= args.rigs <= RIGS_MAX:
        parser.error(f"--rigs takes 1 to {RIGS_MAX}, got {args.rigs}")
    for option, value, least in (("--rate", args.rate, 0.0), ("--seconds", args.seconds, 0.0),
                                 ("--warmup", args.warmup, None)):
        if not (math.isfinite(value) and (value > least if least is not None else value >= 0)):
            parser.error(f"{option} takes a finite number {'> 0' if least is not None else '>= 0'}, "
                         f"got {value:g}")
    if not (16 <= args.disparity_range <= 2048 and args.disparity_range % 16 == 0):
        parser.error(f"--disparity-range takes a multiple of 16 from 16 to 2048, got {args.disparity_range}")
    separate_env = dict(os.environ, **dict(item.split("=", 1) for item in args.separate_env))
    places = [v.strip() for v in args.backend_process.split(",") if v.strip()] or [None]
    if not set(places) <= {None, "auto", "inline", "child"}:
        parser.error(f"--backend-process takes auto, inline or child, got {args.backend_process!r}")
    width, height = int(size[1]), int(size[2])
    args.input_width, args.input_height = max(64, width // 32 * 32), max(64, height // 32 * 32)
    rigs = [f"r{i}" for i in range(args.rigs)]
    scenes = {rig: rig_scene(i, width, height) for i, rig in enumerate(rigs)}
    print(f"cpu: {read_cpuinfo()[0]} ({os.cpu_count()} cores); load average before {os.getloadavg()[0]:.2f}")
    print(f"{args.backend} ({args.precision}), {args.rigs} rigs of {width}x{height} at {args.rate:g} Hz "
          f"each, {args.seconds:g} s measured after {args.warmup:g} s; cameras published from "
          + ("one DDS participant" if args.one_driver else "one DDS participant per rig")
          + (f"; single-rig processes with {' '.join(args.separate_env)}" if args.separate_env else ""))
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights or (random_checkpoint(tmp) if args.backend == "ccnext" else "")
        ones = {(cap, place): run_setup(args, [node_command(args, weights, rigs, max_batch=cap,
                                                            backend_process=place)], rigs, scenes)
                for cap in caps for place in places}
        separate = run_setup(args, [node_command(args, weights, [], f"/{rig}") for rig in rigs], rigs, scenes,
                             separate_env)
        difference = batched_difference(args, weights, scenes) if args.backend == "ccnext" else None
    print(f"load average after {os.getloadavg()[0]:.2f}")
    total_separate = sum(separate["rates"].values())
    print("separate: single-rig processes " + ", ".join(f"{r:.0f}" for r in separate["rss"])
          + f" MiB peak (sum {sum(separate['rss']):.0f}); {total_separate:.2f} depth/s")
    print("separate: " + ", ".join(f"{rig} {rate:.2f}/s" for rig, rate in separate["rates"].items()))
    goal = 1.15 if args.backend == "ccnext" else 1.0
    for (cap, place), one in ones.items():
        settings = (("max_batch", cap), ("backend_process", place))
        named = "".join(f"{name} {value}: " for name, value in settings if value is not None)
        total_one = sum(one["rates"].values())
        print(f"{named}memory: one process {one['rss'][0]:.0f} MiB peak; ratio to one single-rig process "
              f"{one['rss'][0] / max(separate['rss']):.2f}x (goal <= 1.3x)")
        ratio = total_one / total_separate if total_separate else float("nan")
        print(f"{named}throughput: one process {total_one:.2f} depth/s, separate "
              f"{total_separate:.2f} depth/s: {ratio:.2f}x (goal >= {goal:g}x)")
        rates = one["rates"]
        spread = (max(rates.values()) - min(rates.values())) / max(max(rates.values()), 1e-9)
        print(f"{named}fairness: " + ", ".join(f"{rig} {rate:.2f}/s" for rig, rate in rates.items())
              + f"; spread {100 * spread:.0f} % (goal <= 20 %)")
        print(f"{named}the node's totals (warm-up included): " + " | ".join(one["totals"])
              + f"; 'images lost in transport' warnings: {one['lost_warnings']}")
        if args.backend == "sgbm":
            common = set(one["depth"]) & set(separate["depth"])
            same = sum(one["depth"][key] == separate["depth"][key] for key in common)
            print(f"{named}outputs: {same} of {len(common)} depth images of the same rig and stamp "
                  "bit-identical")
    if difference is not None:
        print(f"outputs: batched fp32 disparity within {difference:.2e} px of unbatched (goal <= 1e-5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
