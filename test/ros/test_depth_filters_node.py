"""depth_node with the depth filters: depth/uncertainty published while subscribed, filters set live
(`ros2 param set` path: set_parameters on the node), bad values refused (in-process, localhost DDS)."""

import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from ccnext_ros.conversions import image_to_array, stamp_to_ns  # noqa: E402
from ccnext_ros.depth_node import DepthNode  # noqa: E402

pytestmark = [pytest.mark.ros]
SECOND = 1_000_000_000
PARAMS = {"disparity_range": scene.SGBM_RANGE, "correlation_window_size": 5, "status_period_s": 0.0,
          "image_qos_reliability": "reliable"}
INPUTS = {"left/image_rect": Image, "right/image_rect": Image, "left/camera_info": CameraInfo,
          "right/camera_info": CameraInfo}


def _spin_until(executor, condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not condition():
        executor.spin_once(timeout_sec=0.02)
    return condition()


@pytest.mark.timeout(60)
def test_uncertainty_topic_and_live_filter_parameters(ros_context):
    overrides = [Parameter(k, value=v) for k, v in PARAMS.items()]
    node = DepthNode(context=ros_context, parameter_overrides=overrides)
    io = Node("filters_test_io", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    try:
        pubs = {name: io.create_publisher(t, name, 10) for name, t in INPUTS.items()}
        received = {"depth": [], "depth/uncertainty": []}
        for name in received:
            io.create_subscription(Image, name, received[name].append, 10)
        executor.add_node(node)
        executor.add_node(io)
        assert _spin_until(executor, lambda: all(p.get_subscription_count() for p in pubs.values()))
        assert _spin_until(executor, lambda: node._selection().uncertainty)

        def outputs_for(stamp_ns):
            for name, msg in zip(("left/camera_info", "right/camera_info"), scene.camera_info_msgs(stamp_ns),
                                 strict=True):
                pubs[name].publish(msg)
            left, right = scene.pair_msgs(stamp_ns)
            pubs["left/image_rect"].publish(left)
            pubs["right/image_rect"].publish(right)

            def found(topic):
                return [m for m in received[topic] if stamp_to_ns(m.header.stamp) == stamp_ns]

            assert _spin_until(executor, lambda: found("depth") and found("depth/uncertainty"))
            return image_to_array(found("depth")[0]), image_to_array(found("depth/uncertainty")[0])

        depth, sigma = outputs_for(SECOND)
        assert np.array_equal(np.isnan(sigma), np.isnan(depth)) and np.isfinite(sigma).any()

        for name, value in (("fill_holes_max_px", 64), ("temporal_alpha", 0.4), ("temporal_delta", 0.5),
                            ("temporal_hold_frames", 2)):
            [result] = node.set_parameters([Parameter(name, value=value)])
            assert result.successful, result.reason
        [refused] = node.set_parameters([Parameter("temporal_alpha", value=1.5)])
        assert not refused.successful and node.get_parameter("temporal_alpha").value == 0.4
        outputs_for(2 * SECOND)                                  # applied from this pair on
        config = node.processor.config
        assert (config.fill_holes_max_px, config.temporal_alpha, config.temporal_delta,
                config.temporal_hold_frames) == (64, 0.4, 0.5, 2)
        assert node.processor.warmup_frames == 2 + 13            # ceil(log(1e-3 / 0.5) / log(0.6)) = 13
    finally:
        executor.shutdown()
        node.destroy_node()
        io.destroy_node()
