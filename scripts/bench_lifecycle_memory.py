#!/usr/bin/env python3
"""Resident memory of depth_lifecycle_node with ccnext through configure / cleanup cycles.

Starts `<prefix>/lib/ccnext_ros/depth_lifecycle_node` with the ccnext backend on a randomly
initialised, untrained checkpoint (saved to a temporary file: its depth is meaningless, its memory
is that of any weights of this configuration), then drives it by id through --cycles rounds of
configure, activate, --pairs stereo pairs computed, deactivate, cleanup, and prints the node's
VmRSS (from /proc) unconfigured at start, configured, active, and after each cleanup, with the last
one as a percentage of the unconfigured figure (the goal: within 10 %). With `backend_process
child` (the lifecycle node's default) the backend's process is reported beside it while it lives;
`inline` (the backend in the node) is run the same way in the same invocation for comparison:
there torch's libraries, loaded at the first configure, stay mapped after every cleanup.
Prints the load average too: the figures move on a shared machine. DDS stays on this machine (the
variables of scripts/ros_env.sh are set when missing).

    python scripts/bench_lifecycle_memory.py --cycles 5 --size 640x192 --backend-process child inline
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("FASTDDS_DEFAULT_PROFILES_FILE", str(REPO / "config" / "fastdds_localhost.xml"))
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", os.environ["FASTDDS_DEFAULT_PROFILES_FILE"])
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 80))

NS = "/memory_bench"
NAME = "depth_lifecycle_memory"


def rss_mib(pid: int, field: str = "VmRSS") -> float:
    """A resident-size line of /proc/<pid>/status in MiB: VmRSS = RssAnon + RssFile + RssShmem."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} for pid {pid}")


def _random_checkpoint(directory: str) -> str:
    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt

    path = os.path.join(directory, "random_untrained.pt")
    save_model(CCNeXt(), path, note="randomly initialised, untrained: for memory figures only")
    return path


