"""`ccnext-bag play`: publish a bag's messages with their recorded timing, like `ros2 bag play`.

Messages go out serialized (no deserialization) in log-time order; the gap between two messages
is their log-time gap divided by ``rate``. Publishers are reliable + volatile: a best-effort
subscriber (depth_node's sensor-data default) accepts a reliable publisher and a reliable one
(a recorder) gets every message, whereas a best-effort publisher would match only best-effort
subscribers. ``clock`` publishes /clock (bag time) before every message and at 40 Hz in between,
for nodes running with use_sim_time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ccnext_core.bags.io import BagReader
from ccnext_core.cli import printable
from ccnext_core.errors import BagError

from .process import TopicError, message_class, report_damage
from .signals import StopRequest

PUBLISH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
_CLOCK_PERIOD_S = 0.025
_SETTLE_S = 1.0
_ACK_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class PlayOptions:
    rate: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] = ()               # empty: all
    remaps: tuple[tuple[str, str], ...] = ()   # (from, to)
    clock: bool = False
    start_offset_s: float = 0.0
    wait_for_subscribers_s: float = 0.0        # > 0: wait up to this long for the subscribers (see below)
    delay_s: float = 0.0                       # pause after creating the publishers (as ros2 bag play -d)
    strict: bool = False                       # stop at the first damaged piece instead of skipping it


@dataclass
class PlayResult:
    """Messages published and the damaged pieces of the bag skipped (bagio ``Damage``, once each)."""

    published: int = 0
    skipped: list[Any] = field(default_factory=list)


def parse_remap(text: str) -> tuple[str, str]:
    """``FROM:=TO`` -> (FROM, TO); raises ValueError."""
    source, sep, target = text.partition(":=")
    if not sep or not source or not target:
        raise ValueError(f"remap must look like FROM:=TO, got {text!r}")
    return source, target


def check_topics(reader: BagReader, options: PlayOptions) -> None:
    """Raise ``TopicError`` when a topic of ``--topics`` or a remapped one is not in the bag."""
    missing = [t for t in options.topics if reader.topic_type(t) is None]
    if missing:
        raise TopicError(f"{reader.path}: topic {', '.join(missing)} not in the bag; bag topics: "
                         f"{', '.join(t.topic for t in reader.topics)}")
    unknown = [source for source, _ in options.remaps if reader.topic_type(source) is None]
    if unknown:
        raise TopicError(f"{reader.path}: remapped topic {', '.join(unknown)} not in the bag")


def play(bag_path: str, options: PlayOptions, context: rclpy.context.Context | None = None,
         stop: StopRequest | None = None) -> PlayResult:
    """Publish the bag (once, or with ``loop`` until ``stop`` is requested or rclpy shuts down).

    Needs an initialised rclpy ``context`` (default: the global one). Raises BagError for a
    missing bag, ``TopicError`` for a missing topic. Damaged pieces are skipped with a
    ``warning:`` line each (the first time round) and listed in the result; with
    ``options.strict`` the first one raises BagError.
    A requested ``stop`` ends the play at the next message.
    """
    if not options.rate > 0:
        raise ValueError(f"--rate must be > 0, got {options.rate}")
    stop = stop or StopRequest()
    with (BagReader(bag_path, strict=True) if options.strict else BagReader(bag_path)) as reader:
        check_topics(reader, options)
        infos = [t for t in reader.topics if not options.topics or t.topic in options.topics]
        remap = dict(options.remaps)
        node = Node("ccnext_bag_player", context=context, start_parameter_services=False)
        try:
            publishers = {t.topic: _publisher(node, reader, t.topic, t.msgtype, remap.get(t.topic, t.topic))
                          for t in infos}
            clock_pub = None
            if options.clock:
                from rosgraph_msgs.msg import Clock

                clock_pub = node.create_publisher(Clock, "/clock", 10)
            if options.wait_for_subscribers_s > 0:
                _wait_for_subscribers(node, publishers, options.wait_for_subscribers_s, stop)
            # Discovery is asymmetric: a publisher can count a subscriber that has not matched the
            # publisher yet, and messages sent meanwhile are lost; a delay gives slow machines time.
            stop.sleep(options.delay_s)
            node.get_logger().info(f"playing {len(publishers)} topics of {bag_path} at rate {options.rate:g}")
            result = PlayResult()
            first_pass = True
            while not stop.requested:
                # damage is reported the first time round only (a loop meets the same pieces again)
                result.published += _play_once(reader, publishers, clock_pub, options, stop,
                                               result.skipped if first_pass else None)
                first_pass = False
                if not options.loop or not rclpy.ok(context=context):
                    break
            # Destroying a reliable writer drops what its readers have not acknowledged yet:
            # without this wait the last messages of a play are sometimes never delivered.
            for publisher in publishers.values():
                if rclpy.ok(context=context) and not stop.requested:
                    publisher.wait_for_all_acked(Duration(seconds=_ACK_TIMEOUT_S))
            return result
        finally:
            node.destroy_node()


def _publisher(node: Node, reader: BagReader, topic: str, msgtype: str, name: str) -> Any:
    """A publisher of ``msgtype`` on ``name``; BagError naming the bag for a type this ROS install lacks
    or a name ROS refuses (both come from the file)."""
    from rclpy.exceptions import InvalidTopicNameException

    try:
        cls = message_class(msgtype)
    except (ValueError, ImportError, AttributeError) as err:
        raise BagError(f"{reader.path}: topic {printable(topic)} has message type {printable(msgtype)}, "
                       "which this ROS installation does not have; play the others with --topics") from err
    try:
        return node.create_publisher(cls, name, PUBLISH_QOS)
    except InvalidTopicNameException as err:
        raise BagError(f"{reader.path}: topic {printable(name)} is not a valid ROS 2 topic name; remap it "
                       "(--remap FROM:=TO) or leave it out (--topics)") from err


def _wait_for_subscribers(node: Node, publishers: dict, timeout_s: float, stop: StopRequest) -> None:
    """Wait up to `timeout_s` until some played topic has a subscriber and the set of subscribed
    topics has not changed for _SETTLE_S: topics nobody subscribes to (a ground-truth topic
    beside the images) are not waited for, only named. Returns early on a stop request."""
    deadline = time.monotonic() + timeout_s
    subscribed: frozenset[str] = frozenset()
    changed_at = time.monotonic()
    while time.monotonic() < deadline:
        now_subscribed = frozenset(p.topic_name for p in publishers.values()
                                   if p.get_subscription_count() > 0)
        now = time.monotonic()
        if now_subscribed != subscribed:
            subscribed, changed_at = now_subscribed, now
        # The publisher can see a subscriber before that subscriber has matched the publisher,
        # and one node's subscriptions are discovered one by one: the settle covers both.
        if subscribed and now - changed_at >= _SETTLE_S:
            break
        if not stop.sleep(0.05):
            return
    lonely = sorted(printable(p.topic_name) for p in publishers.values() if p.topic_name not in subscribed)
    if not subscribed:
        node.get_logger().warning(
            f"no subscriber on any played topic after {timeout_s:.1f} s; playing anyway")
    elif lonely:
        node.get_logger().info(f"no subscriber (not waited for) on: {', '.join(lonely)}")


def _publish_clock(clock_pub, bag_time_ns: int) -> None:
    from rosgraph_msgs.msg import Clock

    msg = Clock()
    msg.clock.sec, msg.clock.nanosec = divmod(int(bag_time_ns), 1_000_000_000)
    clock_pub.publish(msg)


def _play_once(reader: BagReader, publishers: dict, clock_pub, options: PlayOptions, stop: StopRequest,
               skipped: list | None) -> int:
    first = reader.start_ns + round(options.start_offset_s * 1e9)
    wall_start = time.monotonic()
    published = 0
    for message in reader.messages(list(publishers)):
        if skipped is not None:
            report_damage(reader, skipped)
        if message.log_time_ns < first:
            continue
        target = wall_start + (message.log_time_ns - first) / 1e9 / options.rate
        while not stop.requested:
            remaining = target - time.monotonic()
            if remaining <= 0:
                break
            if clock_pub is not None:
                elapsed_bag_ns = (time.monotonic() - wall_start) * options.rate * 1e9
                _publish_clock(clock_pub, first + round(elapsed_bag_ns))
            time.sleep(min(remaining, _CLOCK_PERIOD_S))
        if stop.requested:
            break
        if clock_pub is not None:
            _publish_clock(clock_pub, message.log_time_ns)
        publishers[message.topic].publish(message.data)
        published += 1
    if skipped is not None:
        report_damage(reader, skipped)
    return published
