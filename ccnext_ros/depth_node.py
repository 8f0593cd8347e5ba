"""depth_node: rectified stereo images in, metric depth, disparity and a point cloud out.

Subscribes left/image_rect, right/image_rect, left/camera_info, right/camera_info (remappable;
sensor-data QoS by default) and publishes depth, depth/camera_info, disparity and points2
(reliable, depth 1) stamped like the left image. The executor thread only decodes and pairs
images; one worker thread runs the backend on the newest complete pair (a one-slot mailbox, so
older pairs are dropped and counted when input outruns inference and latency stays bounded).
Nothing is computed while no output has a subscriber.

Status line (every status_period_s): input images/s per camera and pairs/s, outputs/s, pairs
dropped because a newer one arrived while the backend was busy, images the pairing discarded,
the median latency from receiving the image that completed a pair to publishing its outputs,
and the backend. Input problems are logged as warnings throttled per (topic, problem kind).

Run: `ros2 run ccnext_ros depth_node --ros-args --params-file config/kitti.yaml`.
"""

from __future__ import annotations

import collections
import statistics
import sys
import threading
import time
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from ccnext_core.errors import CCNeXtError
from ccnext_core.inference import make_backend

from .params import DepthNodeConfig, ParameterError, declare_parameters
from .processor import SIDES, DepthOutputs, DepthProcessor, InputError, OutputSelection

_NS_PER_S = 1e9
_WORKER_JOIN_S = 10.0
_LATENCIES_KEPT = 1000   # per status period; bounded even with the status line off
_INFO_WAIT_MIN_S, _INFO_WAIT_MAX_S = 0.05, 0.5


class LatestMailbox:
    """One-slot hand-over between threads: `put` replaces an unread item, `get` blocks for one.

    dropped counts the items replaced before anybody read them.
    """

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: Any = None
        self._closed = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """Leave `item` for the reader; True when it replaced an unread one."""
        with self._condition:
            replaced = self._item is not None
            self.dropped += replaced
            self._item = item
            self._condition.notify()
            return replaced

    def get(self, timeout: float | None = None) -> Any:
        """The newest item, waiting up to `timeout` s; None on timeout or once closed."""
        with self._condition:
            self._condition.wait_for(lambda: self._item is not None or self._closed, timeout)
            if self._closed:
                return None
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._condition:
            self._closed = True
            self._condition.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


