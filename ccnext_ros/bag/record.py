"""`ccnext-bag record`: live topics -> a rosbag2 MCAP bag, like `ros2 bag record`.

Each topic is subscribed (serialized, no deserialization) as soon as it is discovered, with a
QoS matching its publishers: reliable when every publisher offers reliable (so nothing is lost),
best-effort otherwise (a reliable subscription would not match a best-effort publisher). Log time
is the receive time on the system clock. Recording stops when ``stop`` is requested (the CLI's
SIGINT/SIGTERM), after ``duration_s`` or ``max_messages``; the bag is closed (MCAP summary +
metadata.yaml written) in every case. The writer puts a chunk on disk at least every
``chunk_interval_s``, so a recorder killed outright (SIGKILL, power loss) loses at most that much;
``ccnext-bag reindex`` then makes the bag readable again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import rclpy
import rclpy.executors
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ccnext_core.bags.io import BagWriter

from .process import message_class
from .signals import StopRequest

_DISCOVERY_PERIOD_S = 0.1


@dataclass(frozen=True)
class RecordOptions:
    duration_s: float = 0.0      # 0: until interrupted
    max_messages: int = 0        # 0: unlimited
    compress: bool = True
    chunk_interval_s: float = 0.5  # longest time a received message waits in memory before the disk


def _subscription_qos(node: Node, topic: str) -> QoSProfile:
    infos = node.get_publishers_info_by_topic(topic)
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, durability=DurabilityPolicy.VOLATILE,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)


def record(out: str | Path, topics: list[str], options: RecordOptions,
           context: rclpy.context.Context | None = None, stop: StopRequest | None = None) -> dict[str, int]:
    """Record the absolute ``topics`` into the new bag ``out``; returns messages recorded per topic.

    Needs an initialised rclpy ``context`` (default: the global one). Raises BagError when the
    output cannot be created.
    """
    stop = stop or StopRequest()
    counts = dict.fromkeys(topics, 0)
    node = Node("ccnext_bag_recorder", context=context, start_parameter_services=False)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    writer = BagWriter(out, compress=options.compress, chunk_interval_s=options.chunk_interval_s)
    subscriptions = {}
    done = {"max_messages": False}
    try:
        def make_callback(topic: str):
            def on_message(data: bytes) -> None:
                if stop.requested or done["max_messages"]:
                    return
                writer.write(topic, time.time_ns(), data)
                counts[topic] += 1
                if options.max_messages and sum(counts.values()) >= options.max_messages:
                    done["max_messages"] = True
            return on_message

        start = time.monotonic()
        next_discovery, next_flush = 0.0, start + options.chunk_interval_s
        while not stop.requested and not done["max_messages"] and rclpy.ok(context=context):
            now = time.monotonic()
            if options.duration_s and now - start >= options.duration_s:
                break
            if now >= next_flush:
                # the writer flushes with a message an interval after the last flush; this covers
                # a stream that paused or stopped, whose last messages would otherwise wait
                writer.flush()
                next_flush = now + options.chunk_interval_s
            if len(subscriptions) < len(topics) and now >= next_discovery:
                next_discovery = now + _DISCOVERY_PERIOD_S
                known = dict(node.get_topic_names_and_types())
                for topic in topics:
                    # Wait for a publisher: the topic may be known from subscribers only, and its
                    # publishers' QoS decides ours.
                    if topic in subscriptions or not known.get(topic) or not node.count_publishers(topic):
                        continue
                    msgtype = known[topic][0]
                    writer.add_topic(topic, msgtype)
                    subscriptions[topic] = node.create_subscription(
                        message_class(msgtype), topic, make_callback(topic), _subscription_qos(node, topic),
                        raw=True)
                    node.get_logger().info(f"recording {topic} ({msgtype})")
            executor.spin_once(timeout_sec=0.05)
    finally:
        try:
            writer.close()  # BagError naming the file when the disk is full
        finally:
            executor.shutdown()
            node.destroy_node()
    return counts
