"""depth_node inputs in-process: auto QoS, qos_overrides, remaps, compressed transport, stamp diagnosis."""

import time

import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
import test_depth_node as base  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage  # noqa: E402

from ccnext_core.stereo.image_encoding import encode_compressed  # noqa: E402
from ccnext_ros.conversions import image_to_array, stamp_to_ns  # noqa: E402
from ccnext_ros.depth_node import DepthNode  # noqa: E402

pytestmark = [pytest.mark.ros]
SECOND = base.SECOND
harness_factory = base.harness_factory   # the fixture: a DepthNode and a publishing / recording helper node
REMAPS = ["--ros-args", "-r", "left/image_rect:=/cam/left/image_raw",
          "-r", "right/image_rect:=/cam/right/image_raw"]


@pytest.mark.timeout(60)
def test_auto_reliability_follows_the_publishers(harness_factory):
    harness = harness_factory()   # reliable publishers; wait_connected waits for the switch
    node = harness.node
    assert set(node.input_reliability.values()) == {"reliable"}
    assert sorted(c.topic for c in node.qos_changes) == sorted(node.input_reliability)
    assert all((c.old, c.new) == ("best_effort", "reliable") for c in node.qos_changes)
    assert harness.depth_for(3 * SECOND) is not None

    # A best-effort publisher joins the left images: that subscription goes best effort, once.
    sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    extra = harness.io.create_publisher(type(scene.pair_msgs(0)[0]), "left/image_rect", sensor)
    left_topic = harness.pubs["left/image_rect"].topic_name
    assert harness.spin_until(lambda: node.input_reliability[left_topic] == "best_effort", timeout=5)
    harness.spin_until(lambda: False, timeout=1.5)
    assert [(c.topic, c.new) for c in node.qos_changes[4:]] == [(left_topic, "best_effort")]
    assert node.input_reliability[harness.pubs["right/image_rect"].topic_name] == "reliable"
    assert harness.depth_for(4 * SECOND) is not None
    harness.io.destroy_publisher(extra)


@pytest.mark.timeout(60)
def test_explicit_qos_overrides_win_over_auto(harness_factory):
    topic = "/left/image_rect"
    harness = harness_factory(**{f"qos_overrides.{topic}.subscription.reliability": "best_effort",
                                 f"qos_overrides.{topic}.subscription.depth": 3})
    node = harness.node
    harness.spin_until(lambda: False, timeout=1.5)   # more than one graph poll
    assert node.input_reliability[topic] == "best_effort"
    assert node.input_reliability["/right/image_rect"] == "reliable"
    assert topic not in [c.topic for c in node.qos_changes]
    subscription = node._inputs["left"].subscription
    assert subscription.qos_profile.depth == 3
    assert subscription.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    assert node._inputs["right"].subscription.qos_profile.depth == 10   # image_qos_depth of the harness
    assert node.get_parameter(f"qos_overrides.{topic}.subscription.reliability").value == "best_effort"
    assert harness.depth_for(2 * SECOND) is not None


@pytest.mark.timeout(30)
def test_qos_overrides_from_a_params_file(ros_context, tmp_path):
    params = tmp_path / "params.yaml"   # the docs/DEPTH_NODE.md example (QoS)
    params.write_text("/**/depth_node:\n  ros__parameters:\n    qos_overrides:\n      /left/image_rect:\n"
                      "        subscription: {reliability: reliable, depth: 2, history: keep_last}\n")
    node = DepthNode(context=ros_context, cli_args=["--ros-args", "--params-file", str(params)])
    try:
        profile = node._inputs["left"].subscription.qos_profile
        assert (profile.reliability, profile.depth) == (ReliabilityPolicy.RELIABLE, 2)
        assert node._inputs["left"].auto is None and node._inputs["right"].auto is not None
        assert node._inputs["right"].subscription.qos_profile.depth == 5
    finally:
        node.destroy_node()


def test_a_bad_qos_override_is_a_parameter_error(ros_context):
    from ccnext_ros.params import ParameterError

    bad = [Parameter("qos_overrides./right/camera_info.subscription.reliability", value="sometimes")]
    message = "qos_overrides./right/camera_info.subscription: .*sometimes"
    with pytest.raises(ParameterError, match=message) as info:
        DepthNode(context=ros_context, parameter_overrides=bad)
    assert "\n" not in str(info.value)
    # The half-built node is destroyed: its earlier subscriptions leave the graph.
    probe = Node("qos_override_probe", context=ros_context)
    try:
        deadline = time.monotonic() + 5.0
        while probe.count_subscribers("/left/image_rect") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert probe.count_subscribers("/left/image_rect") == 0
    finally:
        probe.destroy_node()


