"""depth_node input QoS decisions (ccnext_ros.qos) and input topic names (ccnext_ros.topics): pure logic."""

import pytest

from ccnext_ros import qos
from ccnext_ros.qos import AutoReliability
from ccnext_ros.topics import camera_info_beside, input_topics, transport_topic


@pytest.mark.parametrize("offered, expected", [
    ([], None),
    (["reliable"], "reliable"),
    (["reliable", "reliable"], "reliable"),
    (["reliable", "best_effort"], "best_effort"),
    (["best_effort"], "best_effort"),
    (["system_default"], "best_effort"),  # not known to be reliable: best effort matches it
])
def test_offered_reliability(offered, expected):
    assert qos.offered_reliability(offered) == expected


def test_policy_names_from_rclpy_enums():
    from rclpy.qos import ReliabilityPolicy

    assert qos.policy_name(ReliabilityPolicy.RELIABLE) == "reliable"
    mixed = [ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT]
    assert qos.offered_reliability(mixed) == "best_effort"


def test_initial_reliability_override_wins():
    assert qos.initial_reliability("auto") == "best_effort"  # matches any publisher until the graph is known
    assert qos.initial_reliability("reliable") == "reliable"
    assert qos.initial_reliability("best_effort", override="reliable") == "reliable"
    assert qos.initial_reliability("auto", override="BEST_EFFORT") == "best_effort"
    with pytest.raises(ValueError, match="one of auto, best_effort, reliable"):
        qos.initial_reliability("sometimes")


def test_auto_reliability_changes_once_per_change_of_publishers():
    auto = AutoReliability("/left/image_rect")
    assert auto.update([]) is None and auto.current == "best_effort"
    change = auto.update(["reliable"])
    assert (change.old, change.new, change.publishers) == ("best_effort", "reliable", 1)
    assert "1 publisher(s) offer reliable" in change.describe() and "/left/image_rect" in change.describe()
    assert auto.update(["reliable"]) is None                     # same publishers: no churn
    assert auto.update([]) is None and auto.current == "reliable"  # publisher gone: keep the choice
    change = auto.update(["reliable", "best_effort"])               # a best-effort one joins
    assert (change.old, change.new) == ("reliable", "best_effort")
    assert auto.update(["best_effort", "reliable"]) is None


def test_override_parameter_names():
    name = qos.override_name("/cam/left/image_raw", "reliability")
    assert name == "qos_overrides./cam/left/image_raw.subscription.reliability"
    assert qos.explicit_override({name: "reliable"}, "/cam/left/image_raw", "reliability") == "reliable"
    assert qos.explicit_override({name: "reliable"}, "/cam/left/image_raw", "depth") is None


@pytest.mark.parametrize("image, info", [
    ("/left/image_rect", "/left/camera_info"),
    ("/cam/left/image_raw", "/cam/left/camera_info"),
    ("/image", "/camera_info"),
])
def test_camera_info_beside_the_image(image, info):
    assert camera_info_beside(image) == info


def test_transport_topic():
    assert transport_topic("/cam/left/image_raw", "raw") == "/cam/left/image_raw"
    assert transport_topic("/cam/left/image_raw", "compressed") == "/cam/left/image_raw/compressed"
    with pytest.raises(ValueError, match="raw, compressed"):
        transport_topic("/x", "theora")


def _resolver(remaps, namespace="/ns"):
    def resolve(name, only_expand=False):
        expanded = name if name.startswith("/") else f"{namespace}/{name}"
        return expanded if only_expand else remaps.get(expanded, expanded)
    return resolve


def test_input_topics_follow_the_image_remap_unless_info_is_remapped():
    topics = input_topics(_resolver({}), "left")
    assert (topics.image, topics.info) == ("/ns/left/image_rect", "/ns/left/camera_info")
    assert not topics.info_remapped
    topics = input_topics(_resolver({"/ns/left/image_rect": "/cam/left/image_raw"}), "left", "compressed")
    assert topics.info == "/cam/left/camera_info" and not topics.info_remapped
    assert topics.subscribed_image == "/cam/left/image_raw/compressed"
    remaps = {"/ns/left/image_rect": "/cam/left/image_raw", "/ns/left/camera_info": "/calib/left"}
    topics = input_topics(_resolver(remaps), "left")
    assert topics.info == "/calib/left" and topics.info_remapped


