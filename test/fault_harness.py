"""Pieces for fault tests against a REAL node process: start it, read its log, feed it, watch it.

`NodeProcess` runs an installed executable (depth_node, depth_lifecycle_node) with `--ros-args`,
reads its stdout + stderr line by line on a thread, and answers: alive?, tracebacks?, which lines
since a mark? `StereoRig` is the other side, in the test process: publishers of the four inputs
under the node's namespace (reliable, so nothing is lost on this machine), subscriptions to depth
and disparity with the wall time each arrived, a stamp clock that only goes forward unless told
otherwise, and SetParameters / ChangeState requests sent as one service call each.
Import after conftest (it sets the DDS environment).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import depth_node_scene as scene
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from stereo_msgs.msg import DisparityImage

from ccnext_ros.conversions import stamp_to_ns

REPO = Path(__file__).resolve().parents[1]
SECOND = 1_000_000_000
FRAME_NS = SECOND // 10          # the rig's cameras run at 10 Hz
_TRACEBACK = re.compile(r"Traceback \(most recent call last\)|^\w+(Error|Exception): ", re.M)


def executable(name: str = "depth_node") -> str:
    from ament_index_python.packages import get_package_prefix

    path = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", name)
    assert os.access(path, os.X_OK), f"{path} is not installed (pip install -e . installs it)"
    return path


def child_pids(parent: int, marker: bytes = b"ccnext_core.runtime.isolated") -> list[int]:
    """pids of `parent`'s live (not zombie) children whose command line holds `marker`; by default the
    backend processes (python -m ccnext_core.runtime.isolated)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{entry}/cmdline", "rb") as cmdline:
                command = cmdline.read()
        except OSError:   # ended meanwhile
            continue
        if int(fields[1]) == parent and fields[0] != "Z" and marker in command:
            found.append(int(entry))
    return found