@pytest.mark.timeout(30)
def test_fixed_reliable_warns_about_a_best_effort_publisher(harness_factory):
    harness = harness_factory(image_qos_reliability="reliable")
    sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    extra = harness.io.create_publisher(CameraInfo, "right/camera_info", sensor)
    assert harness.spin_until(lambda: harness.node.warning_counts["qos"] > 0, timeout=10)
    assert any("/right/camera_info: a publisher offers an incompatible QoS (reliability" in w
               for w in harness.node.warnings), list(harness.node.warnings)
    assert not harness.node.qos_changes
    harness.io.destroy_publisher(extra)


@pytest.mark.timeout(30)
def test_camera_info_follows_the_image_remap(ros_context):
    node = DepthNode(context=ros_context, cli_args=REMAPS)
    try:
        assert (node.input_topics["left"].subscribed_image, node.input_topics["left"].info) == (
            "/cam/left/image_raw", "/cam/left/camera_info")
        assert node.input_topics["right"].info == "/cam/right/camera_info"
        assert set(node.input_reliability) == {"/cam/left/image_raw", "/cam/left/camera_info",
                                               "/cam/right/image_raw", "/cam/right/camera_info"}
    finally:
        node.destroy_node()
    explicit = REMAPS + ["-r", "left/camera_info:=/calibration/left"]
    node = DepthNode(context=ros_context, cli_args=explicit)
    try:
        assert node.input_topics["left"].info == "/calibration/left"
        assert node.input_topics["right"].info == "/cam/right/camera_info"
    finally:
        node.destroy_node()


def _compressed_pair(stamp_ns, codec):
    msgs = []
    for array in scene.stereo_arrays():
        fmt, data = encode_compressed(array, codec)
        msg = CompressedImage(header=scene.header(stamp_ns), format=fmt)
        msg.data = data
        msgs.append(msg)
    return msgs


@pytest.mark.timeout(60)
@pytest.mark.parametrize("codec, accuracy", [("png", 0.9), ("jpeg", 0.5)])
def test_compressed_transport_behind_a_remap(harness_factory, codec, accuracy):
    topics = {"left/image_rect": (CompressedImage, "/cam/left/image_raw/compressed"),
              "right/image_rect": (CompressedImage, "/cam/right/image_raw/compressed"),
              "left/camera_info": (CameraInfo, "/cam/left/camera_info"),
              "right/camera_info": (CameraInfo, "/cam/right/camera_info")}
    harness = harness_factory(cli_args=REMAPS, input_topics=topics, image_transport="compressed")
    stamp = 5 * SECOND
    found = None
    for attempt in range(10):
        harness.publish_infos(stamp + attempt)
        harness.publish_pair(stamp + attempt, *_compressed_pair(stamp + attempt, codec))
        if harness.spin_until(lambda s=stamp + attempt: any(
                stamp_to_ns(m.header.stamp) == s for m in harness.received["depth"]), timeout=1.0):
            found = harness.received["depth"][-1]
            break
    assert found is not None, harness.node.warnings
    assert scene.depth_accuracy(image_to_array(found)) >= accuracy
    assert not harness.node.warnings


@pytest.mark.timeout(60)
def test_partners_at_an_offset_warn_once_with_the_offset(harness_factory):
    harness = harness_factory()
    node = harness.node
    harness.publish_infos(SECOND)
    stamp = 10 * SECOND
    for _ in range(12):   # 10 Hz stamps; the right camera stamps 15 ms later
        left, _ = scene.pair_msgs(stamp)
        _, right = scene.pair_msgs(stamp + 15_000_000)
        harness.publish_pair(stamp, left, right)
        harness.spin_until(lambda: False, timeout=0.1)
        stamp += SECOND // 10
    assert harness.spin_until(lambda: any(d.kind == "stamps" for d in node.diagnoses), timeout=5)
    for _ in range(25):   # more of the same: still one warning
        left, _ = scene.pair_msgs(stamp)
        _, right = scene.pair_msgs(stamp + 15_000_000)
        harness.publish_pair(stamp, left, right)
        harness.spin_until(lambda: False, timeout=0.1)
        stamp += SECOND // 10
    stamps = [d for d in node.diagnoses if d.kind == "stamps"]
    assert len(stamps) == 1 and stamps[0].offset_ms == pytest.approx(15.0)
    assert "set approximate_sync true and sync_slop >= 0.023" in stamps[0].message
    assert node.pairs_total == 0 and not [d for d in node.diagnoses if d.kind == "transport"]


@pytest.mark.timeout(60)
def test_inputs_outputs_and_worker_close_and_reopen(harness_factory):
    """What a lifecycle node does on deactivate / cleanup and configure / activate."""
    harness = harness_factory()
    node = harness.node
    assert harness.depth_for(2 * SECOND) is not None
    node.close_inputs()
    node.stop_worker()
    node.close_outputs()
    assert harness.spin_until(lambda: all(p.get_subscription_count() == 0 for p in harness.pubs.values()))
    assert not node._selection().any and node.count_publishers("/depth") == 0
    node.open_outputs()
    node.open_inputs()
    node.start_worker()
    harness.wait_connected()
    assert harness.depth_for(3 * SECOND) is not None


