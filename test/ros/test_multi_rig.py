"""depth_node with parameter `rigs`: several stereo rigs in one node around one backend.

Each rig is checked against a single-rig node given that rig's topics (its namespace) and parameters;
one silent rig and one with a broken calibration leave the others publishing; live changes reach one
rig only; a node-wide parameter set per rig is refused; the lifecycle node cycles with three rigs.
"""

import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from fault_harness import child_pids as _backend_children  # noqa: E402
from lifecycle_msgs.msg import State  # noqa: E402
from rclpy.exceptions import ParameterNotDeclaredException  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from ccnext_ros.conversions import image_to_array, stamp_to_ns  # noqa: E402
from ccnext_ros.depth_lifecycle_node import DepthLifecycleNode  # noqa: E402
from ccnext_ros.depth_node import DepthNode  # noqa: E402
from ccnext_ros.params import ParameterError  # noqa: E402

pytestmark = [pytest.mark.ros]
SECOND = 1_000_000_000
NODE_PARAMS = {"disparity_range": scene.SGBM_RANGE, "correlation_window_size": 5, "status_period_s": 0.0,
               "warning_throttle_s": 0.0, "image_qos_depth": 10, "image_qos_reliability": "reliable"}
# Three rigs with their own calibration, disparity (depth fx * B / d) and texture.
RIGS = {"front": dict(fx=100.0, baseline=0.12, disparity=12, seed=1),
        "rear": dict(fx=80.0, baseline=0.25, disparity=20, seed=2),
        "left": dict(fx=120.0, baseline=0.10, disparity=9, seed=3)}
# One override each: the output encoding, the depth range and sgbm's own search (its own matcher).
OVERRIDES = {"front": {"depth_encoding": "16UC1"}, "rear": {"max_depth": 1.2},
             "left": {"disparity_range": 48}}