def test_override_problems_name_the_entry_and_the_closest_topic():
    from ccnext_ros.qos import override_problems

    topics = ["/left/image_rect", "/right/image_rect", "/left/camera_info", "/right/camera_info"]
    good = {"qos_overrides./left/image_rect.subscription.depth": 2,
            "qos_overrides./left/image_rect.subscription.history": "keep_last",
            "qos_overrides./right/image_rect.subscription.reliability": "auto",
            "qos_overrides./left/camera_info.subscription.reliability": "best_effort"}
    assert override_problems(good, topics) == []
    (typo,) = override_problems({"qos_overrides./rigth/image_rect.subscription.depth": 2}, topics)
    assert typo.startswith("qos_overrides./rigth/image_rect.subscription.depth: the node subscribes no topic")
    assert "did you mean /right/image_rect?" in typo
    assert override_problems({"qos_overrides./left/image_rect.subscription.depth": 0}, topics) == [
        "qos_overrides./left/image_rect.subscription: depth = 0 must be an integer >= 1"]
    assert "must be an integer" in override_problems(
        {"qos_overrides./left/image_rect.subscription.depth": True}, topics)[0]
    assert "only subscriptions" in override_problems(
        {"qos_overrides./left/image_rect.publisher.depth": 2}, topics)[0]
    assert "not of the form" in override_problems({"qos_overrides./left/image_rect.depth": 2}, topics)[0]


def _offer_all(handover, offers):
    """[(stamp, from_newest)] -> ([stamps taken in order], index of the offer that retired the old one)."""
    taken, retired = [], None
    for i, (stamp, newest) in enumerate(offers):
        take, retire = handover.offer(stamp, newest)
        if take:
            taken.append(stamp)
        if retire:
            assert retired is None, "retired twice"
            retired = i
            handover.old_gone()
    return taken, retired


def test_handover_takes_each_stamp_once_and_retires_at_the_first_duplicate():
    handover = qos.SubscriptionHandover(kept=8)
    assert _offer_all(handover, [(1, True), (2, True)]) == ([1, 2], None)   # no handover: all taken
    handover.start()
    # The old one had 3, 4, 5 queued; the new one, matched before 3 was sent, gives 3: overlap seen.
    taken, retired = _offer_all(handover, [(3, False), (4, False), (5, False), (3, True)])
    assert taken == [3, 4, 5] and retired == 3
    # The old one is gone; the new one's queue still holds what the old one gave: dropped once.
    assert _offer_all(handover, [(4, True), (5, True), (6, True), (7, True)])[0] == [6, 7]
    assert handover.offer(7, True) == (True, False)   # handover over: a repeated stamp goes on (warned)


def test_handover_keeps_order_when_the_new_one_is_ahead():
    handover = qos.SubscriptionHandover(kept=8)
    handover.offer(10, True)
    handover.start()
    # The new one gives 12 before the old one's queued 11: 11 would restart the pairing, dropped.
    taken, retired = _offer_all(handover, [(12, True), (11, False), (12, False), (13, False), (13, True)])
    assert taken == [12, 13] and retired == 4


def test_handover_takes_from_a_publisher_only_the_new_one_matches():
    handover = qos.SubscriptionHandover(kept=8)
    handover.offer(1, False)
    handover.start()   # a best-effort publisher the old reliable subscription cannot match
    taken, retired = _offer_all(handover, [(2, True), (3, True), (4, True)])
    assert taken == [2, 3, 4] and retired is None
    handover.old_gone()   # the node's deadline
    assert handover.offer(5, True) == (True, False)


def test_handover_does_not_silence_a_publisher_that_repeats_one_stamp():
    handover = qos.SubscriptionHandover(kept=4)
    handover.offer(0, False)
    handover.start()   # a static camera_info: every message stamped 0
    taken, retired = _offer_all(handover, [(0, False), (0, True)] + [(0, True)] * 5)
    assert retired == 1 and taken == [0]   # 4 dropped after the old one went, the 5th taken