@pytest.mark.timeout(90)
def test_an_auto_qos_switch_is_not_reported_as_lost_in_transport(harness_factory):
    harness = harness_factory()   # reliable publishers; the node is reliable
    node = harness.node
    left_topic = harness.pubs["left/image_rect"].topic_name
    stamp = 100 * SECOND

    def stream(seconds):
        nonlocal stamp
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            harness.publish_infos(stamp)      # spins 0.1 s: 10 Hz
            harness.publish_pair(stamp)
            stamp += SECOND // 10

    stream(2.5)
    # A camera driver restarted best effort: the left subscription is made again, best effort.
    sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    extra = harness.io.create_publisher(type(scene.pair_msgs(0)[0]), "left/image_rect", sensor)
    stream(5.0)
    assert node.input_reliability[left_topic] == "best_effort"
    assert not [d for d in node.diagnoses if d.kind == "transport"], [d.message for d in node.diagnoses]
    harness.io.destroy_publisher(extra)


@pytest.mark.timeout(90)
def test_auto_qos_switches_lose_no_queued_pairs(harness_factory):
    """The executor is held up (a loaded machine, a burst from a bag) while the graph poll switches
    the left images reliable -> best_effort (a best-effort publisher joins) and back (it leaves):
    the pairs queued in the old subscription still become pairs, each once, and the overlap's
    duplicates are not warned about. Destroy-then-create lost the queued left images of each switch
    (18 of 82 pairs, paired stamps 1.0 s apart)."""
    harness = harness_factory()   # reliable publishers; the node is reliable
    node = harness.node
    left_topic = harness.pubs["left/image_rect"].topic_name
    paired = []
    put = node._mailbox.put
    node._mailbox.put = lambda pair: (paired.append(pair.left_stamp), put(pair))[1]
    first = stamp = 300 * SECOND

    def send():
        nonlocal stamp
        infos, pair = scene.camera_info_msgs(stamp), scene.pair_msgs(stamp)
        for name, msg in zip(("left/camera_info", "right/camera_info", "left/image_rect", "right/image_rect"),
                             (*infos, *pair), strict=True):
            harness.pubs[name].publish(msg)
        stamp += SECOND // 10

    def stream(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            send()
            harness.spin_until(lambda: False, timeout=0.1)   # 10 Hz

    def burst_through_switch(publishers):
        # Not spinning: the node's graph cache sees the publishers, its callbacks wait.
        deadline = time.monotonic() + 10
        while node.count_publishers(left_topic) != publishers and time.monotonic() < deadline:
            time.sleep(0.02)
        for _ in range(8):
            send()
            time.sleep(0.02)
        time.sleep(1.2)   # the graph poll is due: it runs before the queued images are taken
        stream(3.0)

    stream(1.0)
    sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    extra = harness.io.create_publisher(type(scene.pair_msgs(0)[0]), "left/image_rect", sensor)
    burst_through_switch(2)
    harness.io.destroy_publisher(extra)   # all publishers reliable again
    burst_through_switch(1)
    harness.spin_until(lambda: False, timeout=0.5)

    assert [(c.old, c.new) for c in node.qos_changes[4:]] == [("reliable", "best_effort"),
                                                               ("best_effort", "reliable")]
    sent = list(range(first, stamp, SECOND // 10))
    pairs = [s for s in paired if s >= first]
    longest_gap_s = max(b - a for a, b in zip(pairs, pairs[1:], strict=False)) / SECOND
    print(f"{len(sent)} pairs sent, {len(pairs)} paired, longest gap {longest_gap_s:.1f} s")
    assert longest_gap_s <= 0.5, f"paired stamps {longest_gap_s:.1f} s apart across a QoS switch"
    assert len(pairs) == len(set(pairs)) and len(set(sent) - set(pairs)) <= 2
    assert not node.warning_counts["stamp"], list(node.warnings)
    assert not [d for d in node.diagnoses if d.kind == "transport"], [d.message for d in node.diagnoses]
    assert node.duplicates_dropped > 0   # the subscriptions overlapped


@pytest.mark.timeout(60)
def test_closing_the_inputs_mid_handover_leaves_no_subscription(harness_factory):
    """A lifecycle deactivate while an auto switch still keeps the old subscription (no image came
    to show the overlap) destroys both."""
    harness = harness_factory()
    node = harness.node
    left_topic = harness.pubs["left/image_rect"].topic_name
    sensor = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)
    extra = harness.io.create_publisher(type(scene.pair_msgs(0)[0]), "left/image_rect", sensor)
    assert harness.spin_until(lambda: node.input_reliability[left_topic] == "best_effort", timeout=5)
    assert node._inputs["left"].retiring is not None
    assert harness.spin_until(lambda: harness.io.count_subscribers(left_topic) == 2)
    node.close_inputs()
    assert harness.spin_until(lambda: harness.io.count_subscribers(left_topic) == 0)
    harness.io.destroy_publisher(extra)