class Cameras:
    """A helper node that publishes each rig's inputs under `/<rig>/` and records `/<rig>/depth`."""

    def __init__(self, context, rigs, executor_nodes=()):
        self.io = Node("multi_rig_test_io", context=context)
        self.pubs = {(rig, name): self.io.create_publisher(msg_type, f"/{rig}/{name}", 10)
                     for rig in rigs for name, msg_type in (
                         ("left/image_rect", Image), ("right/image_rect", Image),
                         ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo))}
        self.depth = {rig: [] for rig in rigs}
        self.subs = [self.io.create_subscription(Image, f"/{rig}/depth", self.depth[rig].append, 10)
                     for rig in rigs]
        self.diagnostics = []
        self.io.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.io)
        for node in executor_nodes:
            self.executor.add_node(node)

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def publish(self, rig, stamp_ns, infos=True, images=True):
        spec = RIGS.get(rig, RIGS["front"])
        if infos:
            left, right = scene.camera_info_msgs(stamp_ns, spec["fx"], spec["baseline"])
            self.pubs[(rig, "left/camera_info")].publish(left)
            self.pubs[(rig, "right/camera_info")].publish(right)
            self.spin_until(lambda: False, 0.05)
        if images:
            left, right = scene.pair_msgs(stamp_ns, spec["seed"], disparity=spec["disparity"])
            left.header.frame_id = right.header.frame_id = f"{rig}_left"
            self.pubs[(rig, "left/image_rect")].publish(left)
            self.pubs[(rig, "right/image_rect")].publish(right)

    def depth_for(self, rig, stamp_ns, timeout=15.0):
        """`rig`'s depth for its pair stamped `stamp_ns` (published again until it comes)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.publish(rig, stamp_ns)
            if self.spin_until(lambda: self.found(rig, stamp_ns) is not None, 1.0):
                return self.found(rig, stamp_ns)
        return None

    def found(self, rig, stamp_ns):
        return next((m for m in self.depth[rig] if stamp_to_ns(m.header.stamp) == stamp_ns), None)

    def connected(self, node, rigs):
        return self.spin_until(lambda: all(node.rigs[rig].selection().depth for rig in rigs)
                               and all(p.get_subscription_count() > 0 for (r, _), p in self.pubs.items()
                                       if r in rigs))

    def close(self):
        self.executor.shutdown()
        self.io.destroy_node()


def _overrides(params):
    return [Parameter(name, value=value) for name, value in params.items()]


def _rig_params(rigs, overrides, **more):
    params = {**NODE_PARAMS, "rigs": list(rigs), **more}
    for rig, values in overrides.items():
        params.update({f"{rig}.{name}": value for name, value in values.items()})
    return params


def _depth_array(msg):
    return image_to_array(msg)


@pytest.mark.timeout(180)
def test_three_rigs_match_three_single_rig_nodes_bit_for_bit(ros_context):
    stamp = 5 * SECOND + 77
    node = DepthNode(context=ros_context, parameter_overrides=_overrides(_rig_params(RIGS, OVERRIDES)))
    cameras = Cameras(ros_context, RIGS, [node])
    try:
        assert sorted(node.rigs) == sorted(RIGS)
        assert cameras.connected(node, RIGS)
        together = {rig: cameras.depth_for(rig, stamp) for rig in RIGS}
        # one backend object (sgbm) unless a rig searches otherwise: then it has its own matcher
        backends = {rig: node.rigs[rig].processor.backend for rig in RIGS}
        assert backends["front"] is backends["rear"] is not backends["left"]
        assert backends["left"].config.disparity_range == 48
        assert node.rigs["rear"].config.max_depth == 1.2 and node.rigs["front"].config.max_depth == 100.0
    finally:
        cameras.close()
        node.destroy_node()
    assert all(msg is not None for msg in together.values()), together
    assert together["front"].encoding == "16UC1" and together["rear"].encoding == "32FC1"
    assert together["front"].header.frame_id == "front_left"

    singles = {rig: DepthNode(context=ros_context, namespace=rig, parameter_overrides=_overrides(
        {**NODE_PARAMS, **OVERRIDES[rig]})) for rig in RIGS}
    cameras = Cameras(ros_context, RIGS, singles.values())
    try:
        for single in singles.values():
            assert cameras.spin_until(lambda s=single: s._selection().depth)
        alone = {rig: cameras.depth_for(rig, stamp) for rig in RIGS}
    finally:
        cameras.close()
        for single in singles.values():
            single.destroy_node()
    for rig in RIGS:
        assert alone[rig] is not None, rig
        assert (together[rig].encoding, together[rig].width, together[rig].height) == (
            alone[rig].encoding, alone[rig].width, alone[rig].height)
        assert bytes(together[rig].data) == bytes(alone[rig].data), f"rig {rig}: depth differs"
    depth = {rig: _depth_array(msg) for rig, msg in together.items()}
    assert scene.depth_accuracy(depth["front"] / 1000.0, 1.0) > 0.9          # 16UC1 mm
    assert scene.depth_accuracy(depth["rear"], 80.0 * 0.25 / 20) > 0.9
    assert scene.depth_accuracy(depth["left"], 120.0 * 0.10 / 9, valid_from=48 + 8) > 0.9   # its own range


def _statuses(cameras, name):
    return [s for array in cameras.diagnostics for s in array.status if s.name == name]


@pytest.mark.timeout(120)
def test_a_silent_rig_and_a_broken_calibration_leave_the_others_publishing(ros_context):
    rigs = ("front", "silent", "broken")
    node = DepthNode(context=ros_context, parameter_overrides=_overrides(
        _rig_params(rigs, {}, status_period_s=0.5, warning_throttle_s=60.0)))
    cameras = Cameras(ros_context, rigs, [node])
    try:
        assert cameras.connected(node, rigs)
        for i in range(20):
            stamp = (10 + i) * SECOND
            cameras.publish("front", stamp)
            # broken: the camera_info is half the images' size
            left, right = scene.camera_info_msgs(stamp, width=scene.WIDTH // 2)
            cameras.pubs[("broken", "left/camera_info")].publish(left)
            cameras.pubs[("broken", "right/camera_info")].publish(right)
            cameras.publish("broken", stamp, infos=False)
            cameras.spin_until(lambda: False, 0.1)
        assert cameras.spin_until(lambda: len(cameras.depth["front"]) >= 10, 10.0), cameras.depth["front"]
        assert cameras.depth["silent"] == [] and cameras.depth["broken"] == []
        assert node.rigs["front"].published >= 10 and node.rigs["broken"].published == 0
        broken = [w for w in node.warnings if w.startswith("/broken/left/camera_info")]
        assert broken and "camera_info is 80x64 but the images are 160x64" in broken[0]
        assert not any(w.startswith("/front/") for w in node.warnings), node.warnings
        assert cameras.spin_until(lambda: _statuses(cameras, "depth_node: / rig silent"), 5.0)
        front = _statuses(cameras, "depth_node: / rig front")[-1]
        silent = _statuses(cameras, "depth_node: / rig silent")[-1]
        broken_status = _statuses(cameras, "depth_node: / rig broken")
        assert front.level == DiagnosticStatus.OK and front.hardware_id == "front_left"
        assert silent.level == DiagnosticStatus.WARN and silent.message.startswith("no input for"), silent
        assert any(s.level == DiagnosticStatus.WARN and "/broken/left/camera_info" in s.message
                   for s in broken_status), [s.message for s in broken_status]
        # The totals line the node logs when it stops gives each rig's share (published of pairs)
        totals = node.totals_line()
        share = f"front {node.rigs['front'].published} of {node.rigs['front'].pairs_total}"
        assert totals.endswith(f"; per rig: {share}, silent 0 of 0, broken 0 of 20"), totals
    finally:
        cameras.close()
        node.destroy_node()


@pytest.mark.timeout(120)
def test_a_live_change_reaches_one_rig_only(ros_context):
    rigs = ("front", "rear")
    node = DepthNode(context=ros_context, parameter_overrides=_overrides(
        _rig_params(rigs, {"front": {"max_depth": 50.0}})))
    cameras = Cameras(ros_context, rigs, [node])

    def valid(rig, stamp):
        return float(np.mean(np.isfinite(_depth_array(cameras.depth_for(rig, stamp)))))

    try:
        assert cameras.connected(node, rigs)
        assert valid("front", 1 * SECOND) > 0.5 and valid("rear", 1 * SECOND) > 0.5
        # node-wide: rear follows it, front keeps its own front.max_depth
        assert node.set_parameters([Parameter("max_depth", value=0.5)])[0].successful
        assert valid("rear", 2 * SECOND) == 0.0 and valid("front", 2 * SECOND) > 0.5
        # the rig's own name: that rig only
        assert node.set_parameters([Parameter("front.max_depth", value=0.6)])[0].successful
        assert valid("front", 3 * SECOND) == 0.0
        assert node.rigs["front"].config.max_depth == 0.6 and node.rigs["rear"].config.max_depth == 0.5
        with pytest.raises(ParameterNotDeclaredException):   # a rig's own names are those given at start
            node.set_parameters([Parameter("front.min_depth", value=1.0)])
        bad = node.set_parameters([Parameter("front.max_depth", value=0.01)])      # below min_depth 0.1
        assert not bad[0].successful and "rig front" in bad[0].reason
        assert node.rigs["front"].config.max_depth == 0.6
    finally:
        cameras.close()
        node.destroy_node()


@pytest.mark.parametrize("name", ["weights", "backend", "input_width", "status_period_s", "max_batch"])
def test_a_node_wide_parameter_set_for_one_rig_is_refused_with_one_line(ros_context, name):
    value = {"weights": "/tmp/w.pt", "backend": "sgbm", "input_width": 320, "status_period_s": 1.0,
             "max_batch": 2}[name]
    params = _rig_params(("front", "rear"), {"rear": {name: value}})
    with pytest.raises(ParameterError) as raised:
        DepthNode(context=ros_context, parameter_overrides=_overrides(params))
    text = str(raised.value)
    assert "\n" not in text and text.startswith(f"parameter 'rear.{name}'") and "node-wide" in text


def test_bad_rig_names_and_unknown_rig_parameters_are_refused(ros_context):
    for params, expected in (({"rigs": ["front", "front"]}, "more than once"),
                             ({"rigs": ["front", "max_depth"]}, "is a parameter's name"),
                             ({"rigs": ["2nd"]}, "is not a rig name"),
                             ({"rigs": ["front"], "front.max_dpeth": 3.0}, "did you mean 'front.max_depth'"),
                             ({"rigs": ["front"], "rear.max_depth": 3.0}, "unknown parameter")):
        with pytest.raises(ParameterError, match=expected):
            DepthNode(context=ros_context, parameter_overrides=_overrides({**NODE_PARAMS, **params}))


@pytest.mark.timeout(180)
def test_the_lifecycle_node_cycles_with_three_rigs(ros_context):
    node = DepthLifecycleNode(context=ros_context, parameter_overrides=_overrides(_rig_params(RIGS, {})))
    cameras = Cameras(ros_context, RIGS, [node])
    try:
        for cycle in range(2):
            assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
            backends = {id(rig.processor.backend) for rig in node.rigs.values()}
            assert len(node.rigs) == 3 and len(backends) == 1
            assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
            assert cameras.connected(node, RIGS)
            for rig in RIGS:
                assert cameras.depth_for(rig, (cycle + 1) * SECOND + 1) is not None, (cycle, rig)
            assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
            assert all(not rig.inputs and rig.publishers["depth"] is None for rig in node.rigs.values())
            assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
            assert node.rigs == {}
            assert node._state_machine.current_state[0] == State.PRIMARY_STATE_UNCONFIGURED
    finally:
        cameras.close()
        node.destroy_node()


def test_the_multi_rig_params_file_gives_each_rig_its_overrides(ros_context):
    from pathlib import Path

    config = Path(__file__).resolve().parents[2] / "config" / "multi_rig.yaml"
    node = DepthNode(context=ros_context, cli_args=["--ros-args", "--params-file", str(config)])
    try:
        rigs = node.rigs
        assert list(rigs) == ["front", "rear", "left"]
        assert (rigs["front"].config.max_depth, rigs["rear"].config.max_depth) == (40.0, 20.0)
        assert rigs["rear"].config.depth_encoding == "16UC1"
        assert rigs["front"].config.depth_encoding == "32FC1"
        assert rigs["left"].input_topics["left"].subscribed_image == "/left/left/image_rect/compressed"
        assert rigs["rear"].input_topics["right"].info == "/rear/right/camera_info"
        assert node.get_parameter("front.max_depth").value == 40.0
        assert node.count_publishers("/front/depth") == 1 and node.count_publishers("/depth") == 0
    finally:
        node.destroy_node()


class _SlowBatchedSgbm:
    """A batching backend (not an SgbmMatcher, so the node shares it through its batching queue): sgbm
    per pair, each forward slowed down so that the other rigs' pairs queue behind it."""

    name = "slow_batched"

    def __init__(self, delay_s=0.3):
        from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher

        self.inner = SgbmMatcher(SgbmConfig(disparity_range=scene.SGBM_RANGE, correlation_window_size=5))
        self.delay_s, self.batches = delay_s, []

    def compute(self, left, right):
        return self.compute_batch([left], [right])[0]

    def compute_batch(self, lefts, rights):
        self.batches.append(len(lefts))
        time.sleep(self.delay_s)
        return [self.inner.compute(left, right) for left, right in zip(lefts, rights, strict=True)]


