#!/usr/bin/env python3
"""End-to-end latency and output rate of the installed depth_node, measured from outside.

Starts `<prefix>/lib/ccnext_ros/depth_node` as its own process, publishes a synthetic textured
stereo pair (plus camera_infos) at --rate Hz, subscribes to depth (and points2 unless
--no-points) and prints, after a warm-up: pairs published, depth received, output rate, and the
latency from publishing the images to receiving their depth (median / p90 / max), plus the load
average, because on a shared machine the figures move with it.

    python scripts/bench_depth_node.py --backend sgbm --size 640x192
    python scripts/bench_depth_node.py --backend sgbm --size 1242x375 --disparity-range 128
    python scripts/bench_depth_node.py --backend ccnext --size 640x192        # random weights
    python scripts/bench_depth_node.py --backend ccnext --threads 1,2 --rate 1,5   # 4 node runs
    python scripts/bench_depth_node.py --backend ccnext --weights model.pt --size 1242x375

With --backend ccnext the bare backend (the same configuration, `CCNeXtBackend.compute` on the same
pair, in this process before the node starts) is timed first and printed beside the node's latency,
so both figures come from one run. Lists in --threads / --rate run one node process per
combination, one after another in this run. The node's status lines (queued behind the previous pair,
backend inside the node) then split node-minus-bare into DDS in and out, queueing, the node's own work
and the backend's slowdown inside the node. --py-spy FILE samples the node during the measured window
(py-spy from PyPI, collapsed stacks per thread) to show where the node's time goes.

With --backend ccnext and no --weights a randomly initialised, untrained network is saved to a
temporary checkpoint: its depth is meaningless, its speed is that of any trained weights.
DDS stays on this machine (the variables of scripts/ros_env.sh are set when missing).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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

from ccnext_core.cli import parse_sizes  # noqa: E402


def _scene(width: int, height: int, disparity: int) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    noise = np.random.default_rng(0).integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    left = cv2.GaussianBlur(noise, (3, 3), 0.7)
    return left, np.ascontiguousarray(np.roll(left, -disparity, axis=1))


def _random_checkpoint(directory: str) -> str:
    import torch

    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt

    torch.manual_seed(0)
    path = os.path.join(directory, "random_untrained.pt")
    save_model(CCNeXt(), path, note="randomly initialised, untrained: for timing only")
    return path


# The longest wait between paced bare runs: past the 0.8 s idle that already cost a forward 15-38 ms.
PACE_CAP_S = 2.0


def _bare_backend(args: argparse.Namespace, threads: int, weights: str, net_w: int, net_h: int) -> object:
    """The node's ccnext backend built in this process (warmed up by _time_backend), or None."""
    if args.backend != "ccnext" or args.model_runs <= 0:
        return None
    from ccnext_core.runtime.backend import BackendConfig, make_backend

    config = BackendConfig(name="ccnext", weights=weights, device="cpu", precision=args.precision,
                           input_width=net_w, input_height=net_h, num_threads=threads,
                           runtime=args.runtime)
    return make_backend(config)


def _time_backend(backend: object, runs: int, left: np.ndarray, right: np.ndarray,
                  warmups: int = 3, period: float = 0.0) -> list[float]:
    """Seconds per backend.compute after `warmups` untimed calls (oneDNN creates and packs its
    primitives over the first calls), or [] without a backend. With `period` s, each timed call starts
    that long after the one before (the first one period after this call), as the node's pairs come:
    a forward after 0.8 s of idle took 15-38 ms more than one straight after another (faithful fp32, fused
    bf16, 640x192, 2 threads, AMD EPYC), so an unpaced bare figure would charge that to the node. The pace is
    at most PACE_CAP_S: --rate 0.01 slept 100 s before every bare run."""
    if backend is None:
        return []
    for _ in range(warmups):
        backend.compute(left, right)
    times, took = [], 0.0
    for _ in range(runs):
        time.sleep(max(0.0, min(period, PACE_CAP_S) - took))
        start = time.perf_counter()
        backend.compute(left, right)
        took = time.perf_counter() - start
        times.append(took)
    return times


