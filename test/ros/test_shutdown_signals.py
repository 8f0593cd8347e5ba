"""Ctrl-C under `ros2 launch` reaches the node twice (terminal process group + launch's own SIGINT),
and launch escalates to SIGTERM: the installed depth_node and depth_lifecycle_node exit 0 without a
traceback either way. (The ccnext-bag tools' signal handling belongs to ccnext_ros/bag/signals.py.)"""

import os
import signal
import subprocess
import time

import pytest

pytest.importorskip("rclpy")

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _executable(name):
    from ament_index_python.packages import get_package_prefix

    path = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", name)
    assert os.access(path, os.X_OK), f"{path} is not installed (scripts/setup.sh installs it)"
    return path


def _started(executable, node_name, ros_context):
    """Start `executable` and wait until it is up: depth_node subscribed, the lifecycle node serving."""
    import rclpy

    process = subprocess.Popen([_executable(executable), "--ros-args", "-r", f"__node:={node_name}",
                                "-r", f"left/image_rect:=/{node_name}/left"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    probe = rclpy.create_node(f"{node_name}_probe", context=ros_context)

    def up():
        if executable == "depth_lifecycle_node":   # unconfigured: no topics, its lifecycle services
            return any(name == f"/{node_name}/get_state" for name, _ in probe.get_service_names_and_types())
        return probe.count_subscribers(f"/{node_name}/left") > 0

    try:
        deadline = time.monotonic() + 40
        while not up() and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.1)
        ready = up()
    finally:
        probe.destroy_node()
    if not ready:
        process.kill()
        pytest.fail(f"{executable} never came up: {process.communicate()}")
    return process


@pytest.mark.timeout(90)
@pytest.mark.parametrize("executable", ["depth_node", "depth_lifecycle_node"])
@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM], ids=["sigint-sigint", "sigint-sigterm"])
def test_node_exits_0_on_two_stop_signals_50_ms_apart(ros_context, executable, second):
    process = _started(executable, f"{executable}_signals_{second.name.lower()}", ros_context)
    try:
        process.send_signal(signal.SIGINT)
        time.sleep(0.05)
        if process.poll() is None:
            process.send_signal(second)
        _, stderr = process.communicate(timeout=20)
        assert process.returncode == 0, stderr
        assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


_STOPPED_RIGHT_AFTER_START = """
import sys, rclpy
from ccnext_ros.{module} import {cls}, run_node

class StoppedRightAfterStart({cls}):
    def __init__(self):
        super().__init__()
        rclpy.try_shutdown()   # what a SIGTERM between building the node and spinning does

sys.exit(run_node(StoppedRightAfterStart, []))
"""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("module, cls", [("depth_node", "DepthNode"),
                                         ("depth_lifecycle_node", "DepthLifecycleNode")])
def test_stop_right_after_the_node_is_built_exits_0_quietly(module, cls):
    """The window CI once hit: the context ends before the executor exists (rclpy.spin builds it
    lazily and its half-built __del__ printed an AttributeError traceback)."""
    import sys

    code = _STOPPED_RIGHT_AFTER_START.format(module=module, cls=cls)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=50)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr and "Exception ignored" not in done.stderr, done.stderr
    if module == "depth_node":   # the unconfigured lifecycle node has no totals to print
        assert "totals:" in done.stderr