@pytest.mark.timeout(120)
def test_rigs_ready_together_share_one_forward_and_none_starves(ros_context):
    backend = _SlowBatchedSgbm()
    node = DepthNode(context=ros_context, backend=backend,
                     parameter_overrides=_overrides(_rig_params(RIGS, {}, max_batch=0)))   # no cap
    cameras = Cameras(ros_context, RIGS, [node])
    try:
        assert cameras.connected(node, RIGS)
        shared = node.rigs["front"].processor.backend
        assert all(rig.processor.backend is shared for rig in node.rigs.values())
        assert shared.name == "slow_batched"
        for i in range(12):   # every rig at 5 Hz, faster than one forward each: they must batch
            for rig in RIGS:
                cameras.publish(rig, (20 + i) * SECOND // 5)
            cameras.spin_until(lambda: False, 0.2)
        assert cameras.spin_until(lambda: all(len(cameras.depth[rig]) >= 3 for rig in RIGS), 15.0), {
            rig: len(messages) for rig, messages in cameras.depth.items()}
        assert max(backend.batches) >= 2, backend.batches
        counts = [len(cameras.depth[rig]) for rig in RIGS]
        assert max(counts) - min(counts) <= 2, counts   # no rig starves another
    finally:
        cameras.close()
        node.destroy_node()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("lifecycle", [False, True])
def test_max_batch_one_takes_the_rigs_in_turn_and_none_starves(ros_context, lifecycle):
    from ccnext_ros.params import MAX_BATCH_DEFAULT

    backend = _SlowBatchedSgbm(delay_s=0.15)
    params = _overrides(_rig_params(RIGS, {}, max_batch=1))
    if lifecycle:
        node = DepthLifecycleNode(context=ros_context, backend=backend, parameter_overrides=params)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    else:
        node = DepthNode(context=ros_context, backend=backend, parameter_overrides=params)
    cameras = Cameras(ros_context, RIGS, [node])
    try:
        assert cameras.connected(node, RIGS)
        shared = node.rigs["front"].processor.backend
        assert shared.max_batch == 1 and all(rig.processor.backend is shared for rig in node.rigs.values())
        for i in range(12):   # every rig at 5 Hz: one forward each (0.15 s) is slower than that
            for rig in RIGS:
                cameras.publish(rig, (20 + i) * SECOND // 5)
            cameras.spin_until(lambda: False, 0.2)
        assert cameras.spin_until(lambda: all(len(cameras.depth[rig]) >= 3 for rig in RIGS), 15.0), {
            rig: len(messages) for rig, messages in cameras.depth.items()}
        assert set(backend.batches) == {1}, backend.batches   # the rigs take turns, one pair each
        tickets = [t for batch in shared.batch_tickets for t in batch]
        assert tickets == sorted(tickets)   # in the order the pairs came: none overtaken
        counts = [len(cameras.depth[rig]) for rig in RIGS]
        assert max(counts) - min(counts) <= 2, counts   # no rig starves another
    finally:
        cameras.close()
        node.destroy_node()
    default = DepthNode(context=ros_context, backend=_SlowBatchedSgbm(),
                        parameter_overrides=_overrides(_rig_params(RIGS, {})))
    try:
        assert default.rigs["rear"].processor.backend.max_batch == MAX_BATCH_DEFAULT
    finally:
        default.destroy_node()


@pytest.mark.timeout(240)
def test_the_lifecycle_node_keeps_one_child_backend_for_three_rigs(ros_context, random_checkpoint):
    import os

    from ccnext_core.runtime.isolated import ChildProcessBackend

    params = {**_rig_params(RIGS, {}), "backend": "ccnext", "weights": str(random_checkpoint),
              "device": "cpu", "input_width": 128, "input_height": 64, "backend_process": "child"}
    node = DepthLifecycleNode(context=ros_context, parameter_overrides=_overrides(params))
    cameras = Cameras(ros_context, RIGS, [node])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        shared = {id(rig.processor.backend) for rig in node.rigs.values()}
        assert len(shared) == 1
        assert isinstance(node.rigs["front"].processor.backend.backend, ChildProcessBackend)
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert cameras.connected(node, RIGS)
        for rig in RIGS:
            assert cameras.depth_for(rig, 3 * SECOND, timeout=60.0) is not None, rig
        assert len(_backend_children(os.getpid())) == 1   # one child process serves every rig
        assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        assert _backend_children(os.getpid()) == []
    finally:
        cameras.close()
        node.destroy_node()


@pytest.mark.timeout(180)
def test_three_rigs_share_one_inline_ccnext_network(ros_context, random_checkpoint):
    from ccnext_core.runtime.backend import CCNeXtBackend
    from ccnext_core.runtime.batching import BatchingBackend
    from ccnext_core.runtime.threadbound import ThreadBoundBackend

    params = {**_rig_params(RIGS, {}), "backend": "ccnext", "weights": str(random_checkpoint),
              "device": "cpu", "input_width": 128, "input_height": 64, "precision": "fp32"}
    node = DepthNode(context=ros_context, parameter_overrides=_overrides(params))
    cameras = Cameras(ros_context, RIGS, [node])
    try:
        shared = node.rigs["front"].processor.backend
        # one network, built and run in one thread of its own (one OpenMP team, threadbound.py)
        assert isinstance(shared, BatchingBackend) and isinstance(shared.backend, ThreadBoundBackend)
        assert isinstance(shared.backend.backend, CCNeXtBackend)
        assert all(rig.processor.backend is shared for rig in node.rigs.values())
        assert cameras.connected(node, RIGS)
        for i in range(6):   # all rigs at once, several times: passes that meet share a forward
            for rig in RIGS:
                cameras.publish(rig, (40 + i) * SECOND)
            cameras.spin_until(lambda: False, 0.1)
        for rig in RIGS:
            assert cameras.depth_for(rig, 50 * SECOND, timeout=60.0) is not None, rig
        assert sum(shared.batch_sizes) >= len(RIGS) and shared.forwards >= 1
    finally:
        cameras.close()
        node.destroy_node()
