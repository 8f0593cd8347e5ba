"""depth_lifecycle_node (the installed executable) driven through its lifecycle services from a client
node: configure / activate / deactivate / cleanup / shutdown, and a configure that fails."""

import os
import signal
import subprocess
import time

import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from fault_harness import child_pids as _backend_children  # noqa: E402
from lifecycle_msgs.msg import State, Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from ccnext_ros.conversions import stamp_to_ns  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SECOND = 1_000_000_000


def _executable():
    from ament_index_python.packages import get_package_prefix

    path = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", "depth_lifecycle_node")
    assert os.access(path, os.X_OK), f"{path} is not installed (scripts/setup.sh installs it)"
    return path


class Client:
    """A node calling <name>/change_state and <name>/get_state, and publishing the synthetic pair."""

    def __init__(self, context, name, namespace):
        import rclpy

        self.node = rclpy.create_node(f"{name}_client", context=context, namespace=namespace)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.change = self.node.create_client(ChangeState, f"{name}/change_state")
        self.get = self.node.create_client(GetState, f"{name}/get_state")
        self.pubs = {topic: self.node.create_publisher(t, topic, 10) for topic, t in (
            ("left/image_rect", Image), ("right/image_rect", Image),
            ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo))}
        self.depth = []
        self.node.create_subscription(Image, "depth", self.depth.append, 10)

    def _call(self, client, request, timeout=30.0):
        assert client.wait_for_service(timeout_sec=timeout), f"{client.srv_name} never appeared"
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=timeout)
        assert future.done(), f"{client.srv_name} did not answer"
        return future.result()

    def state(self):
        return self._call(self.get, GetState.Request()).current_state.id

    def transition(self, transition_id):
        request = ChangeState.Request()
        request.transition.id = transition_id
        return self._call(self.change, request).success

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not condition():
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def depth_for(self, stamp):
        infos = scene.camera_info_msgs(stamp)
        self.pubs["left/camera_info"].publish(infos[0])
        self.pubs["right/camera_info"].publish(infos[1])
        left, right = scene.pair_msgs(stamp)
        self.pubs["left/image_rect"].publish(left)
        self.pubs["right/image_rect"].publish(right)
        return self.spin_until(lambda: any(stamp_to_ns(m.header.stamp) == stamp for m in self.depth), 5.0)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def _start(*ros_args):
    return subprocess.Popen([_executable(), "--ros-args", *ros_args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)


def _stop(process):
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
    try:
        _, stderr = process.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        _, stderr = process.communicate()
    return stderr


@pytest.mark.timeout(150)
def test_lifecycle_transitions_open_and_close_the_pipeline(ros_context):
    ns = "/lifecycle_test"
    process = _start("-r", f"__ns:={ns}", "-p", f"disparity_range:={scene.SGBM_RANGE}",
                     "-p", "correlation_window_size:=5", "-p", "image_qos_reliability:=reliable")
    client = Client(ros_context, "depth_lifecycle_node", ns)
    try:
        assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert client.node.count_subscribers(f"{ns}/left/image_rect") == 0
        assert client.transition(Transition.TRANSITION_CONFIGURE)
        assert client.state() == State.PRIMARY_STATE_INACTIVE
        assert client.node.count_subscribers(f"{ns}/left/image_rect") == 0      # inactive: no inputs

        assert client.transition(Transition.TRANSITION_ACTIVATE)
        assert client.state() == State.PRIMARY_STATE_ACTIVE
        assert client.spin_until(lambda: client.node.count_subscribers(f"{ns}/left/image_rect") == 1
                                 and client.node.count_publishers(f"{ns}/depth") == 1)
        stamp = 100 * SECOND
        while not client.depth_for(stamp) and stamp < 110 * SECOND:
            stamp += SECOND
        assert client.depth, "no depth while active"

        assert client.transition(Transition.TRANSITION_DEACTIVATE)
        assert client.state() == State.PRIMARY_STATE_INACTIVE
        assert client.spin_until(lambda: client.node.count_subscribers(f"{ns}/left/image_rect") == 0
                                 and client.node.count_publishers(f"{ns}/depth") == 0)
        assert client.transition(Transition.TRANSITION_CLEANUP)
        assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
        # configure again after cleanup (the parameters are declared already) and activate
        assert client.transition(Transition.TRANSITION_CONFIGURE)
        assert client.transition(Transition.TRANSITION_ACTIVATE)
        assert client.spin_until(lambda: client.node.count_subscribers(f"{ns}/left/image_rect") == 1)
        assert client.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
        assert client.state() == State.PRIMARY_STATE_FINALIZED
        assert client.spin_until(lambda: client.node.count_subscribers(f"{ns}/left/image_rect") == 0)
    finally:
        client.close()
        stderr = _stop(process)
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    assert "backend sgbm" in stderr and "deactivated" in stderr and "cleaned up" in stderr


@pytest.mark.timeout(90)
def test_configure_with_unusable_weights_fails_with_the_cause(ros_context, tmp_path):
    weights = tmp_path / "not_a_checkpoint.pt"
    weights.write_text("these are not weights\n")
    process = _start("-r", "__node:=lifecycle_bad_weights", "-p", f"weights:={weights}")
    client = Client(ros_context, "lifecycle_bad_weights", "/")
    try:
        assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert not client.transition(Transition.TRANSITION_CONFIGURE)
        assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert not client.transition(Transition.TRANSITION_CONFIGURE)       # again: same cause, no crash
        assert process.poll() is None
    finally:
        client.close()
        stderr = _stop(process)
    failures = [line for line in stderr.splitlines() if "configure failed:" in line]
    assert len(failures) == 2 and str(weights) in failures[0], stderr
    assert "Traceback" not in stderr and process.returncode == 0, stderr


def _start_ccnext(weights, *ros_args):
    """depth_lifecycle_node with ccnext on `weights`, on the CPU at a small network size."""
    return _start(*ros_args, "-p", f"weights:={weights}", "-p", "device:=cpu", "-p", "input_width:=128",
                  "-p", "input_height:=64")


def _maps_torch(pid):
    with open(f"/proc/{pid}/maps") as maps:
        return "libtorch_cpu" in maps.read()


@pytest.mark.timeout(240)
def test_ccnext_runs_in_a_child_that_cleanup_ends(ros_context, random_checkpoint):
    """backend_process auto: the lifecycle node's ccnext backend is a child process; cleanup ends it,
    so the node never maps torch and is back to its unconfigured make-up (the memory figures are
    scripts/bench_lifecycle_memory.py's)."""
    ns = "/lifecycle_child"
    process = _start_ccnext(random_checkpoint, "-r", f"__ns:={ns}", "-p", "image_qos_reliability:=reliable")
    client = Client(ros_context, "depth_lifecycle_node", ns)
    try:
        assert client.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert _backend_children(process.pid) == []
        children = []
        for cycle in range(2):
            assert client.transition(Transition.TRANSITION_CONFIGURE)
            (child,) = _backend_children(process.pid)
            children.append(child)
            assert client.transition(Transition.TRANSITION_ACTIVATE)
            assert client.spin_until(lambda: client.node.count_subscribers(f"{ns}/left/image_rect") == 1)
            stamp = first = (100 + 20 * cycle) * SECOND   # new stamps: depth_for waits for this cycle's
            while not client.depth_for(stamp) and stamp < first + 10 * SECOND:
                stamp += SECOND
            assert client.depth and stamp_to_ns(client.depth[-1].header.stamp) >= first, "no depth this cycle"
            assert client.transition(Transition.TRANSITION_DEACTIVATE)
            assert client.transition(Transition.TRANSITION_CLEANUP)
            assert _backend_children(process.pid) == []
            assert not _maps_torch(process.pid)
        assert children[0] != children[1]
    finally:
        client.close()
        stderr = _stop(process)
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    assert stderr.count("in child process") == 2, stderr


@pytest.mark.timeout(120)
def test_backend_process_inline_keeps_ccnext_in_the_node(ros_context, random_checkpoint):
    process = _start_ccnext(random_checkpoint, "-r", "__node:=lifecycle_inline",
                            "-p", "backend_process:=inline")
    client = Client(ros_context, "lifecycle_inline", "/")
    try:
        assert client.transition(Transition.TRANSITION_CONFIGURE)
        assert _backend_children(process.pid) == [] and _maps_torch(process.pid)
    finally:
        client.close()
        stderr = _stop(process)
    assert process.returncode == 0 and "Traceback" not in stderr, stderr
    assert "in child process" not in stderr


@pytest.mark.timeout(120)
def test_ctrl_c_to_the_process_group_ends_node_and_backend_process_quietly(ros_context,
                                                                           random_checkpoint):
    """A terminal's Ctrl-C reaches the node and its backend process at once: the child ignores it and
    ends when the node closes it; no traceback from either, exit 0, no process left."""
    weights = random_checkpoint
    process = subprocess.Popen([_executable(), "--ros-args", "-r", "__node:=lifecycle_ctrl_c", "-p",
                                f"weights:={weights}", "-p", "device:=cpu", "-p", "input_width:=128",
                                "-p", "input_height:=64"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=REPO, start_new_session=True)
    client = Client(ros_context, "lifecycle_ctrl_c", "/")
    try:
        assert client.transition(Transition.TRANSITION_CONFIGURE)
        assert client.transition(Transition.TRANSITION_ACTIVATE)
        (child,) = _backend_children(process.pid)
        os.killpg(process.pid, signal.SIGINT)
        _, stderr = process.communicate(timeout=30)
    finally:
        client.close()
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    deadline = time.monotonic() + 5
    while os.path.exists(f"/proc/{child}") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not os.path.exists(f"/proc/{child}"), "the backend process outlived the node"


@pytest.mark.timeout(180)
def test_a_killed_backend_process_is_replaced_and_depth_resumes(ros_context, random_checkpoint):
    """The backend dies (OOM killer, a native crash): the node names it in one warning, stays up,
    and the next pair starts a new backend process (a start-up: seconds, torch is imported again)."""
    ns = "/lifecycle_killed_backend"
    process = _start_ccnext(random_checkpoint, "-r", f"__ns:={ns}", "-p", "image_qos_reliability:=reliable")
    client = Client(ros_context, "depth_lifecycle_node", ns)
    try:
        assert client.transition(Transition.TRANSITION_CONFIGURE)
        assert client.transition(Transition.TRANSITION_ACTIVATE)
        assert client.spin_until(lambda: client.node.count_subscribers(f"{ns}/left/image_rect") == 1)
        stamp = 100 * SECOND
        while not client.depth_for(stamp) and stamp < 110 * SECOND:
            stamp += SECOND
        (first,) = _backend_children(process.pid)
        os.kill(first, signal.SIGKILL)
        resumed_from = stamp = 200 * SECOND
        while stamp < 240 * SECOND:
            client.depth_for(stamp)
            if any(stamp_to_ns(m.header.stamp) > resumed_from for m in client.depth):
                break
            stamp += SECOND
        assert any(stamp_to_ns(m.header.stamp) > resumed_from for m in client.depth), "depth never resumed"
        (second,) = _backend_children(process.pid)
        assert second != first and process.poll() is None
    finally:
        client.close()
        stderr = _stop(process)
    assert process.returncode == 0 and "Traceback" not in stderr, stderr
    failures = [line for line in stderr.splitlines() if "backend failed" in line]
    assert len(failures) == 1 and "the backend process ended (signal 9)" in failures[0], stderr
