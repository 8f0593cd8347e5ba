"""depth_node in a robot stack: live parameters, /diagnostics, the confidence topic and min_confidence
(in-process, localhost DDS from conftest)."""

import time

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("diagnostic_msgs")

import depth_node_scene as scene  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher  # noqa: E402
from ccnext_ros.conversions import image_to_array, stamp_to_ns  # noqa: E402
from ccnext_ros.depth_node import DepthNode  # noqa: E402

pytestmark = [pytest.mark.ros]
SECOND = 1_000_000_000
PARAMS = {"disparity_range": scene.SGBM_RANGE, "correlation_window_size": 5, "status_period_s": 0.0,
          "warning_throttle_s": 0.0, "image_qos_reliability": "reliable"}
INPUTS = {"left/image_rect": Image, "right/image_rect": Image, "left/camera_info": CameraInfo,
          "right/camera_info": CameraInfo}


class Rig:
    """A DepthNode, a publisher of the synthetic pair and subscribers to `outputs`, on one executor."""

    def __init__(self, context, outputs=("depth",), backend=None, namespace="", **params):
        overrides = [Parameter(k, value=v) for k, v in {**PARAMS, **params}.items()]
        self.node = DepthNode(context=context, backend=backend, parameter_overrides=overrides,
                              namespace=namespace)
        self.io = Node("stack_test_io", context=context, namespace=namespace)
        self.pubs = {name: self.io.create_publisher(t, name, 10) for name, t in INPUTS.items()}
        self.received = {name: [] for name in (*outputs, "/diagnostics")}
        for name in outputs:
            self.io.create_subscription(Image, name, self.received[name].append, 10)
        self.io.create_subscription(DiagnosticArray, "/diagnostics", self.received["/diagnostics"].append, 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.io)
        assert self.spin_until(lambda: all(p.get_subscription_count() for p in self.pubs.values()))
        assert self.spin_until(lambda: self.node._selection().any)

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not condition():
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def output_for(self, stamp_ns, topic="depth", left=None):
        """`topic` for one pair stamped `stamp_ns` (the synthetic scene, or `left` as left image)."""
        left_info, right_info = scene.camera_info_msgs(stamp_ns)
        self.pubs["left/camera_info"].publish(left_info)
        self.pubs["right/camera_info"].publish(right_info)
        left_msg, right_msg = scene.pair_msgs(stamp_ns)
        self.pubs["left/image_rect"].publish(left or left_msg)
        self.pubs["right/image_rect"].publish(right_msg)
        found = []

        def arrived():
            found[:] = [m for m in self.received[topic] if stamp_to_ns(m.header.stamp) == stamp_ns]
            return bool(found)

        assert self.spin_until(arrived), f"no {topic} for stamp {stamp_ns}"
        return found[0]

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.io.destroy_node()


@pytest.fixture
def rig_factory(ros_context):
    made = []

    def make(**kwargs):
        made.append(Rig(ros_context, **kwargs))
        return made[-1]

    yield make
    for rig in made:
        rig.close()


def _result(node, name, value):
    [result] = node.set_parameters([Parameter(name, value=value)])
    return result


@pytest.mark.timeout(60)
def test_live_parameters_apply_from_the_next_pair_and_bad_values_are_refused(rig_factory):
    rig = rig_factory()
    node = rig.node
    depth = image_to_array(rig.output_for(10 * SECOND))
    assert scene.depth_accuracy(depth) >= 0.9                     # the scene is at 1.0 m
    assert _result(node, "max_depth", 0.5).successful             # now everything is too far
    later = image_to_array(rig.output_for(11 * SECOND))
    assert np.isnan(later).all() and node.get_parameter("max_depth").value == 0.5

    refused = _result(node, "min_depth", 0.8)                     # min_depth must stay < max_depth
    assert not refused.successful and "min_depth (0.8) must be < max_depth (0.5)" in refused.reason
    assert node.get_parameter("min_depth").value == 0.1 and node.config.min_depth == 0.1
    out_of_range = _result(node, "point_stride", 99)              # the declared range
    assert not out_of_range.successful and node.get_parameter("point_stride").value == 1
    wrong_type = _result(node, "max_depth", 3)                    # an int for a double
    assert not wrong_type.successful
    read_only = _result(node, "backend", "ccnext")
    assert not read_only.successful and "read-only" in read_only.reason
    assert not _result(node, "image_qos_depth", 3).successful

    assert _result(node, "depth_encoding", "16UC1").successful
    assert _result(node, "max_depth", 100.0).successful
    assert rig.output_for(12 * SECOND).encoding == "16UC1"


