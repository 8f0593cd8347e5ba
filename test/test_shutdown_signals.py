"""Ctrl-C under `ros2 launch` reaches the node twice (terminal process group + launch's own SIGINT),
and launch escalates to SIGTERM: the installed depth_node exits 0 without a traceback either way."""

import os
import signal
import subprocess
import time

import pytest

pytest.importorskip("rclpy")

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _executable(name):
    from ament_index_python.packages import get_package_prefix

    path = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", name)
    assert os.access(path, os.X_OK), f"{path} is not installed (scripts/setup.sh installs it)"
    return path


def _started(executable, node_name, ros_context):
    import rclpy

    process = subprocess.Popen([_executable(executable), "--ros-args", "-r", f"__node:={node_name}",
                                "-r", f"left/image_rect:=/{node_name}/left"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    probe = rclpy.create_node(f"{node_name}_probe", context=ros_context)
    try:
        deadline = time.monotonic() + 40
        while not probe.count_subscribers(f"/{node_name}/left") and time.monotonic() < deadline:
            if process.poll() is not None:
                break
            time.sleep(0.1)
        subscribed = probe.count_subscribers(f"/{node_name}/left") > 0
    finally:
        probe.destroy_node()
    if not subscribed:
        process.kill()
        pytest.fail(f"{executable} never subscribed: {process.communicate()}")
    return process


@pytest.mark.timeout(90)
@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM], ids=["sigint-sigint", "sigint-sigterm"])
def test_depth_node_exits_0_on_two_stop_signals_50_ms_apart(ros_context, second):
    process = _started("depth_node", f"depth_node_signals_{second.name.lower()}", ros_context)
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
