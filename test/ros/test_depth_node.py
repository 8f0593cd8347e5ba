"""depth_node in-process with rclpy (localhost DDS from conftest) and as its installed executable."""

import os
import re
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402
from stereo_msgs.msg import DisparityImage  # noqa: E402

from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher  # noqa: E402
from ccnext_ros.conversions import cloud_to_arrays, image_to_array, stamp_to_ns  # noqa: E402
from ccnext_ros.depth_node import DepthNode, LatestMailbox  # noqa: E402

pytestmark = [pytest.mark.ros]
SECOND = 1_000_000_000
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NODE_PARAMS = {"disparity_range": scene.SGBM_RANGE, "correlation_window_size": 5, "status_period_s": 0.0,
               "warning_throttle_s": 0.0, "image_qos_depth": 10}
OUTPUTS = {"depth": Image, "depth/camera_info": CameraInfo, "disparity": DisparityImage,
           "points2": PointCloud2}


class CountingSgbm(SgbmMatcher):
    """The sgbm backend, counting calls and optionally slowed down (simulates a slow network)."""

    def __init__(self, delay_s=0.0):
        super().__init__(SgbmConfig(disparity_range=scene.SGBM_RANGE, correlation_window_size=5))
        self.calls, self.delay_s = 0, delay_s

    def compute(self, left, right):
        self.calls += 1
        time.sleep(self.delay_s)
        return super().compute(left, right)


class Harness:
    """A DepthNode plus a helper node that publishes the inputs and records the outputs."""

    def __init__(self, context, backend=None, outputs=tuple(OUTPUTS), cli_args=None, input_topics=None,
                 **params):
        overrides = [Parameter(k, value=v) for k, v in {**NODE_PARAMS, **params}.items()]
        self.node = DepthNode(context=context, backend=backend, parameter_overrides=overrides,
                              cli_args=cli_args)
        self.io = Node("depth_node_test_io", context=context)
        # {"left/image_rect": (type, topic), ...}: where the inputs are published (default: the node's names)
        kinds = (("image_rect", Image), ("camera_info", CameraInfo))
        input_topics = input_topics or {f"{side}/{kind}": (msg_type, f"{side}/{kind}")
                                        for side in ("left", "right") for kind, msg_type in kinds}
        self.pubs = {name: self.io.create_publisher(msg_type, topic, 10)
                     for name, (msg_type, topic) in input_topics.items()}
        self.received = {name: [] for name in OUTPUTS}
        self.subs = [self._subscribe(name) for name in outputs]
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.io)

    def _subscribe(self, name):
        return self.io.create_subscription(OUTPUTS[name], name, self.received[name].append, 10)

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def wait_connected(self):
        assert self.spin_until(lambda: all(p.get_subscription_count() > 0 for p in self.pubs.values()))
        # auto reliability: the node re-subscribes reliable within a graph poll (the publishers are reliable)
        assert self.spin_until(lambda: all(entry.auto is None or entry.reliability == "reliable"
                                           for entry in self.node._inputs.values()))
        assert self.spin_until(lambda: all(p.get_subscription_count() > 0 for p in self.pubs.values()))
        if self.subs:
            assert self.spin_until(lambda: self.node._selection().any)

    def publish_infos(self, stamp_ns=0, infos=None):
        left, right = infos or scene.camera_info_msgs(stamp_ns)
        self.pubs["left/camera_info"].publish(left)
        self.pubs["right/camera_info"].publish(right)
        self.spin_until(lambda: False, timeout=0.1)  # infos first, then the images

    def publish_pair(self, stamp_ns, left=None, right=None):
        default_left, default_right = scene.pair_msgs(stamp_ns)
        self.pubs["left/image_rect"].publish(left or default_left)
        self.pubs["right/image_rect"].publish(right or default_right)

    def depth_for(self, stamp_ns, timeout=10.0, topic="depth"):
        """The `topic` output for a good pair stamped `stamp_ns` (+1 ns per retry: best-effort input)."""
        found = []

        def arrived():
            found[:] = [m for m in self.received[topic] if stamp_to_ns(m.header.stamp) == stamp_ns]
            return bool(found)

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.publish_infos(stamp_ns)
            self.publish_pair(stamp_ns)
            if self.spin_until(arrived, timeout=1.0):
                return found[0]
            stamp_ns += 1  # a lost message is retried with a fresh stamp
        return None

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.io.destroy_node()


@pytest.fixture
def harness_factory(ros_context):
    made = []

    def make(**kwargs):
        made.append(Harness(ros_context, **kwargs))
        made[-1].wait_connected()
        return made[-1]

    yield make
    for harness in made:
        harness.close()