@pytest.mark.timeout(60)
def test_sgbm_parameters_rebuild_the_matcher_between_pairs(rig_factory):
    rig = rig_factory()
    before = rig.node.processor.backend
    # A range too small for the scene's 12 px (min_disparity 16): nothing matches any more.
    assert _result(rig.node, "min_disparity", 16).successful
    depth = image_to_array(rig.output_for(20 * SECOND))
    assert rig.node.processor.backend is not before
    assert rig.node.processor.backend.config.min_disparity == 16
    assert scene.depth_accuracy(depth) < 0.05
    refused = _result(rig.node, "correlation_window_size", 4)
    assert not refused.successful and "odd" in refused.reason


@pytest.mark.timeout(60)
def test_diagnostics_warn_without_input_and_are_ok_with_depth(rig_factory):
    rig = rig_factory(namespace="/diag_test", status_period_s=0.4)
    statuses = []

    def ours():
        statuses[:] = [s for array in rig.received["/diagnostics"] for s in array.status
                       if s.name == "depth_node: /diag_test"]
        return statuses

    # Publishers exist (this rig), nothing is sent: WARN, naming the cause.
    assert rig.spin_until(lambda: any(s.level == DiagnosticStatus.WARN for s in ours()))
    warn = next(s for s in statuses if s.level == DiagnosticStatus.WARN)
    assert "no input" in warn.message
    values = {kv.key: kv.value for kv in warn.values}
    assert values["input publishers"] == "2" and values["backend"] == "sgbm"
    for i in range(6):
        rig.output_for((30 + i) * SECOND)
    rig.received["/diagnostics"].clear()
    assert rig.spin_until(lambda: any(float({kv.key: kv.value for kv in s.values}["output (1/s)"]) > 0
                                      for s in ours()))
    good = next(s for s in statuses if float({kv.key: kv.value for kv in s.values}["output (1/s)"]) > 0)
    assert good.level == DiagnosticStatus.OK and good.hardware_id == scene.FRAME


@pytest.mark.timeout(60)
def test_status_period_set_live_starts_and_stops_diagnostics(rig_factory):
    rig = rig_factory()                                   # status_period_s 0: no status, no /diagnostics
    rig.spin_until(lambda: False, timeout=0.5)
    assert not rig.received["/diagnostics"]
    assert _result(rig.node, "status_period_s", 0.2).successful
    assert rig.spin_until(lambda: len(rig.received["/diagnostics"]) >= 2)
    assert _result(rig.node, "status_period_s", 0.0).successful
    rig.spin_until(lambda: False, timeout=0.3)
    count = len(rig.received["/diagnostics"])
    rig.spin_until(lambda: False, timeout=0.6)
    assert len(rig.received["/diagnostics"]) == count


class PatchedSgbm(SgbmMatcher):
    """sgbm whose left-view pass gets a wrong patch (rows 20-40, columns 90-120 at 20 px); the
    mirrored pass (the right view) stays right, so only the left-right check can find the patch."""

    def __init__(self):
        super().__init__(SgbmConfig(disparity_range=scene.SGBM_RANGE, correlation_window_size=5))
        self.calls = 0

    def compute(self, left, right):
        self.calls += 1
        disparity = super().compute(left, right)
        if np.array_equal(left, self._left_view):
            disparity[20:40, 90:120] = 20.0
        return disparity

    _left_view = scene.stereo_arrays()[0]


