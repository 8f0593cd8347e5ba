"""One stereo rig's part of depth_node: its inputs, pairing, DepthProcessor, publishers and status.

`Rig` is what the node holds once per camera pair: with parameter `rigs` empty the node has one rig
named "" on today's topics (`left/image_rect` ... -> `depth` ...); with `rigs: [front, rear]` one per
name, every topic under `<rig>/`. A rig subscribes its images and camera_infos (reliability auto or
fixed, make-before-break re-subscription), decodes and pairs them in the executor thread, leaves the
newest pair in its one-slot mailbox for its worker thread, publishes that pair's outputs, and keeps the
figures of its status line and /diagnostics entry. The backend, the worker loop, the warnings and the
live parameters are the node's (depth_node.py): it composes rigs around one shared backend.

No rig knows another: a silent camera, an unusable calibration or a refused QoS shows in its own
counters and warnings (its topic names are in them) while the others go on.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSPolicyKind,
    QoSProfile,
    ReliabilityPolicy,
    qos_policy_name_from_kind,
)
from rclpy.qos_overriding_options import InvalidQosOverridesError, QoSOverridingOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from . import qos
from .conversions import stamp_to_ns
from .diagnostics import StatusFigures
from .params import DepthNodeConfig, ParameterError
from .processor import SIDES, DepthOutputs, DepthProcessor, InputError, OutputSelection
from .qos import AutoReliability, SubscriptionHandover
from .topics import InputTopics, input_topics
from .transport_diagnosis import InputContext, InputMonitor

_LATENCIES_KEPT = 1000   # per status period; bounded even with the status line off
_HANDOVER_MAX_S = 5.0    # an old subscription goes by then even if the new one never overlapped it
_INFO_WAIT_MIN_S, _INFO_WAIT_MAX_S = 0.05, 0.5
# Output topic names relative to the rig's namespace (attribute, topic, message type).
OUTPUTS = (("depth", "depth", Image), ("depth_info", "depth/camera_info", CameraInfo),
           ("disparity", "disparity", DisparityImage), ("points", "points2", PointCloud2),
           ("confidence", "confidence", Image), ("uncertainty", "depth/uncertainty", Image),
           ("color", "depth/color", Image))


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


class RigStats:
    """Counters of one status period (and totals), shared by the executor and the worker thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.images = dict.fromkeys(SIDES, 0)
        self.pairs = 0
        self.outputs = 0
        # Per published pair, seconds: (latency, queued behind the previous pair, backend compute).
        self.latencies_s: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=_LATENCIES_KEPT)
        self.total_outputs = 0
        self.period_start = time.monotonic()

    def take(self) -> tuple[float, dict[str, int], int, int, collections.deque[tuple[float, float, float]]]:
        """(seconds, images per side, pairs, outputs, latency samples) since the last take; resets them."""
        with self.lock:
            now = time.monotonic()
            snapshot = (now - self.period_start, dict(self.images), self.pairs, self.outputs,
                        self.latencies_s)
            self.images, self.pairs, self.outputs = dict.fromkeys(SIDES, 0), 0, 0
            self.latencies_s = collections.deque(maxlen=_LATENCIES_KEPT)
            self.period_start = now
        return snapshot


class PeriodProblems:
    """Warnings of one status period, for /diagnostics (guarded by the node's warning lock)."""

    def __init__(self) -> None:
        self.input = 0
        self.backend = 0
        self.last = ""

    def add(self, err: InputError) -> None:
        if err.kind == "backend":
            self.backend += 1
        else:
            self.input += 1
        self.last = str(err)


@dataclass
class RigInput:
    """One input subscription: what it reads and the reliability it has now."""

    role: str                      # "left", "right", "left_info", "right_info"
    topic: str                     # resolved topic subscribed
    msg_type: Any
    callback: Any
    reliability: str
    auto: AutoReliability | None   # None: fixed by the parameter or an explicit qos_override
    override_reliability: bool     # qos_overrides.<topic>.subscription.reliability was given
    handover: SubscriptionHandover
    subscription: Any = None
    generation: int = 0            # of `subscription`; callbacks of older ones come from `retiring`
    retiring: Any = None           # the subscription before the last auto change, until handed over
    retire_by: float = 0.0         # time.monotonic() when `retiring` goes regardless