class _Stats:
    """Counters of one status period (and totals), shared by the executor and the worker thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.images = dict.fromkeys(SIDES, 0)
        self.pairs = 0
        self.outputs = 0
        self.latencies_s: collections.deque[float] = collections.deque(maxlen=_LATENCIES_KEPT)
        self.total_outputs = 0
        self.period_start = time.monotonic()

    def take(self) -> tuple[float, dict[str, int], int, int, collections.deque[float]]:
        """(seconds, images per side, pairs, outputs, latencies) since the last take; resets them."""
        with self.lock:
            now = time.monotonic()
            snapshot = (now - self.period_start, dict(self.images), self.pairs, self.outputs,
                        self.latencies_s)
            self.images, self.pairs, self.outputs = dict.fromkeys(SIDES, 0), 0, 0
            self.latencies_s = collections.deque(maxlen=_LATENCIES_KEPT)
            self.period_start = now
        return snapshot


class DepthNode(Node):
    """The depth node. `backend` replaces the configured one (tests); kwargs go to rclpy Node.

    Raises ParameterError for bad parameters and CCNeXtError when the backend cannot be built.
    Test hooks: `warnings` (every input problem, logged or throttled), `warning_counts` (per
    kind), `pairs_total` (complete pairs received), `published` (pairs published).
    """

    def __init__(self, node_name: str = "depth_node", backend: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.config: DepthNodeConfig = declare_parameters(self)
        cfg = self.config
        if backend is None:
            backend = make_backend(cfg.backend)

        image_qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=cfg.image_qos_depth, durability=DurabilityPolicy.VOLATILE,
            reliability=(ReliabilityPolicy.BEST_EFFORT if cfg.image_qos_reliability == "best_effort"
                         else ReliabilityPolicy.RELIABLE))
        output_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                reliability=ReliabilityPolicy.RELIABLE)
        self._pub_depth = self.create_publisher(Image, "depth", output_qos)
        self._pub_depth_info = self.create_publisher(CameraInfo, "depth/camera_info", output_qos)
        self._pub_disparity = self.create_publisher(DisparityImage, "disparity", output_qos)
        self._pub_points = self.create_publisher(PointCloud2, "points2", output_qos)
        topics = {}
        self._subscriptions_kept = []
        for side in SIDES:
            image_sub = self.create_subscription(
                Image, f"{side}/image_rect", lambda msg, s=side: self._on_image(s, msg), image_qos)
            info_sub = self.create_subscription(
                CameraInfo, f"{side}/camera_info", lambda msg, s=side: self._on_info(s, msg), image_qos)
            topics[side], topics[f"{side}_info"] = image_sub.topic_name, info_sub.topic_name
            self._subscriptions_kept += [image_sub, info_sub]
        self.processor = DepthProcessor(cfg, backend, topics, notify=self.get_logger().warning)
        # A camera_info written after its image (a separate driver thread) is waited for this long.
        self._info_wait_s = min(max(cfg.sync_slop, _INFO_WAIT_MIN_S), _INFO_WAIT_MAX_S)

        self.warnings: collections.deque[str] = collections.deque(maxlen=200)
        self.warning_counts: collections.Counter[str] = collections.Counter()
        self.published = 0
        self.pairs_total = 0
        self._warn_lock = threading.Lock()
        self._last_logged: dict[tuple[str, str], float] = {}
        self._suppressed: collections.Counter[tuple[str, str]] = collections.Counter()
        self._unhealthy = False
        self._last_recovery_log = -float("inf")
        self._stats = _Stats()
        self._mailbox = LatestMailbox()
        self._worker = threading.Thread(target=self._work, name="depth_node_worker", daemon=True)
        self._worker.start()
        if cfg.status_period_s > 0:
            self.create_timer(cfg.status_period_s, self._log_status)

        backend_line = f"backend {self.processor.backend.name}"
        if cfg.backend.name == "ccnext":
            size = f"{cfg.backend.input_width}x{cfg.backend.input_height}"
            backend_line += (f" ({cfg.backend.weights}, {size}, "
                             f"{getattr(self.processor.backend, 'device', cfg.backend.device)}, "
                             f"{cfg.backend.precision})")
        self.get_logger().info(f"{backend_line}; sync {'approximate' if cfg.approximate_sync else 'exact'}; "
                               f"image QoS {cfg.image_qos_reliability} depth {cfg.image_qos_depth}")
        if cfg.backend_auto_selected:
            self.get_logger().info(
                "no CCNeXt weights configured, so the classical sgbm backend runs. To use CCNeXt set the "
                "'weights' parameter to a checkpoint file or to the directory of the authors' release files, "
                "e.g. --ros-args -p weights:=/path/to/ccnext.pt (backend auto picks ccnext then)")

    # executor thread -----------------------------------------------------------------------
    def _selection(self) -> OutputSelection:
        return OutputSelection(
            depth=self._pub_depth.get_subscription_count() > 0
            or self._pub_depth_info.get_subscription_count() > 0,
            disparity=self._pub_disparity.get_subscription_count() > 0,
            points=self._pub_points.get_subscription_count() > 0)

    def _on_info(self, side: str, msg: CameraInfo) -> None:
        try:
            self.processor.add_info(side, msg)
        except InputError as err:
            self._warn(err)

    def _on_image(self, side: str, msg: Image) -> None:
        receive = time.monotonic_ns()
        with self._stats.lock:
            self._stats.images[side] += 1
        if not self._selection().any:
            return
        try:
            pair = self.processor.add_image(side, msg, receive)
        except InputError as err:
            self._warn(err)
            return
        if pair is not None:
            with self._stats.lock:
                self._stats.pairs += 1
            self.pairs_total += 1
            self._mailbox.put(pair)

    def _log_status(self) -> None:
        seconds, images, pairs, outputs, latencies = self._stats.take()
        seconds = max(seconds, 1e-9)
        latency = f"{1e3 * statistics.median(latencies):.0f} ms" if latencies else "n/a"
        idle = "" if self._selection().any else " (idle: no subscribers)"
        self.get_logger().info(
            f"status: input {images['left'] / seconds:.1f}/{images['right'] / seconds:.1f} img/s (L/R), "
            f"{pairs / seconds:.1f} pairs/s; output {outputs / seconds:.1f}/s; "
            f"dropped {self._mailbox.dropped} "
            f"pairs (newer arrived) + {self.processor.dropped_unpaired} unpaired images; median latency "
            f"{latency}; backend {self.processor.backend.name}{idle}")

    # both threads --------------------------------------------------------------------------
    def _warn(self, err: InputError) -> None:
        key = (err.topic, err.kind)
        now = time.monotonic()
        with self._warn_lock:
            self.warnings.append(str(err))
            self.warning_counts[err.kind] += 1
            self._unhealthy = True
            # Throttled per (topic, kind): one call site logs many different problems, and
            # rclpy's own throttle (per call site) would let one problem hide another.
            last = self._last_logged.get(key)
            if last is not None and now - last < self.config.warning_throttle_s:
                self._suppressed[key] += 1
                return
            self._last_logged[key] = now
            suppressed = self._suppressed.pop(key, 0)
        more = f" ({suppressed} more since the last report)" if suppressed else ""
        self.get_logger().warning(f"{err}{more}")

    # worker thread -------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            pair = self._mailbox.get()
            if pair is None:
                return
            try:
                selection = self._selection()
                if not selection.any:
                    continue
                out = self.processor.process(pair, selection, self._info_wait_s)
            except InputError as err:
                self._warn(err)
                continue
            except Exception as err:  # the worker must outlive any backend failure (e.g. out of memory)
                if self._shutting_down():  # destroy_node / SIGINT invalidated the publishers
                    return
                problem = f"backend failed: {type(err).__name__}: {err}"
                self._warn(InputError(self.processor.backend.name, problem, "backend"))
                continue
            if self._mailbox.closed:
                return
            try:
                self._publish(out)
            except Exception as err:  # a shutdown (SIGINT) can invalidate the context mid-publish
                if self._shutting_down():
                    return
                self._warn(InputError("publish", f"{type(err).__name__}: {err}", "publish"))
                continue
            latency_s = (time.monotonic_ns() - out.receive_time_ns) / _NS_PER_S
            with self._stats.lock:
                self._stats.outputs += 1
                self._stats.latencies_s.append(latency_s)
            self.published += 1
            self._log_recovery()

    def _shutting_down(self) -> bool:
        return self._mailbox.closed or not self.context.ok()

    def _log_recovery(self) -> None:
        """`input is good again` after warnings, throttled like them (a looping bag recovers every loop)."""
        now = time.monotonic()
        with self._warn_lock:
            recovered, self._unhealthy = self._unhealthy, False
            if not recovered or now - self._last_recovery_log < self.config.warning_throttle_s:
                return
            self._last_recovery_log = now
        self.get_logger().info("input is good again: depth published")

    def _publish(self, out: DepthOutputs) -> None:
        if out.depth is not None:
            self._pub_depth.publish(out.depth)
            self._pub_depth_info.publish(out.depth_info)
        if out.disparity is not None:
            self._pub_disparity.publish(out.disparity)
        if out.points is not None:
            self._pub_points.publish(out.points)

    def destroy_node(self) -> None:
        self._mailbox.close()
        if self._worker.is_alive():
            self._worker.join(_WORKER_JOIN_S)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Entry point of `ros2 run ccnext_ros depth_node` / `ccnext-depth-node`; returns the exit code."""
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as err:  # e.g. an unreadable --params-file
        print(f"error: cannot start ROS: {str(err).splitlines()[0]}", file=sys.stderr)
        return 1
    node = None
    try:
        node = DepthNode()
        rclpy.spin(node)
    except (ParameterError, CCNeXtError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except _rclpy.RCLError:
        # A SIGTERM can shut the context down between two waits of the executor; rclpy then
        # reports the invalid context instead of ExternalShutdownException.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