# Where the node's threads spend their time, from py-spy's collapsed stacks: the first frame of
# the worker below DepthNode._work that names a stage, or the executor's callbacks.
_STAGES = (("backend compute", "CCNeXtBackend.compute"), ("sgbm compute", "SgbmMatcher.compute"),
           ("depth from disparity", "disparity_to_depth"), ("points2 build", "depth_to_points"),
           ("points2 message", "points_to_cloud"), ("depth message", "array_to_image"),
           ("disparity message", "make_disparity_image"), ("publish", "DepthNode._publish"),
           ("mailbox wait", "LatestMailbox.get"), ("image callback (decode, pairing)", "DepthNode._on_image"),
           ("camera_info callback", "DepthNode._on_info"), ("executor wait", "_wait_for_ready_callbacks"))


_SPY_RATE = 50


def _py_spy_breakdown(path: str, outputs: int) -> list[str]:
    """Lines 'thread: stage share (ms per output)' from py-spy's raw output at _SPY_RATE samples/s."""
    totals: dict[tuple[str, str], int] = {}
    for line in Path(path).read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        thread = "worker" if "depth_node_worker" in frames[0] else "executor" if "MainThread" in frames[0] \
            else "other"
        stage = next((name for name, marker in _STAGES if any(marker in f for f in frames)), "other")
        totals[thread, stage] = totals.get((thread, stage), 0) + int(count)
    per_thread: dict[str, int] = {}
    for (thread, _), count in totals.items():
        per_thread[thread] = per_thread.get(thread, 0) + count
    lines = []
    for (thread, stage), count in sorted(totals.items(), key=lambda kv: (kv[0][0], -kv[1])):
        share = count / per_thread[thread]
        per_output_ms = 1e3 * count / _SPY_RATE / max(outputs, 1)
        lines.append(f"{thread}: {stage} {100 * share:.1f} % ({per_output_ms:.0f} ms per depth output)")
    return lines