def backend_children_rss_mib(pid: int) -> float:
    """Summed VmRSS of `pid`'s backend processes (python -m ccnext_core.runtime.isolated); 0 for none."""
    total = 0.0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            command = Path(f"/proc/{entry}/cmdline").read_bytes()
            if int(fields[1]) == pid and b"ccnext_core.runtime.isolated" in command:
                total += rss_mib(int(entry))
        except (OSError, RuntimeError):   # ended meanwhile
            continue
    return total


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=5)
    parser.add_argument("--pairs", type=int, default=3, help="pairs computed per active phase")
    parser.add_argument("--size", default="640x192", help="image and network input size WxH")
    parser.add_argument("--backend-process", nargs="+", default=["child", "inline"],
                        choices=("child", "inline"),
                        help="the node's backend_process values to measure, one after the other")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))

    import rclpy

    cpu = read_cpuinfo()[0]
    print(f"CPU: {cpu}; {os.cpu_count()} cores; ccnext random weights at {width}x{height}; "
          f"Fast DDS profile {os.environ['FASTDDS_DEFAULT_PROFILES_FILE']}")
    rclpy.init()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            weights = _random_checkpoint(tmp)
            for mode in args.backend_process:
                if measure(mode, weights, args, width, height) != 0:
                    return 1
    finally:
        rclpy.try_shutdown()
    print(f"load average: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


def measure(mode: str, weights: str, args: argparse.Namespace, width: int, height: int) -> int:
    """One node with backend_process `mode` through args.cycles cycles; prints its figures."""
    import numpy as np
    import rclpy
    from ament_index_python.packages import get_package_prefix
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image

    executable = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", "depth_lifecycle_node")
    print(f"-- backend_process {mode}")
    process = subprocess.Popen(
        [executable, "--ros-args", "-r", f"__node:={NAME}", "-r", f"__ns:={NS}", "-p", "backend:=ccnext",
         "-p", f"weights:={weights}", "-p", "device:=cpu", "-p", f"input_width:={width}",
         "-p", f"input_height:={height}", "-p", "status_period_s:=0.0",
         "-p", "image_qos_reliability:=reliable", "-p", f"backend_process:={mode}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=REPO)
    node = rclpy.create_node("lifecycle_memory_bench")
    try:
        qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
        kinds = (("image_rect", Image), ("camera_info", CameraInfo))
        pubs = {f"{s}/{k}": node.create_publisher(t, f"{NS}/{s}/{k}", qos)
                for s in ("left", "right") for k, t in kinds}
        depth = []
        node.create_subscription(Image, f"{NS}/depth", depth.append, qos)
        change = node.create_client(ChangeState, f"{NS}/{NAME}/change_state")
        if not change.wait_for_service(timeout_sec=60.0):
            print(f"error: the node did not come up: {process.stderr.read() if process.poll() else ''}",
                  file=sys.stderr)
            return 1

        def transition(transition_id: int) -> None:
            request = ChangeState.Request()
            request.transition.id = transition_id
            future = change.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=120.0)
            if not (future.done() and future.result().success):
                raise RuntimeError(f"transition {transition_id} failed")

        rng = np.random.default_rng(0)
        left = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
        right = np.ascontiguousarray(np.roll(left, -8, axis=1))

        def publish(stamp_ns: int) -> None:
            for side, array, tx in (("left", left, 0.0), ("right", right, -0.1 * width)):
                info = CameraInfo(width=width, height=height, distortion_model="plumb_bob")
                info.header.stamp.sec, info.header.stamp.nanosec = divmod(stamp_ns, 10**9)
                info.k = [float(width), 0.0, width / 2, 0.0, float(width), height / 2, 0.0, 0.0, 1.0]
                info.p = [float(width), 0.0, width / 2, tx, 0.0, float(width), height / 2, 0.0, 0.0, 0.0,
                          1.0, 0.0]
                info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
                pubs[f"{side}/camera_info"].publish(info)
                image = Image(height=height, width=width, encoding="rgb8", step=3 * width,
                              data=array.tobytes())
                image.header = info.header
                pubs[f"{side}/image_rect"].publish(image)

        time.sleep(1.0)
        unconfigured, unconfigured_shared = rss_mib(process.pid), rss_mib(process.pid, "RssShmem")
        print(f"unconfigured at start: {unconfigured:.0f} MiB RSS")
        stamp = 10**9
        after_cleanup = []
        for cycle in range(1, args.cycles + 1):
            transition(Transition.TRANSITION_CONFIGURE)
            configured, configured_child = rss_mib(process.pid), backend_children_rss_mib(process.pid)
            transition(Transition.TRANSITION_ACTIVATE)
            wanted = len(depth) + args.pairs
            deadline = time.monotonic() + 120.0
            while len(depth) < wanted and time.monotonic() < deadline:
                publish(stamp)
                stamp += 10**8
                end = time.monotonic() + 0.5
                while len(depth) < wanted and time.monotonic() < end:
                    rclpy.spin_once(node, timeout_sec=0.05)
            active, active_child = rss_mib(process.pid), backend_children_rss_mib(process.pid)
            transition(Transition.TRANSITION_DEACTIVATE)
            transition(Transition.TRANSITION_CLEANUP)
            time.sleep(0.5)
            after_cleanup.append(rss_mib(process.pid))
            left_over = backend_children_rss_mib(process.pid)
            child = (f" (+ backend process {configured_child:.0f} / {active_child:.0f} MiB, "
                     f"{left_over:.0f} MiB after cleanup)" if mode == "child" else "")
            print(f"cycle {cycle}: node configured {configured:.0f} MiB, active after {args.pairs} pairs "
                  f"{active:.0f} MiB, after cleanup {after_cleanup[-1]:.0f} MiB{child}")
        last = after_cleanup[-1]
        shared = rss_mib(process.pid, "RssShmem")
        print(f"  of which shared memory (DDS shared-memory transport segments): {shared:.1f} MiB "
              f"now, {unconfigured_shared:.1f} MiB unconfigured")
        print(f"backend_process {mode}: after {args.cycles} cycles {last:.0f} MiB = "
              f"{100 * last / unconfigured:.0f} % of the unconfigured {unconfigured:.0f} MiB "
              f"(goal: <= 110 %); {len(depth)} depth images received")
    finally:
        node.destroy_node()
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            process.wait(20)
        except subprocess.TimeoutExpired:
            process.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())