class Rig:
    """One stereo camera pair of `node` (a DepthNode): `name` "" is the single rig on the plain topics.

    config: this rig's DepthNodeConfig (the node-wide values with `overrides`, {parameter: value} of
    its `<rig>.<parameter>` names). The node builds `processor` at configure; `open_outputs`,
    `open_inputs` at activate; `mailbox` and `worker` are the node's worker thread of this rig.
    Counters: `pairs_total` (complete pairs received), `published` (pairs published).
    """

    def __init__(self, node: Any, name: str, config: DepthNodeConfig,
                 overrides: dict[str, Any] | None = None) -> None:
        self.node, self.name, self.config = node, name, config
        self.overrides = dict(overrides or {})
        self.prefix = f"{name}/" if name else ""
        self.input_topics: dict[str, InputTopics] = {
            side: input_topics(node.resolve_topic_name, side, config.image_transport, name) for side in SIDES}
        self.topics: dict[str, str] = {}
        for side, names in self.input_topics.items():
            self.topics[side], self.topics[f"{side}_info"] = names.subscribed_image, names.info
        self.processor: DepthProcessor | None = None
        # A camera_info written after its image (a separate driver thread) is waited for this long.
        self.info_wait_s = min(max(config.sync_slop, _INFO_WAIT_MIN_S), _INFO_WAIT_MAX_S)
        self.stats = RigStats()
        self.period = PeriodProblems()
        self.pending: DepthNodeConfig | None = None   # live parameters for the next pair
        self.mailbox = LatestMailbox()
        self.worker: threading.Thread | None = None
        self.dropped_reported = 0
        self.inputs: dict[str, RigInput] = {}
        self.monitor = InputMonitor(config.approximate_sync, config.sync_slop)
        self.stamps_warned = False
        self.publishers_offer: str | None = None
        self.image_bytes = 0
        self.info_pixels = 0
        self.hardware_id = ""
        self.pairs_total = 0
        self.published = 0
        self.publishers: dict[str, Any] = dict.fromkeys(name for name, _, _ in OUTPUTS)

    def describe(self) -> str:
        """'rig front' for a named rig, '' for the single one (log lines keep their old form)."""
        return f"rig {self.name}" if self.name else ""

    # outputs -------------------------------------------------------------------------------
    def open_outputs(self) -> None:
        """Create the output publishers (reliable, keep last 1) under the rig's namespace."""
        output_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                reliability=ReliabilityPolicy.RELIABLE)
        for name, topic, msg_type in OUTPUTS:
            self.publishers[name] = self.node.create_publisher(msg_type, self.prefix + topic, output_qos)

    def close_outputs(self) -> None:
        # points first: selection() reads it to tell whether the outputs are open
        for name in ("points", *(n for n, _, _ in OUTPUTS if n != "points")):
            publisher = self.publishers.get(name)
            if publisher is not None:
                self.node.destroy_publisher(publisher)
                self.publishers[name] = None

    def selection(self) -> OutputSelection:
        """The outputs that have subscribers now (none while the outputs are closed)."""
        pub = self.publishers
        if pub["points"] is None:  # outputs closed
            return OutputSelection(False, False, False)
        return OutputSelection(
            depth=pub["depth"].get_subscription_count() > 0 or pub["depth_info"].get_subscription_count() > 0,
            disparity=pub["disparity"].get_subscription_count() > 0,
            points=pub["points"].get_subscription_count() > 0,
            confidence=pub["confidence"].get_subscription_count() > 0,
            uncertainty=pub["uncertainty"].get_subscription_count() > 0,
            color=pub["color"].get_subscription_count() > 0)

    def publish(self, out: DepthOutputs) -> None:
        pub = self.publishers
        if out.depth is not None:
            pub["depth"].publish(out.depth)
            pub["depth_info"].publish(out.depth_info)
        for name in ("disparity", "points", "confidence", "uncertainty", "color"):
            message = getattr(out, name)
            if message is not None:
                pub[name].publish(message)

    # inputs (executor thread) ----------------------------------------------------------------
    def on_info(self, side: str, msg: CameraInfo) -> None:
        self.info_pixels = int(msg.width) * int(msg.height)
        try:
            self.processor.add_info(side, msg)
        except InputError as err:
            self.node._warn(err, rig=self)

    def on_image(self, side: str, msg: Image | CompressedImage) -> None:
        receive = time.monotonic_ns()
        with self.stats.lock:
            self.stats.images[side] += 1
        self.monitor.image(side, stamp_to_ns(msg.header.stamp))
        self.image_bytes = len(msg.data)
        if side == "left":
            self.hardware_id = msg.header.frame_id
        if not self.selection().any:
            return
        try:
            pair = self.processor.add_image(side, msg, receive)
        except InputError as err:
            self.node._warn(err, rig=self)
            return
        if pair is not None:
            with self.stats.lock:
                self.stats.pairs += 1
            self.pairs_total += 1
            self.node.pairs_total += 1
            self.mailbox.put(pair)

    def open_inputs(self) -> None:
        """Subscribe the images and camera_infos with their QoS (auto reliability: the node polls)."""
        cfg, node = self.config, self.node
        self.monitor.reset()
        image_type = CompressedImage if cfg.image_transport == "compressed" else Image
        overrides = node._given_overrides()
        for side, names in self.input_topics.items():
            for role, topic, msg_type, callback in (
                    (side, names.subscribed_image, image_type, lambda msg, s=side: self.on_image(s, msg)),
                    (f"{side}_info", names.info, CameraInfo, lambda msg, s=side: self.on_info(s, msg))):
                given = qos.explicit_override(overrides, topic, "reliability")
                mode = cfg.image_qos_reliability
                if given is not None and qos.policy_name(given) == qos.AUTO:
                    given, mode = None, qos.AUTO
                if given is None:
                    node._declare_reliability(topic, mode)
                reliability = qos.initial_reliability(mode, given)
                auto = AutoReliability(topic, reliability) if given is None and mode == qos.AUTO else None
                entry = RigInput(role, topic, msg_type, callback, reliability, auto, given is not None,
                                 SubscriptionHandover(kept=2 * cfg.image_qos_depth + 2))
                self.inputs[role] = entry
                self.subscribe(entry)

    def close_inputs(self) -> None:
        for entry in self.inputs.values():
            self.retire(entry)
            if entry.subscription is not None:
                self.node.destroy_subscription(entry.subscription)
        self.inputs = {}

    def subscribe(self, entry: RigInput) -> None:
        """(Re-)create the subscription of `entry` with its current reliability, make-before-break:
        a replaced one stays as `retiring` until the new one overlaps it (destroying it first lost
        the messages still in its queue: those of a busy executor, or a burst)."""
        profile = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.config.image_qos_depth,
            durability=DurabilityPolicy.VOLATILE,
            reliability=(ReliabilityPolicy.RELIABLE if entry.reliability == qos.RELIABLE
                         else ReliabilityPolicy.BEST_EFFORT))
        # An explicit reliability override is declared (and wins); otherwise auto owns the policy.
        kinds = [QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH]
        if entry.override_reliability:
            kinds.append(QoSPolicyKind.RELIABILITY)
        role = entry.role
        events = {"incompatible_qos": lambda event, r=role: self.on_incompatible_qos(r, event)}
        if entry.role in SIDES:
            events["message_lost"] = lambda event, r=role: self.on_message_lost(r, event)
        generation = entry.generation + 1
        try:
            try:
                subscription = self._create_subscription(entry, generation, profile, kinds, events)
            except UnsupportedEventTypeError:  # an RMW without message-lost events: stamps decide alone
                events.pop("message_lost")
                subscription = self._create_subscription(entry, generation, profile, kinds, events)
        except (RuntimeError, InvalidQosOverridesError) as err:  # rclpy's errors for a bad qos_override
            raise ParameterError(f"qos_overrides.{entry.topic}.subscription: {err}") from err
        if entry.subscription is not None:
            self.retire(entry)   # a handover still under way: its old one goes now
            entry.retiring, entry.retire_by = entry.subscription, time.monotonic() + _HANDOVER_MAX_S
            entry.handover.start()
        entry.subscription, entry.generation = subscription, generation
        entry.reliability = qos.policy_name(subscription.qos_profile.reliability)

    def _create_subscription(self, entry: RigInput, generation: int, profile: QoSProfile,
                             kinds: list[Any], events: dict[str, Any]) -> Any:
        return self.node.create_subscription(
            entry.msg_type, entry.topic, lambda msg: self._take_input(entry, generation, msg), profile,
            qos_overriding_options=QoSOverridingOptions(kinds),
            event_callbacks=SubscriptionEventCallbacks(**events))

    def _take_input(self, entry: RigInput, generation: int, msg: Any) -> None:
        """A message from one of `entry`'s subscriptions: to its callback unless the other one of a
        handover delivered it already; the first such duplicate from the new one ends the overlap."""
        take, retire_old = entry.handover.offer(stamp_to_ns(msg.header.stamp), generation == entry.generation)
        if retire_old:
            self.retire(entry)
        if take:
            entry.callback(msg)
        else:
            self.node.duplicates_dropped += 1

    def retire(self, entry: RigInput) -> None:
        """Destroy the old subscription of a handover, if any."""
        if entry.retiring is not None:
            self.node.destroy_subscription(entry.retiring)
            entry.retiring = None
            entry.handover.old_gone()

    # QoS and transport diagnosis (executor thread) --------------------------------------------
    def poll_publishers(self) -> None:
        """Auto reliability: follow what the publishers of each input offer now."""
        node, offers = self.node, {}
        for entry in list(self.inputs.values()):
            if entry.retiring is not None and time.monotonic() >= entry.retire_by:
                self.retire(entry)   # no overlap seen (the publishers went quiet): nothing to lose
            infos = node.get_publishers_info_by_topic(entry.topic)
            offered = [qos.policy_name(info.qos_profile.reliability) for info in infos]
            offers[entry.role] = qos.offered_reliability(offered)
            change = entry.auto.update(offered) if entry.auto is not None else None
            if change is not None:
                entry.reliability = change.new
                self.subscribe(entry)
                node.qos_changes.append(change)
                node.get_logger().info(change.describe())
        image_offers = {offers.get(side) for side in SIDES} - {None}
        self.publishers_offer = (None if not image_offers else
                                 qos.RELIABLE if image_offers == {qos.RELIABLE} else qos.BEST_EFFORT)

    def diagnose(self) -> None:
        """Images lost in transport, stamps that differ, one camera only: warnings naming its topics."""
        cfg, node = self.config, self.node
        reliabilities = {self.inputs[side].reliability for side in SIDES if side in self.inputs}
        context = InputContext(
            subscription_reliability=qos.RELIABLE if reliabilities == {qos.RELIABLE} else qos.BEST_EFFORT,
            publishers_offer=self.publishers_offer, image_bytes=self.image_bytes,
            info_pixels=self.info_pixels,
            approximate_sync=cfg.approximate_sync, sync_slop_s=cfg.sync_slop)
        topics = f"{self.processor.topics['left']} + {self.processor.topics['right']}"
        for diagnosis in self.monitor.diagnose(context):
            if diagnosis.kind == "one_camera":
                node.diagnoses.append(diagnosis)
                node._warn(InputError(self.processor.topics[diagnosis.side], diagnosis.message, "one_camera"),
                           unhealthy=True, rig=self)
                continue
            if diagnosis.kind == "stamps":
                if self.stamps_warned:
                    continue
                self.stamps_warned = True
            node.diagnoses.append(diagnosis)
            node._warn(InputError(topics, diagnosis.message, diagnosis.kind), unhealthy=False, rig=self)

    def on_message_lost(self, side: str, event: Any) -> None:
        self.monitor.lost(side, event.total_count_change)

    def on_incompatible_qos(self, role: str, event: Any) -> None:
        entry = self.inputs.get(role)
        if entry is None or entry.auto is not None:
            return  # auto re-decides at the next graph poll
        policy = str(qos_policy_name_from_kind(event.last_policy_kind)).lower()
        self.node._warn(InputError(entry.topic, f"a publisher offers an incompatible QoS ({policy}); no "
                                   f"messages from it reach the {entry.reliability} subscription "
                                   "(image_qos_reliability auto follows the publishers)", "qos"),
                        unhealthy=False, rig=self)

    # status ----------------------------------------------------------------------------------
    def figures(self, problems: PeriodProblems, stalled_s: float | None) -> StatusFigures:
        """This rig's status figures since the last call (its counters restart)."""
        seconds, images, pairs, outputs, samples = self.stats.take()
        seconds = max(seconds, 1e-9)
        dropped_total = self.mailbox.dropped
        dropped, self.dropped_reported = max(dropped_total - self.dropped_reported, 0), dropped_total
        node = self.node
        return StatusFigures(
            period_s=seconds, left_images_per_s=images["left"] / seconds,
            right_images_per_s=images["right"] / seconds, pairs_per_s=pairs / seconds,
            outputs_per_s=outputs / seconds, pairs=pairs, outputs=outputs, dropped_newer=dropped,
            dropped_newer_total=dropped_total, dropped_unpaired_total=self.processor.dropped_unpaired,
            median_latency_s=_median([s[0] for s in samples]),
            median_queued_s=_median([s[1] for s in samples]),
            median_compute_s=_median([s[2] for s in samples]),
            backend=self.processor.backend.name,
            idle=not self.selection().any, stalled_s=stalled_s,
            input_publishers=sum(node.count_publishers(self.inputs[side].topic)
                                 for side in SIDES if side in self.inputs),
            input_warnings=problems.input, backend_failures=problems.backend, last_problem=problems.last)


def _median(values: list[float]) -> float | None:
    import statistics

    return statistics.median(values) if values else None
