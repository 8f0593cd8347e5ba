"""`ccnext-bag play --wait-for-subscribers` waits for the topics someone subscribes to, not for all."""

import time

import pytest

pytest.importorskip("rclpy")

from rclpy.node import Node  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from ccnext_ros.bag.play import _SETTLE_S, _wait_for_subscribers  # noqa: E402
from ccnext_ros.bag.signals import StopRequest  # noqa: E402

pytestmark = [pytest.mark.ros]


class _Logger:
    def __init__(self):
        self.lines = []

    def info(self, message):
        self.lines.append(("info", message))

    def warning(self, message):
        self.lines.append(("warning", message))


@pytest.mark.timeout(60)
def test_waits_only_for_subscribed_topics(ros_context):
    player = Node("wait_test_player", context=ros_context)
    consumer = Node("wait_test_consumer", context=ros_context)
    try:
        publishers = {name: player.create_publisher(kind, name, 10) for name, kind in (
            ("/stereo/left/image_rect", Image), ("/stereo/left/camera_info", CameraInfo),
            ("/stereo/left/depth_gt", Image))}          # nobody subscribes to the ground truth
        subs = [consumer.create_subscription(kind, name, lambda msg: None, 10) for name, kind in (
            ("/stereo/left/image_rect", Image), ("/stereo/left/camera_info", CameraInfo))]
        logger = _Logger()
        player.get_logger = lambda: logger
        start = time.monotonic()
        _wait_for_subscribers(player, publishers, 20.0, StopRequest())
        waited = time.monotonic() - start
        assert _SETTLE_S <= waited < 10.0                       # not the full 20 s
        assert all(publishers[n].get_subscription_count() > 0 for n in
                   ("/stereo/left/image_rect", "/stereo/left/camera_info"))
        assert logger.lines == [("info", "no subscriber (not waited for) on: /stereo/left/depth_gt")]
        assert subs
    finally:
        player.destroy_node()
        consumer.destroy_node()


@pytest.mark.timeout(30)
def test_no_subscriber_at_all_waits_the_timeout_and_warns(ros_context):
    player = Node("wait_test_lonely", context=ros_context)
    try:
        publishers = {"/lonely": player.create_publisher(Image, "/lonely", 10)}
        logger = _Logger()
        player.get_logger = lambda: logger
        start = time.monotonic()
        _wait_for_subscribers(player, publishers, 1.0, StopRequest())
        assert time.monotonic() - start >= 1.0
        assert logger.lines == [("warning", "no subscriber on any played topic after 1.0 s; playing anyway")]
    finally:
        player.destroy_node()