def _start_py_spy(args: argparse.Namespace, pid: int) -> subprocess.Popen | None:
    if not args.py_spy:
        return None
    duration = args.seconds + (args.rounds * args.model_runs * 2 if args.backend == "ccnext" else 0)
    return subprocess.Popen(["py-spy", "record", "--pid", str(pid), "--duration", str(int(duration)),
                             "--format", "raw", "--threads", "--idle", "--rate", str(_SPY_RATE),
                             "--nonblocking", "-o", args.py_spy],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


_STATUS = re.compile(r"\[(\d+\.\d+)\] \[[^\]]*\]: status: .*?median latency (\d+) ms "
                     r"\(queued (\d+) ms, backend (\d+) ms\)")


def _status_medians(log: str, windows_wall: list[tuple[float, float]]) -> tuple[float, float, float] | None:
    """(latency, queued, backend) ms: medians over the node's status lines logged within the measured
    windows (wall clock), or None when the node logged none there."""
    rows = [tuple(float(v) for v in m.groups()[1:]) for m in _STATUS.finditer(log)
            if any(a < float(m.group(1)) <= b + 0.5 for a, b in windows_wall)]
    if not rows:
        return None
    return tuple(statistics.median(r[i] for r in rows) for i in range(3))


def _measure(args: argparse.Namespace, threads: int, rate: float, weights: str, net_w: int, net_h: int,
             width: int, height: int) -> dict | None:
    """One node process at `threads` and `rate` Hz, its windows interleaved with the bare backend's runs;
    the figures of _report, or None (printed why) when no depth came."""
    import rclpy
    from ament_index_python.packages import get_package_prefix
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    from ccnext_core.stereo.geometry import StereoCamera
    from ccnext_ros.conversions import array_to_image, camera_info_data_to_msg, ns_to_stamp, stamp_to_ns

    backend = _bare_backend(args, threads, weights, net_w, net_h)
    scene = _scene(width, height, min(24, width // 8))
    model_s: list[float] = []
    _time_backend(backend, 0, *scene)  # warm-up before the node takes the cores
    status_period = max(1.0, min(5.0, args.seconds / max(1, args.rounds) / 2))
    node_args = ["-p", f"backend:={args.backend}", "-p", f"input_width:={net_w}",
                 "-p", f"input_height:={net_h}", "-p", f"precision:={args.precision}",
                 "-p", f"runtime:={args.runtime}",
                 "-p", f"disparity_range:={args.disparity_range}", "-p", f"num_threads:={threads}",
                 "-p", "image_qos_reliability:=reliable", "-p", f"status_period_s:={status_period}",
                 "-r", "__node:=depth_node_bench"]
    if weights:
        node_args += ["-p", f"weights:={weights}"]
    executable = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", "depth_node")
    process = subprocess.Popen([executable, "--ros-args", *node_args], stderr=subprocess.PIPE, text=True,
                               cwd=REPO)
    rclpy.init()
    node = Node("depth_node_bench_driver")
    spy = None
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {name: node.create_publisher(t, name, qos) for name, t in (
            ("left/image_rect", Image), ("right/image_rect", Image),
            ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo))}
        published: dict[int, int] = {}
        latencies: list[tuple[int, float]] = []   # (receive ns, latency s)
        answered: set[int] = set()                 # send times whose depth arrived

        def on_depth(msg: Image) -> None:
            now = time.monotonic_ns()
            sent = published.get(stamp_to_ns(msg.header.stamp))
            if sent is not None:
                latencies.append((now, (now - sent) / 1e9))
                answered.add(sent)

        node.create_subscription(Image, "depth", on_depth, 5)
        if not args.no_points:
            node.create_subscription(PointCloud2, "points2", lambda msg: None, 5)
        left, right = scene
        camera = StereoCamera(fx=0.58 * width, fy=0.58 * width, cx=width / 2, cy=height / 2, baseline=0.54,
                              doffs=0.0, width=width, height=height)
        infos = [camera_info_data_to_msg(camera.left_info()), camera_info_data_to_msg(camera.right_info())]
        images = [array_to_image(left, "rgb8"), array_to_image(right, "rgb8")]

        deadline = time.monotonic() + 60
        while pubs["left/image_rect"].get_subscription_count() == 0 and time.monotonic() < deadline:
            if process.poll() is not None:
                print(f"error: depth_node exited: {process.stderr.read().strip()}", file=sys.stderr)
                return None
            executor.spin_once(timeout_sec=0.1)
        load_before = os.getloadavg()
        period_ns = int(1e9 / rate)
        sent_at: list[int] = []

        def send_for(seconds: float) -> None:
            """Publish a pair every period for `seconds`, then wait for the last depth (<= 3 s)."""
            end = time.monotonic_ns() + int(seconds * 1e9)
            next_send = time.monotonic_ns()
            while time.monotonic_ns() < end:
                if time.monotonic_ns() >= next_send:
                    stamp = 1_000_000_000 + len(sent_at) * period_ns
                    for msg in (*infos, *images):
                        msg.header.stamp = ns_to_stamp(stamp)
                        msg.header.frame_id = "bench_left"
                    published[stamp] = time.monotonic_ns()
                    sent_at.append(published[stamp])
                    for name, msg in zip(("left/camera_info", "right/camera_info", "left/image_rect",
                                          "right/image_rect"), (*infos, *images), strict=True):
                        pubs[name].publish(msg)
                    next_send += period_ns
                # Sleep until the next pair is due: spin_once returns early for a depth message,
                # and a short poll here would wake this process hundreds of times a second,
                # taking CPU from the node's two oneDNN threads on a 2-core machine.
                wait_ns = min(next_send, end) - time.monotonic_ns()
                executor.spin_once(timeout_sec=max(0.0, wait_ns / 1e9))
            drain = time.monotonic() + 3.0
            while time.monotonic() < drain and sent_at[-1] not in answered:
                executor.spin_once(timeout_sec=0.05)

        send_for(args.warmup)
        spy = _start_py_spy(args, process.pid)
        # Node windows alternate with bare-backend runs (the node idle meanwhile), so both see the
        # same load from elsewhere on a shared machine.
        rounds = max(1, args.rounds) if backend is not None else 1
        windows, windows_wall = [], []
        for _ in range(rounds):
            window_start, wall_start = time.monotonic_ns(), time.time()
            send_for(args.seconds / rounds)
            windows.append((window_start, time.monotonic_ns()))
            windows_wall.append((wall_start, time.time()))
            model_s += _time_backend(backend, args.model_runs, *scene, warmups=0, period=1.0 / rate)
        window_sent = [t for t in sent_at if any(a <= t < b for a, b in windows)]
        measured = [lat for received, lat in latencies
                    if any(a <= received - lat * 1e9 < b for a, b in windows)]
        load_after = os.getloadavg()
    finally:
        if spy is not None:
            spy.wait(timeout=60)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            _, node_log = process.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            _, node_log = process.communicate()
    if not measured:
        print(f"  threads {threads}, {rate:g} Hz: no depth received in the measured window; node log tail:\n"
              f"{node_log[-2000:]}")
        return None
    status = [line for line in node_log.splitlines() if "status:" in line]
    return {"threads": threads, "rate": rate, "sent": len(window_sent), "measured": measured,
            "model_s": model_s, "node_side": _status_medians(node_log, windows_wall),
            "load": (load_before[0], load_after[0]), "status": status[-1] if status else ""}


def _report(r: dict, seconds: float) -> list[str]:
    """Lines for one configuration: latency, the bare backend, and where the node's extra time goes."""
    q = np.percentile(r["measured"], [50, 90, 100])
    lines = [f"threads {r['threads']}, input {r['rate']:g} Hz: pairs sent {r['sent']}, depth received "
             f"{len(r['measured'])}, output {len(r['measured']) / seconds:.2f} Hz; load average (1 min) "
             f"before/after {r['load'][0]:.2f} / {r['load'][1]:.2f} on {os.cpu_count()} CPUs",
             f"  latency publish->depth received: median {1e3 * q[0]:.0f} ms, p90 {1e3 * q[1]:.0f} ms, "
             f"max {1e3 * q[2]:.0f} ms (mean {1e3 * statistics.fmean(r['measured']):.0f} ms)"]
    if r["model_s"]:
        bare = np.percentile(r["model_s"], [50, 90, 100])
        lines.append(f"  bare backend in this process (compute() on the same pair, {len(r['model_s'])} runs "
                     f"between the node's windows, paced at the input rate, at most {PACE_CAP_S:g} s apart): "
                     f"median {1e3 * bare[0]:.0f} ms, p90 {1e3 * bare[1]:.0f} ms, "
                     f"max {1e3 * bare[2]:.0f} ms; "
                     "node median minus bare median: "
                     f"{1e3 * (q[0] - bare[0]):+.0f} ms")
        if r["node_side"] is not None:
            latency, queued, inside = r["node_side"]
            lines.append(f"  of that, by the node's status lines: DDS in and out {1e3 * q[0] - latency:+.0f} "
                         f"ms, "
                         f"queued behind the previous pair {queued:+.0f} ms, the node's own work "
                         f"{latency - queued - inside:+.0f} ms, backend inside the node minus bare "
                         f"{inside - 1e3 * bare[0]:+.0f} ms ({inside:.0f} vs {1e3 * bare[0]:.0f})")
    return lines


def _numbers(text: str, kind: type) -> list:
    return [kind(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=("sgbm", "ccnext"), default="sgbm")
    parser.add_argument("--weights", default="", help="ccnext checkpoint (default: random, untrained)")
    parser.add_argument("--size", default="640x192", help="image size WxH")
    parser.add_argument("--input-size", default="640x192", help="ccnext network input size WxH")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "fp16"))
    parser.add_argument("--runtime", default="torch", choices=("torch", "onnxruntime", "openvino", "auto"))
    parser.add_argument("--disparity-range", type=int, default=64, help="sgbm disparity_range")
    parser.add_argument("--rate", default="10", help="input pairs per second; a list (1,5) runs each")
    parser.add_argument("--seconds", type=float, default=15.0, help="measured time after the warm-up")
    parser.add_argument("--warmup", type=float, default=4.0)
    parser.add_argument("--threads", default="0",
                        help="node num_threads (0: library default); a list (1,2) runs each")
    parser.add_argument("--no-points", action="store_true", help="subscribe to depth only")
    parser.add_argument("--model-runs", type=int, default=3,
                        help="timed runs of the bare backend after each node window (0: skip)")
    parser.add_argument("--rounds", type=int, default=3,
                        help="node windows (--seconds split among them), each followed by bare-backend runs")
    parser.add_argument("--py-spy", default="", help="write py-spy's collapsed stacks of the node here")
    args = parser.parse_args(argv)
    try:
        rates, thread_counts = _numbers(args.rate, float), _numbers(args.threads, int)
    except ValueError as err:
        print(f"error: --rate / --threads: {err}", file=sys.stderr)
        return 2
    # NaN passes "<= 0" and ended in a traceback once the node ran, as did inf (no pair sent)
    if (not rates or not thread_counts or not all(0 < r < math.inf for r in rates)
            or not all(0 <= t <= 256 for t in thread_counts)):
        print("error: --rate needs finite rates > 0 and --threads counts from 0 to 256 (the node's "
              "num_threads)", file=sys.stderr)
        return 2
    if args.py_spy and (shutil.which("py-spy") is None or len(rates) * len(thread_counts) > 1):
        print("error: --py-spy needs py-spy on PATH (pip install py-spy) and one --rate and --threads",
              file=sys.stderr)
        return 2
    if not (0 < args.seconds < math.inf and 0 <= args.warmup < math.inf):
        print("error: --seconds must be finite and > 0, --warmup finite and >= 0", file=sys.stderr)
        return 2
    try:
        (width, height), (net_w, net_h) = parse_sizes(args.size)[0], parse_sizes(args.input_size)[0]
        if min(width, height, net_w, net_h) < 1:
            raise ValueError("sizes must be positive")
    except ValueError as err:
        print(f"error: --size / --input-size: {err}", file=sys.stderr)
        return 2
    from ccnext_core.runtime.hardware import read_cpuinfo

    network = f" net {net_w}x{net_h} {args.precision} {args.runtime}"
    label = args.backend + (network if args.backend == "ccnext" else f" range {args.disparity_range}")
    print(f"depth_node bench: {label}, images {width}x{height}, points2 {'off' if args.no_points else 'on'}, "
          f"{args.seconds:g} s measured per configuration; CPU {read_cpuinfo()[0]!r}", flush=True)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights or (_random_checkpoint(tmp) if args.backend == "ccnext" else "")
        for threads in thread_counts:
            for rate in rates:
                result = _measure(args, threads, rate, weights, net_w, net_h, width, height)
                if result is None:
                    return 1
                results.append(result)
                print("\n".join(_report(result, args.seconds)), flush=True)
    if args.py_spy and os.path.exists(args.py_spy):
        print(f"  py-spy breakdown of the node over the measured windows and the bare runs between them "
              f"({args.py_spy}; the node idles in 'mailbox wait' during the bare runs):")
        for line in _py_spy_breakdown(args.py_spy, len(results[0]["measured"])):
            print(f"    {line}")
    if results and results[-1]["status"]:
        print(f"  node's last status line: {results[-1]['status'].split('status: ', 1)[-1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