def ros_value(value: bool | int | float | str) -> str:
    """A parameter value as `-p name:=value` writes it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


class NodeProcess:
    """One node executable; `lines` holds its output (stdout and stderr interleaved) as it comes."""

    def __init__(self, name: str, namespace: str, params: dict, program: str = "depth_node",
                 extra_args: tuple[str, ...] = ()) -> None:
        self.name, self.namespace = name, namespace
        args = [executable(program), "--ros-args", "-r", f"__node:={name}", "-r", f"__ns:={namespace}"]
        for key, value in params.items():
            args += ["-p", f"{key}:={ros_value(value)}"]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "RCUTILS_LOGGING_BUFFERED_STREAM": "0",
               "RCUTILS_COLORIZED_OUTPUT": "0"}
        self.process = subprocess.Popen([*args, *extra_args], stdout=subprocess.PIPE,
                                        stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    @property
    def fqn(self) -> str:
        return f"{self.namespace.rstrip('/')}/{self.name}"

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def alive(self) -> bool:
        return self.process.poll() is None

    def mark(self) -> int:
        return len(self.lines)

    def since(self, mark: int) -> list[str]:
        return self.lines[mark:]

    def warnings_since(self, mark: int, text: str) -> list[str]:
        return [line for line in self.since(mark) if "WARN" in line and text in line]

    def tracebacks(self, mark: int = 0) -> list[str]:
        return [line for line in self.since(mark) if _TRACEBACK.search(line)]

    def wait_line(self, text: str, mark: int = 0, timeout: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(text in line for line in self.since(mark)):
                return True
            if not self.alive():
                break
            time.sleep(0.05)
        return any(text in line for line in self.since(mark))

    def stop(self, timeout: float = 20.0) -> int:
        """SIGINT, then the exit code (killed after `timeout`: -9)."""
        if self.alive():
            self.process.send_signal(signal.SIGINT)
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self._reader.join(5)
        return self.process.returncode

    def output(self) -> str:
        return "\n".join(self.lines)


class StereoRig:
    """The cameras and the consumer of one node under `namespace`, in the test's rclpy context."""

    def __init__(self, context, namespace: str, name: str = "fault_rig", outputs: bool = True) -> None:
        self.namespace = namespace.rstrip("/")
        self.node = Node(name, context=context)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {f"{side}/{kind}": self.node.create_publisher(t, f"{self.namespace}/{side}/{kind}", qos)
                     for side in ("left", "right") for kind, t in (("image_rect", Image),
                                                                    ("camera_info", CameraInfo))}
        self.depth: list[tuple[float, Image]] = []         # (monotonic arrival, message)
        self.disparity: list[tuple[float, DisparityImage]] = []
        self._subs = [  # none: the node is idle (nothing computed)
            self.node.create_subscription(Image, f"{self.namespace}/depth",
                                          lambda m: self.depth.append((time.monotonic(), m)), qos),
            self.node.create_subscription(DisparityImage, f"{self.namespace}/disparity",
                                          lambda m: self.disparity.append((time.monotonic(), m)), qos),
        ] if outputs else []
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.stamp = 1000 * SECOND   # the next pair's stamp

    def spin(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=min(0.02, max(deadline - time.monotonic(), 0.0)))

    def spin_until(self, condition, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not condition():
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def wait_connected(self, process: NodeProcess, timeout: float = 60.0) -> bool:
        """Every input has the node subscribed and both outputs have this rig subscribed."""
        def connected() -> bool:
            return (all(p.get_subscription_count() > 0 for p in self.pubs.values())
                    and all(self.node.count_publishers(f"{self.namespace}/{t}") > 0
                            for t in ("depth", "disparity")))
        return self.spin_until(lambda: connected() or not process.alive(), timeout) and connected()

    def next_stamp(self) -> int:
        stamp, self.stamp = self.stamp, self.stamp + FRAME_NS
        return stamp

    def publish(self, stamp: int, left: Image | None = None, right: Image | None = None,
                infos: tuple[CameraInfo, CameraInfo] | None = None,
                sides: tuple[str, ...] = ("left", "right"), with_infos: bool = True) -> None:
        """One frame: camera_infos first (unless not `with_infos`), then the images of `sides`."""
        default_left, default_right = scene.pair_msgs(stamp)
        images = {"left": left or default_left, "right": right or default_right}
        if with_infos:
            info_msgs = infos or scene.camera_info_msgs(stamp)
            for side, info in zip(("left", "right"), info_msgs, strict=True):
                if side in sides:
                    self.pubs[f"{side}/camera_info"].publish(info)
        for side in sides:
            self.pubs[f"{side}/image_rect"].publish(images[side])

    def stream(self, seconds: float, frame=None) -> list[int]:
        """Publish at 10 Hz for `seconds`; `frame(rig, stamp)` publishes one (default: a good pair)."""
        stamps = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            stamp = self.next_stamp()
            (frame or (lambda rig, s: rig.publish(s)))(self, stamp)
            stamps.append(stamp)
            self.spin(FRAME_NS / SECOND)
        return stamps

    def recovery_s(self, timeout: float = 3.0) -> float | None:
        """Good pairs at 10 Hz until depth of one of them arrives: seconds from the first, or None."""
        start = time.monotonic()
        first = self.stamp
        while time.monotonic() - start < timeout:
            self.publish(self.next_stamp())
            self.spin(FRAME_NS / SECOND)
            arrived = [t for t, m in self.depth if stamp_to_ns(m.header.stamp) >= first]
            if arrived:
                return arrived[0] - start
        return None

    def outputs_since(self, start_stamp: int) -> tuple[list[Image], list[DisparityImage]]:
        depth = [m for _, m in self.depth if stamp_to_ns(m.header.stamp) >= start_stamp]
        disparity = [m for _, m in self.disparity if stamp_to_ns(m.header.stamp) >= start_stamp]
        return depth, disparity

    def arrived_after(self, since: float) -> tuple[list[Image], list[DisparityImage]]:
        """Outputs that arrived after monotonic time `since` (whatever their stamps)."""
        return ([m for t, m in self.depth if t >= since], [m for t, m in self.disparity if t >= since])

    def set_parameters(self, node_fqn: str, values: dict, timeout: float = 10.0) -> list:
        """One SetParameters request with all of `values`; the results (one per parameter)."""
        client = self.node.create_client(SetParameters, f"{node_fqn}/set_parameters")
        try:
            assert client.wait_for_service(timeout_sec=timeout), f"{node_fqn}/set_parameters"
            request = SetParameters.Request(parameters=[Parameter(name=k, value=parameter_value(v))
                                                        for k, v in values.items()])
            future = client.call_async(request)
            assert self.spin_until(future.done, timeout), "set_parameters timed out"
            return list(future.result().results)
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def parameter_value(value: bool | int | float | str) -> ParameterValue:
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value)