def _wait_stamp(harness, topic, stamp_ns, timeout=5.0):
    def match():
        return [m for m in harness.received[topic] if stamp_to_ns(m.header.stamp) == stamp_ns]
    assert harness.spin_until(lambda: bool(match()), timeout), f"no {topic} for stamp {stamp_ns}"
    return match()[0]


@pytest.mark.timeout(60)
def test_known_scene_gives_depth_and_points(harness_factory):
    harness = harness_factory()
    depth_msg = harness.depth_for(7 * SECOND + 123)
    assert depth_msg is not None
    stamp = stamp_to_ns(depth_msg.header.stamp)
    cloud_msg = _wait_stamp(harness, "points2", stamp)
    info_msg = _wait_stamp(harness, "depth/camera_info", stamp)
    disparity_msg = _wait_stamp(harness, "disparity", stamp)
    for msg in (depth_msg, cloud_msg, info_msg, disparity_msg):
        assert msg.header.frame_id == scene.FRAME
    depth = image_to_array(depth_msg)
    assert depth_msg.encoding == "32FC1" and depth.shape == (scene.HEIGHT, scene.WIDTH)
    assert scene.depth_accuracy(depth) >= 0.9
    # One point per pixel, NaN exactly where the depth is invalid, z equal to the depth.
    assert cloud_msg.height * cloud_msg.width == scene.HEIGHT * scene.WIDTH and not cloud_msg.is_dense
    cloud = cloud_to_arrays(cloud_msg)
    np.testing.assert_array_equal(np.isnan(cloud["z"]), np.isnan(depth))
    np.testing.assert_array_equal(np.isnan(cloud["x"]), np.isnan(depth))
    np.testing.assert_allclose(cloud["z"][np.isfinite(depth)], depth[np.isfinite(depth)])
    assert np.isnan(depth).sum() > 0  # the unmatched left border
    assert disparity_msg.t == pytest.approx(scene.BASELINE) and disparity_msg.f == pytest.approx(scene.FX)
    assert harness.node.published >= 1 and not harness.node.warnings


def _bad_encoding(stamp):
    left, right = scene.pair_msgs(stamp)
    left.encoding = "yuv422_odd"
    return {"pair": (left, right)}