@pytest.mark.timeout(60)
def test_confidence_topic_and_min_confidence_drop_the_inconsistent_patch(rig_factory):
    backend = PatchedSgbm()
    rig = rig_factory(outputs=("depth", "confidence"), backend=backend)
    stamp = 40 * SECOND
    confidence_msg = rig.output_for(stamp, "confidence")
    assert confidence_msg.encoding == "32FC1" and confidence_msg.header.frame_id == scene.FRAME
    assert rig.spin_until(lambda: any(m.header == confidence_msg.header for m in rig.received["depth"]))
    confidence = image_to_array(confidence_msg)
    assert confidence.min() >= 0.0 and confidence.max() <= 1.0
    assert confidence[22:38, 92:118].max() < 0.1                 # the wrong patch
    assert np.median(confidence[4:-4, scene.VALID_FROM:-4]) > 0.9  # the rest of the matchable area
    assert backend.calls >= 2                                     # a second (mirrored) pass

    assert _result(rig.node, "min_confidence", 0.5).successful
    depth = image_to_array(rig.output_for(41 * SECOND))
    assert np.isnan(depth[22:38, 92:118]).all()
    assert scene.depth_accuracy(depth) >= 0.8
    refused = _result(rig.node, "confidence_method", "none")      # min_confidence needs it
    assert not refused.successful and "needs confidence_method lr_check" in refused.reason


@pytest.mark.timeout(60)
def test_no_confidence_subscriber_means_a_single_backend_pass(rig_factory):
    backend = PatchedSgbm()
    rig = rig_factory(backend=backend)
    rig.output_for(50 * SECOND)
    time.sleep(0.2)
    assert backend.calls == 1
    depth = image_to_array(rig.received["depth"][-1])
    assert np.allclose(depth[22:38, 92:118], scene.FX * scene.BASELINE / 20.0)   # the patch is published


# ---------------------------------------------------------------------------------------------
# the processor without a node: post_process and the parameter cross-checks

class MirrorAware:
    """A stand-in for a flip-trained network: 10 px on the pair as given, 20 px on the mirrored pair."""

    name = "ccnext"

    def __init__(self):
        self.left = scene.stereo_arrays()[0]

    def compute(self, left, right):
        mirrored = np.array_equal(left, self.left[:, ::-1])
        return np.full(left.shape[:2], 20.0 if mirrored else 10.0, np.float32)


def test_post_process_blends_the_mirrored_prediction_into_the_disparity():
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import DepthProcessor, OutputSelection

    config = build_config({"backend": "ccnext", "weights": __file__, "post_process": True})
    processor = DepthProcessor(config, MirrorAware())
    for side, info in zip(("left", "right"), scene.camera_info_msgs(SECOND), strict=True):
        processor.add_info(side, info)
    left, right = scene.pair_msgs(SECOND)
    processor.add_image("left", left, 1)
    pair = processor.add_image("right", right, 2)
    out = processor.process(pair, OutputSelection(depth=False, disparity=True, points=False))
    disparity = image_to_array(out.disparity.image)
    width = scene.WIDTH
    assert np.allclose(disparity[:, : width // 20], 20.0)          # left 5 %: the mirrored prediction
    assert np.allclose(disparity[:, -(width // 20):], 10.0)        # right 5 %: the plain one
    assert np.allclose(disparity[:, width // 5: 4 * width // 5], 15.0)


@pytest.mark.parametrize("values, message", [
    ({"post_process": True}, "post_process needs the ccnext backend"),
    ({"min_confidence": 0.3, "confidence_method": "none"}, "needs confidence_method lr_check"),
    ({"min_confidence": 1.5}, "outside"),
])
def test_confidence_parameters_are_checked(values, message):
    from ccnext_ros.params import ParameterError, build_config

    with pytest.raises(ParameterError, match=message):
        build_config(values)
