"""A camera stand-in for the transport tests: KITTI-size stereo pairs at a fixed rate, depth counted.

    python test/stereo_load_publisher.py --reliability reliable --rate 5 --duration 20

Publishes left/right image_rect (rgb8, 1242x375 by default) and camera_info, waits until a
depth_node subscribes to all four and publishes `depth`, then sends `rate` pairs per second for
`duration` seconds and prints one JSON line: pairs sent, depth images received (by stamp), and
how long discovery took. Runs in its own process so it gets the DDS profile of its environment.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import depth_node_scene as scene  # this directory is on sys.path when run as a script
import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

SECOND = 1_000_000_000
DISPARITY_PX = 20


def _stereo_arrays(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The scene texture at this size and the same texture shifted by DISPARITY_PX (sgbm finds it)."""
    left = scene.texture(0, height, width)
    return left, np.ascontiguousarray(np.roll(left, -DISPARITY_PX, axis=1))


def _compressed(array: np.ndarray, frame: str, codec: str) -> CompressedImage:
    from ccnext_core.stereo.image_encoding import encode_compressed

    fmt, data = encode_compressed(array, codec)
    msg = CompressedImage(format=fmt)
    msg.header.frame_id = frame
    msg.data = data
    return msg


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reliability", choices=("reliable", "best_effort"), default="reliable")
    parser.add_argument("--depth", type=int, default=5, help="publisher history depth")
    parser.add_argument("--rate", type=float, default=5.0, help="pairs per second")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of publishing")
    parser.add_argument("--width", type=int, default=1242)
    parser.add_argument("--height", type=int, default=375)
    parser.add_argument("--namespace", default="/", help="namespace of the topics (the node's __ns)")
    parser.add_argument("--compressed", choices=("", "jpeg", "png"), default="",
                        help="publish <image>/compressed CompressedImage instead of raw Image")
    parser.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the node")
    parser.add_argument("--settle", type=float, default=2.0,
                        help="seconds between connecting and the first pair (the node's QoS decision)")
    parser.add_argument("--linger", type=float, default=3.0,
                        help="seconds to collect depth after the last pair")
    args = parser.parse_args(argv)

    rclpy.init()
    node = Node("stereo_load_publisher", namespace=args.namespace)
    reliability = (ReliabilityPolicy.RELIABLE if args.reliability == "reliable"
                   else ReliabilityPolicy.BEST_EFFORT)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=args.depth, reliability=reliability)
    image_pubs, info_pubs = [], []
    for side in ("left", "right"):
        image_topic = f"{side}/image_rect"
        if args.compressed:
            image_pubs.append(node.create_publisher(CompressedImage, f"{image_topic}/compressed", qos))
        else:
            image_pubs.append(node.create_publisher(Image, image_topic, qos))
        info_pubs.append(node.create_publisher(CameraInfo, f"{side}/camera_info", qos))
    received: list[int] = []
    node.create_subscription(Image, "depth",
                             lambda m: received.append(m.header.stamp.sec * SECOND + m.header.stamp.nanosec),
                             QoSProfile(depth=10))
    depth_topic = node.resolve_topic_name("depth")

    start = time.monotonic()
    while time.monotonic() - start < args.wait and not (
            all(p.get_subscription_count() > 0 for p in image_pubs + info_pubs)
            and node.count_publishers(depth_topic) > 0):
        rclpy.spin_once(node, timeout_sec=0.1)
    discovery_s = time.monotonic() - start
    if discovery_s >= args.wait:
        print(json.dumps({"error": "the node never connected", "discovery_s": discovery_s}))
        return 1
    left, right = _stereo_arrays(args.width, args.height)
    if args.compressed:
        images = [_compressed(a, scene.FRAME, args.compressed) for a in (left, right)]
    else:
        images = [scene.image_msg(a, 0) for a in (left, right)]
    infos = scene.camera_info_msgs(0, fx=720.0, baseline=0.54, width=args.width, height=args.height)
    # Settle: the node's graph poll decides its QoS within a second. The camera_infos go out
    # meanwhile, as a running driver's would: this measures transport, not start-up order.
    end = time.monotonic() + args.settle
    while time.monotonic() < end:
        for pub, info in zip(info_pubs, infos, strict=True):
            pub.publish(info)
        rclpy.spin_once(node, timeout_sec=0.2)
    count = int(round(args.rate * args.duration))
    base = 1000 * SECOND
    period = 1.0 / args.rate
    t0, start_wall = time.monotonic(), time.time()
    sent = []
    for i in range(count):
        stamp = base + i * round(SECOND * period)
        for side in (0, 1):
            sec, nsec = divmod(stamp, SECOND)
            for msg in (infos[side], images[side]):
                msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            info_pubs[side].publish(infos[side])
            image_pubs[side].publish(images[side])
        sent.append(stamp)
        while True:
            left_s = t0 + (i + 1) * period - time.monotonic()
            if left_s <= 0:
                break
            rclpy.spin_once(node, timeout_sec=min(left_s, 0.05))
    end = time.monotonic() + args.linger
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    answered = sorted(set(received) & set(sent))
    print(json.dumps({"sent": len(sent), "answered": len(answered), "discovery_s": round(discovery_s, 2),
                      "publish_s": round(time.monotonic() - t0 - args.linger, 2), "start_wall": start_wall,
                      "image_bytes": len(images[0].data)}))
    sys.stdout.flush()
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