def _short_data(stamp):
    left, right = scene.pair_msgs(stamp)
    right.data = bytes(right.data)[: len(right.data) // 2]
    return {"pair": (left, right)}


def _size_mismatch(stamp):
    left, _ = scene.pair_msgs(stamp)
    return {"pair": (left, scene.image_msg(scene.texture(height=32, width=80), stamp))}


def _calibration(change):
    def make(stamp):
        left, right = scene.camera_info_msgs(stamp)
        change(left, right)
        return {"infos": (left, right), "pair": scene.pair_msgs(stamp)}
    return make


def _zero_k(left, right):
    left.k, left.p = [0.0] * 9, [0.0] * 12


def _nan_k(left, right):
    right.k[4] = float("nan")


def _negative_baseline(left, right):
    left.p, right.p = right.p.copy(), left.p.copy()


MALFORMED = {
    "unsupported encoding": (_bad_encoding, "encoding", "left/image_rect: unsupported image encoding"),
    "data shorter than step*height": (_short_data, "encoding", "right/image_rect: rgb8 image data has"),
    "left/right size mismatch": (_size_mismatch, "size", "left/right size mismatch"),
    "zero K": (_calibration(_zero_k), "calibration", "fx must be > 0"),
    "NaN in K": (_calibration(_nan_k), "calibration", "non-finite"),
    "baseline <= 0": (_calibration(_negative_baseline), "calibration", "swapped"),
}


@pytest.mark.timeout(120)
def test_malformed_inputs_warn_and_the_node_recovers(harness_factory):
    harness = harness_factory()
    node = harness.node
    # No camera_info yet: a warning naming the topic, no output.
    harness.publish_pair(1 * SECOND)
    assert harness.spin_until(lambda: node.warning_counts["calibration"] > 0)
    assert any("camera_info: no camera_info received yet" in w for w in node.warnings)
    assert harness.depth_for(2 * SECOND) is not None

    stamp = 10 * SECOND
    for name, (make, kind, text) in MALFORMED.items():
        before = node.warning_counts[kind]
        bad = make(stamp)
        harness.publish_infos(stamp, bad.get("infos"))
        harness.publish_pair(stamp, *bad["pair"])
        assert harness.spin_until(lambda k=kind, b=before: node.warning_counts[k] > b), name
        assert any(text in w for w in node.warnings), (name, list(node.warnings)[-3:])
        good = harness.depth_for(stamp + SECOND // 2)
        assert good is not None, f"no depth after {name}"
        assert scene.depth_accuracy(image_to_array(good)) >= 0.9
        stamp += SECOND

    # Non-monotonic stamps: an image older than the last one of its camera (a bag restarted).
    before = node.warning_counts["stamp"]
    left, _ = scene.pair_msgs(SECOND)
    harness.pubs["left/image_rect"].publish(left)
    assert harness.spin_until(lambda: node.warning_counts["stamp"] > before)
    assert any("left/image_rect: non-monotonic stamps" in w for w in node.warnings)
    assert harness.depth_for(2 * SECOND + 5) is not None  # the new, earlier timeline pairs again


@pytest.mark.timeout(60)
def test_no_subscribers_no_inference(ros_context):
    backend = CountingSgbm()
    harness = Harness(ros_context, backend=backend, outputs=())
    try:
        harness.wait_connected()
        for i in range(5):
            harness.publish_infos(i * SECOND)
            harness.publish_pair(i * SECOND)
        harness.spin_until(lambda: False, timeout=1.0)
        assert backend.calls == 0 and harness.node.published == 0
        harness.subs.append(harness._subscribe("points2"))  # somebody wants the cloud now
        assert harness.spin_until(lambda: harness.node._selection().points)
        assert not harness.node._selection().depth
        assert harness.depth_for(10 * SECOND, topic="points2") is not None
        assert backend.calls >= 1 and not harness.received["depth"]
    finally:
        harness.close()


@pytest.mark.timeout(60)
def test_slow_backend_keeps_only_the_newest_pair(harness_factory):
    backend = CountingSgbm(delay_s=0.25)
    harness = harness_factory(backend=backend, image_qos_reliability="reliable")
    harness.publish_infos()
    stamps = [(20 + i) * SECOND for i in range(12)]
    for stamp in stamps:  # 12 pairs at ~50 Hz into a backend that manages 4 per second
        harness.publish_pair(stamp)
        harness.spin_until(lambda: False, timeout=0.02)
    assert harness.spin_until(lambda: any(stamp_to_ns(m.header.stamp) == stamps[-1]
                                          for m in harness.received["depth"]), timeout=10)
    published = [stamp_to_ns(m.header.stamp) for m in harness.received["depth"]]
    assert published == sorted(published) and len(published) < len(stamps)
    # Every complete pair was either computed or replaced by a newer one while the backend was busy.
    assert harness.node.pairs_total >= len(stamps) - 2  # reliable input; 2 spare for a starved executor
    assert harness.node._mailbox.dropped == harness.node.pairs_total - backend.calls > 0


def test_mailbox_keeps_the_newest_item():
    mailbox = LatestMailbox()
    assert mailbox.get(timeout=0.01) is None
    assert not mailbox.put(1) and mailbox.put(2) and mailbox.put(3)
    assert mailbox.get(timeout=0.01) == 3 and mailbox.dropped == 2
    got = []
    reader = threading.Thread(target=lambda: got.append(mailbox.get()))
    reader.start()
    mailbox.put(4)
    reader.join(2)
    assert got == [4]
    reader = threading.Thread(target=lambda: got.append(mailbox.get()))
    reader.start()
    mailbox.close()  # wakes a waiting reader
    reader.join(2)
    assert got == [4, None] and not reader.is_alive()


def _executable():
    from ament_index_python.packages import get_package_prefix

    path = os.path.join(get_package_prefix("ccnext_ros"), "lib", "ccnext_ros", "depth_node")
    assert os.access(path, os.X_OK), f"{path} is not installed (pip install -e . installs it)"
    return path


@pytest.mark.timeout(90)
def test_installed_executable_with_params_file(ros_context, tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n"
                      f"    disparity_range: {scene.SGBM_RANGE}\n    correlation_window_size: 5\n"
                      "    status_period_s: 0.5\n    image_qos_reliability: reliable\n")
    process = subprocess.Popen([_executable(), "--ros-args", "--params-file", str(params),
                                "-r", "__node:=depth_node_under_test"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    io = Node("depth_node_process_test_io", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(io)
    try:
        pubs = {name: io.create_publisher(t, name, 10) for name, t in (
            ("left/image_rect", Image), ("right/image_rect", Image),
            ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo))}
        depth = []
        io.create_subscription(Image, "depth", depth.append, 10)
        deadline = time.monotonic() + 60
        stamp = 100 * SECOND
        while not depth and time.monotonic() < deadline and process.poll() is None:
            infos = scene.camera_info_msgs(stamp)
            pubs["left/camera_info"].publish(infos[0])
            pubs["right/camera_info"].publish(infos[1])
            left, right = scene.pair_msgs(stamp)
            pubs["left/image_rect"].publish(left)
            pubs["right/image_rect"].publish(right)
            end = time.monotonic() + 0.5
            while not depth and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            stamp += SECOND
        assert depth, f"no depth from the process; rc={process.poll()}"
        assert scene.depth_accuracy(image_to_array(depth[0])) >= 0.9
        time.sleep(0.6)  # one status period
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=15)
        assert process.returncode == 0, stderr
        assert "Traceback" not in stderr
        assert "backend sgbm" in stderr and "no CCNeXt weights configured" in stderr
        assert "status: input" in stderr and "median latency" in stderr
        # the backend's part of the latency beside it, once something was published
        assert re.search(r"median latency \d+ ms \(queued \d+ ms, backend \d+ ms\)", stderr), stderr[-2000:]
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        executor.shutdown()
        io.destroy_node()


@pytest.mark.timeout(60)
def test_sigterm_exits_cleanly(ros_context):
    process = subprocess.Popen([_executable(), "--ros-args", "-r", "__node:=depth_node_sigterm"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    io = Node("depth_node_sigterm_watcher", context=ros_context)
    try:
        deadline = time.monotonic() + 30
        while io.count_subscribers("left/image_rect") == 0 and time.monotonic() < deadline:
            assert process.poll() is None, process.communicate()[1]
            time.sleep(0.1)
        assert io.count_subscribers("left/image_rect") > 0, "the node never subscribed"
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=15)
        assert process.returncode == 0, stderr
        assert "Traceback" not in stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        io.destroy_node()


class FailingOnce(CountingSgbm):
    def compute(self, left, right):
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("simulated out of memory")
        return SgbmMatcher.compute(self, left, right)


@pytest.mark.timeout(60)
def test_backend_failure_is_a_warning_not_a_dead_worker(harness_factory):
    harness = harness_factory(backend=FailingOnce())
    harness.publish_infos(SECOND)
    harness.publish_pair(SECOND)
    assert harness.spin_until(lambda: harness.node.warning_counts["backend"] == 1)
    assert "RuntimeError: simulated out of memory" in harness.node.warnings[-1]
    assert harness.depth_for(2 * SECOND) is not None


class _RecordingLogger:
    def __init__(self):
        self.lines = []

    def warning(self, message, **kwargs):
        self.lines.append(message)

    info = warning


def test_warnings_are_throttled_per_topic_and_problem(ros_context):
    from ccnext_ros.processor import InputError

    node = DepthNode(context=ros_context, backend=CountingSgbm(),
                     parameter_overrides=[Parameter("warning_throttle_s", value=60.0)])
    try:
        logger = _RecordingLogger()
        node.get_logger = lambda: logger
        for _ in range(3):
            node._warn(InputError("left/image_rect", "unsupported image encoding 'x'", "encoding"))
        node._warn(InputError("right/image_rect", "unsupported image encoding 'x'", "encoding"))
        node._warn(InputError("left/image_rect", "non-monotonic stamps: repeated stamp", "stamp"))
        assert len(node.warnings) == 5 and node.warning_counts == {"encoding": 4, "stamp": 1}
        # One line per (topic, problem kind); the repeats wait for the next report.
        assert logger.lines == ["left/image_rect: unsupported image encoding 'x'",
                                "right/image_rect: unsupported image encoding 'x'",
                                "left/image_rect: non-monotonic stamps: repeated stamp"]
        node._last_logged[("left/image_rect", "encoding")] -= 61.0  # the throttle period has passed
        node._warn(InputError("left/image_rect", "unsupported image encoding 'y'", "encoding"))
        assert logger.lines[-1] == ("left/image_rect: unsupported image encoding 'y' "
                                    "(2 more since the last report)")
    finally:
        node.destroy_node()


@pytest.mark.timeout(60)
def test_shutdown_during_inference_is_quiet(ros_context):
    import rclpy

    backend = CountingSgbm(delay_s=0.5)
    harness = Harness(ros_context, backend=backend)
    harness.wait_connected()
    harness.publish_infos(SECOND)
    harness.publish_pair(SECOND)
    assert harness.spin_until(lambda: backend.calls == 1)  # the worker is inside compute now
    errors = []
    previous, threading.excepthook = threading.excepthook, errors.append
    try:
        rclpy.try_shutdown(context=ros_context)  # what SIGINT / SIGTERM do
        harness.node.destroy_node()               # joins the worker
    finally:
        threading.excepthook = previous
    assert not harness.node._worker.is_alive() and not errors
    assert harness.node.published == 0 and not harness.node.warnings
