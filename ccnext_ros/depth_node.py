"""depth_node: rectified stereo images in, metric depth, disparity and a point cloud out.

Subscribes left/image_rect and right/image_rect (remappable; `<topic>/compressed` CompressedImage
with `image_transport: compressed`) and the camera_info beside each resolved image topic (unless
left/camera_info, right/camera_info are remapped), and publishes depth, depth/camera_info,
disparity and points2 (reliable, depth 1) stamped like the left image. Input reliability `auto`
follows each topic's publishers (a graph poll every second, see qos.py); `qos_overrides.*` win.
A subscription it re-creates is made before the old one goes (no pair lost at the switch).
A transport diagnosis every few seconds tells images lost on the way from stamps that differ
(transport_diagnosis.py). The executor thread only decodes and pairs
images; one worker thread runs the backend on the newest complete pair (a one-slot mailbox, so
older pairs are dropped and counted when input outruns inference and latency stays bounded).
Nothing is computed while no output has a subscriber.

Status line and /diagnostics (every status_period_s): input images/s per camera and pairs/s,
outputs/s, pairs dropped because a newer one arrived while the backend was busy, images the
pairing discarded, the median latency from receiving the image that completed a pair to
publishing its outputs, and the backend; /diagnostics adds a level (diagnostics.py). Input
problems are logged as warnings throttled per (topic, problem kind). `confidence` (32FC1 in
[0, 1]), `depth/uncertainty` (32FC1 sigma_z metres) and `depth/color` (rgb8, the depth on the
demo's colour scale) are published while they have subscribers. The calibration health
(processor.py) is a second /diagnostics status.

Liveness: a pair that takes longer than its deadline (isolated.ComputeDeadline: a start-up deadline
for the first pair, then a floor or 10 x the 95th percentile of the recent pairs) is a stall: a
backend in a child process kills and replaces the child itself (one warning, depth back with the
next pair); one in the node's process cannot be stopped, so the node warns (throttled) and
/diagnostics says "stalled" until it answers. Deactivate waits _WORKER_JOIN_S for the pair in
progress, then kills a child backend; activate refuses (the transition fails, saying why) while an
in-process backend is still inside a pair from before.

Run: `ros2 run ccnext_ros depth_node --ros-args --params-file config/kitti.yaml`.
"""

from __future__ import annotations

import collections
import signal
import statistics
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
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

from ccnext_core.cli import printable
from ccnext_core.errors import CCNeXtError
from ccnext_core.runtime.backend import close_backend, make_backend
from ccnext_core.runtime.isolated import BackendStalledError, ChildProcessBackend, ComputeDeadline
from ccnext_core.runtime.memory import release_freed_memory
from ccnext_core.stereo.sgbm import SgbmMatcher

from . import qos
from .conversions import stamp_to_ns
from .diagnostics import StatusFigures, build_diagnostics, calibration_status
from .params import (
    DepthNodeConfig,
    ParameterError,
    check_params_files,
    declare_parameters,
    is_ros_own,
    live_update,
    unused_params_files,
)
from .processor import SIDES, DepthOutputs, DepthProcessor, InputError, MaskSizeError, OutputSelection
from .qos import AutoReliability, ReliabilityChange, SubscriptionHandover
from .topics import input_topics
from .transport_diagnosis import Diagnosis, InputContext, InputMonitor

_NS_PER_S = 1e9
_WORKER_JOIN_S = 10.0    # deactivate (and activate after it) waits this long for the pair in progress
_CANCEL_JOIN_S = 2.0     # then a backend that can be cancelled (a child process) is killed: this long
_SHUTDOWN_JOIN_S = 1.0   # at shutdown (SIGINT) the pair in progress gets this long before the cancel
_WATCH_PERIOD_S = 1.0    # how often the stall watch looks at the pair in progress
_LATENCIES_KEPT = 1000   # per status period; bounded even with the status line off
_GRAPH_POLL_S = 1.0      # how often auto reliability looks at the input topics' publishers
_HANDOVER_MAX_S = 5.0    # an old subscription goes by then even if the new one never overlapped it
_DIAGNOSIS_PERIOD_S = 2.0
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


class _PeriodProblems:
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
class _Input:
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


class DepthNode(Node):
    """The depth node. `backend` replaces the configured one (tests); kwargs go to rclpy Node.

    Raises ParameterError for bad parameters and CCNeXtError when the backend cannot be built.
    Its life in four steps, which DepthLifecycleNode calls from its transitions and this node
    runs at construction: `configure_pipeline` (parameters, backend), `activate_pipeline`
    (publishers, subscriptions, worker, status), `deactivate_pipeline`, `release_pipeline`.
    Live parameters (params.LIVE_PARAMETERS) are validated when set and reach the processor
    between two pairs.
    Test hooks: `warnings` (every input problem, logged or throttled), `warning_counts` (per
    kind), `pairs_total` (complete pairs received), `published` (pairs published),
    `diagnoses` (transport / stamp diagnoses made), `qos_changes` (auto reliability changes),
    `duplicates_dropped` (messages both subscriptions of a handover delivered, taken once).
    """

    # True: the node configures and activates itself at construction; DepthLifecycleNode waits for
    # its lifecycle transitions instead.
    _starts_active = True
    # backend_process auto: ccnext in the node's process (no copy per pair); the lifecycle node
    # runs it in a child so that cleanup gives its memory back.
    _backend_in_child_by_default = False
    # When the parameters that are not live can be set (the refusal says it).
    _fixed_parameters_when = "at start (read-only)"

    def __init__(self, node_name: str = "depth_node", backend: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._given_backend = backend
        self.processor: DepthProcessor | None = None
        self._status_timer: Any = None
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._pub_diagnostics: Any = None
        self._parameters_callback: Any = None
        self._closing = False   # destroy_node has begun: a pair in progress is not waited for long
        self._watch_timer: Any = None
        if self._starts_active:
            try:
                self.configure_pipeline()
                self.activate_pipeline()
            except BaseException:
                # A half-built node (e.g. a bad qos_override on the last input) must not keep its
                # subscriptions on the graph until the context ends.
                self.destroy_node()
                raise

    def configure_pipeline(self) -> None:
        """Parameters and backend (weights loaded), the processor and the counters; nothing opened.

        Raises ParameterError for bad parameters and CCNeXtError when the backend cannot be built.
        """
        self.config: DepthNodeConfig = declare_parameters(self, not self._starts_active)
        cfg = self.config
        self.input_topics = {side: input_topics(self.resolve_topic_name, side, cfg.image_transport)
                             for side in SIDES}
        topics = {}
        for side, names in self.input_topics.items():
            topics[side], topics[f"{side}_info"] = names.subscribed_image, names.info
        problems = qos.override_problems(self._given_overrides(), topics.values())
        if problems:
            raise ParameterError("; ".join(problems))
        backend = self._given_backend if self._given_backend is not None else self._build_backend(cfg)
        try:
            self.processor = DepthProcessor(cfg, backend, topics, notify=self.get_logger().warning)
        except BaseException:
            close_backend(backend)   # a backend process must not outlive a failed configure
            raise
        # A camera_info written after its image (a separate driver thread) is waited for this long.
        self._info_wait_s = min(max(cfg.sync_slop, _INFO_WAIT_MIN_S), _INFO_WAIT_MAX_S)

        self.warnings: collections.deque[str] = collections.deque(maxlen=200)
        self.warning_counts: collections.Counter[str] = collections.Counter()
        self.diagnoses: list[Diagnosis] = []
        self.qos_changes: list[ReliabilityChange] = []
        self.published = 0
        self.pairs_total = 0
        self.duplicates_dropped = 0
        self._warn_lock = threading.Lock()
        self._last_logged: dict[tuple[str, str], float] = {}
        self._suppressed: collections.Counter[tuple[str, str]] = collections.Counter()
        self._unhealthy = False
        self._last_recovery_log = -float("inf")
        self._stats = _Stats()
        self._period = _PeriodProblems()
        self._dropped_reported = 0
        self._hardware_id = ""
        self._pending: DepthNodeConfig | None = None   # live parameters for the next pair
        self._mailbox = LatestMailbox()
        self._worker: threading.Thread | None = None
        # Workers that deactivate could not stop (an in-process backend inside a pair): activate waits.
        self._old_workers: list[threading.Thread] = []
        self._computing: dict[int, float] = {}   # worker thread id -> monotonic start of its pair
        self._deadline = ComputeDeadline()      # of the pairs measured here (in-process backends)
        self._inputs: dict[str, _Input] = {}
        self._input_timers: list[Any] = []
        self._monitor = InputMonitor(cfg.approximate_sync, cfg.sync_slop)
        self._stamps_warned = False
        self._publishers_offer: str | None = None
        self._image_bytes = 0
        self._pub_depth = self._pub_depth_info = self._pub_disparity = self._pub_points = None
        self._pub_confidence = None
        self._pub_uncertainty = None
        self._pub_color = None
        self._mask_errors_said: set[str] = set()
        if self._parameters_callback is None:
            self._parameters_callback = self.add_on_set_parameters_callback(self._on_set_parameters)

    def activate_pipeline(self) -> None:
        """Publishers, subscriptions, the worker, the status line and /diagnostics: the node works.

        On failure whatever was opened is closed again before the error propagates.
        Raises BackendStalledError, opening nothing, while an in-process backend is still inside a
        pair that deactivate could not wait for (it cannot be stopped; depth would never come).
        """
        self._wait_for_old_workers()
        try:
            self.open_outputs()
            self.open_inputs()
            self.start_worker()
            self.start_status()
        except BaseException:
            self.deactivate_pipeline()
            raise
        self._log_start()

    def deactivate_pipeline(self) -> None:
        """Undo activate_pipeline: no subscriptions, no worker, no publishers, no status (no work)."""
        self.stop_status()
        self.close_inputs()
        self.stop_worker()
        self.close_outputs()

    def _build_backend(self, cfg: DepthNodeConfig) -> Any:
        """The configured backend; ccnext in a child process where backend_process says so."""
        process = cfg.backend_process
        if process == "auto":
            process = "child" if self._backend_in_child_by_default else "inline"
        if cfg.backend.name == "ccnext" and process == "child":
            return ChildProcessBackend(cfg.backend)
        return make_backend(cfg.backend)

    def release_pipeline(self) -> None:
        """Drop the processor and with it the backend (its process ended); the freed memory goes back."""
        if self.processor is not None:
            close_backend(self.processor.backend)
        self.processor = None
        self._pending = None
        self._mailbox = LatestMailbox()   # a pair left in the old one holds images
        # A worker still stuck in the old backend publishes nothing (its mailbox is closed); the next
        # configure builds a new backend that does not wait for it.
        self._old_workers = []
        self._computing = {}
        release_freed_memory()

    def _log_start(self) -> None:
        cfg = self.config
        backend_line = f"backend {self.processor.backend.name}"
        if cfg.backend.name == "ccnext":
            size = f"{cfg.backend.input_width}x{cfg.backend.input_height}"
            describe = getattr(self.processor.backend, "describe", None)  # device, precision choice, CPU
            detail = describe() if describe else f"{cfg.backend.device}, {cfg.backend.precision}"
            backend_line += f" ({cfg.backend.weights}, {size}, {detail})"
        inputs = ", ".join(f"{i.topic} ({i.reliability}{' auto' if i.auto else ''})"
                           for i in self._inputs.values())
        self.get_logger().info(f"{backend_line}; sync {'approximate' if cfg.approximate_sync else 'exact'}; "
                               f"image QoS {cfg.image_qos_reliability} depth {cfg.image_qos_depth}, "
                               f"transport {cfg.image_transport}; inputs {inputs}")
        if cfg.backend_auto_selected:
            self.get_logger().info(
                "no CCNeXt weights configured, so the classical sgbm backend runs. To use CCNeXt set the "
                "'weights' parameter to a checkpoint file or to the directory of the authors' release files, "
                "e.g. --ros-args -p weights:=/path/to/ccnext.pt (backend auto picks ccnext then)")

    # set-up and tear-down (a lifecycle node calls these from its transitions) ----------------
    def open_outputs(self) -> None:
        """Create the output publishers (reliable, keep last 1)."""
        output_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                reliability=ReliabilityPolicy.RELIABLE)
        self._pub_depth = self.create_publisher(Image, "depth", output_qos)
        self._pub_depth_info = self.create_publisher(CameraInfo, "depth/camera_info", output_qos)
        self._pub_disparity = self.create_publisher(DisparityImage, "disparity", output_qos)
        self._pub_points = self.create_publisher(PointCloud2, "points2", output_qos)
        self._pub_confidence = self.create_publisher(Image, "confidence", output_qos)
        self._pub_uncertainty = self.create_publisher(Image, "depth/uncertainty", output_qos)
        self._pub_color = self.create_publisher(Image, "depth/color", output_qos)

    def close_outputs(self) -> None:
        # points first: _selection reads it to tell whether the outputs are open
        for name in ("_pub_points", "_pub_depth", "_pub_depth_info", "_pub_disparity", "_pub_confidence",
                     "_pub_uncertainty", "_pub_color"):
            publisher = getattr(self, name)
            if publisher is not None:
                self.destroy_publisher(publisher)
                setattr(self, name, None)

    def open_inputs(self) -> None:
        """Subscribe the images and camera_infos with their QoS; poll the graph for auto reliability."""
        cfg = self.config
        self._monitor.reset()
        image_type = CompressedImage if cfg.image_transport == "compressed" else Image
        overrides = self._given_overrides()
        for side, names in self.input_topics.items():
            for role, topic, msg_type, callback in (
                    (side, names.subscribed_image, image_type, lambda msg, s=side: self._on_image(s, msg)),
                    (f"{side}_info", names.info, CameraInfo, lambda msg, s=side: self._on_info(s, msg))):
                given = qos.explicit_override(overrides, topic, "reliability")
                mode = cfg.image_qos_reliability
                if given is not None and qos.policy_name(given) == qos.AUTO:
                    given, mode = None, qos.AUTO
                if given is None:
                    self._declare_reliability(topic, mode)
                reliability = qos.initial_reliability(mode, given)
                auto = AutoReliability(topic, reliability) if given is None and mode == qos.AUTO else None
                entry = _Input(role, topic, msg_type, callback, reliability, auto, given is not None,
                               SubscriptionHandover(kept=2 * cfg.image_qos_depth + 2))
                self._inputs[role] = entry
                self._subscribe(entry)
        self._input_timers = [self._housekeeping_timer(_GRAPH_POLL_S, self._poll_publishers),
                              self._housekeeping_timer(_DIAGNOSIS_PERIOD_S, self._diagnose)]

    def _given_overrides(self) -> dict[str, Any]:
        """The qos_overrides.* values the user gave (params files, -p)."""
        # rclpy keeps only what the user gave here; there is no public accessor.
        return {name: p.value for name, p in self._parameter_overrides.items()
                if name.startswith("qos_overrides.")}

    def _declare_reliability(self, topic: str, mode: str) -> None:
        """Declare qos_overrides.<topic>.subscription.reliability when the user gave none, so that
        `ros2 param list` shows it can be overridden; it holds the mode (auto follows the publishers).
        Not declared through rclpy's QoS options: rclpy would pin the first reliability auto chose."""
        name = qos.override_name(topic, "reliability")
        if not self.has_parameter(name):
            self.declare_parameter(name, mode, ParameterDescriptor(
                description=f"reliability for subscription `{topic}`: {mode} (image_qos_reliability); "
                            "give reliable or best_effort at start to fix it", read_only=True))

    def close_inputs(self) -> None:
        for timer in self._input_timers:
            self.destroy_timer(timer)
        self._input_timers = []
        for entry in self._inputs.values():
            self._retire(entry)
            if entry.subscription is not None:
                self.destroy_subscription(entry.subscription)
        self._inputs = {}

    def start_worker(self) -> None:
        """Start the inference thread with a fresh one-slot mailbox, and the stall watch.

        A previous worker still alive keeps its own (closed) mailbox and ends after its pair: it is
        never reused, since it leaves at the closed mailbox it holds.
        """
        if self._worker is not None and self._worker.is_alive():
            if not self._mailbox.closed:
                return   # running already
            self._old_workers.append(self._worker)
        mailbox = self._mailbox = LatestMailbox()
        self._dropped_reported = 0
        self._worker = threading.Thread(target=self._work, args=(mailbox,), name="depth_node_worker",
                                        daemon=True)
        self._worker.start()
        if self._watch_timer is None:
            self._watch_timer = self._housekeeping_timer(_WATCH_PERIOD_S, self._watch_backend)

    def stop_worker(self) -> None:
        """Close the mailbox and let the worker finish its pair: _WORKER_JOIN_S (at shutdown
        _SHUTDOWN_JOIN_S), then a backend that can be cancelled (a child process) is killed; a worker
        still inside a pair after that (an in-process backend) is left to finish it, its result
        dropped, and activate_pipeline waits for it."""
        if self._watch_timer is not None:
            self.destroy_timer(self._watch_timer)
            self._watch_timer = None
        self._mailbox.close()
        worker = self._worker
        if worker is None or not worker.is_alive():
            return
        waited = _SHUTDOWN_JOIN_S if self._closing else _WORKER_JOIN_S
        worker.join(waited)
        backend = self.processor.backend if self.processor is not None else None
        cancel = getattr(backend, "cancel", None)
        if worker.is_alive() and cancel is not None:
            if not self._closing:
                self.get_logger().warning(
                    f"backend {backend.name}: the pair in progress did not finish within {waited:g} s; "
                    "its process is killed (a new one starts with the next pair)")
            cancel()
            worker.join(_CANCEL_JOIN_S)
        if worker.is_alive():
            self._old_workers.append(worker)
            if not self._closing:
                self.get_logger().warning(
                    f"backend {getattr(backend, 'name', '?')} is still inside a pair after {waited:g} s "
                    "and runs in this process (it cannot be stopped): its result is dropped; activate "
                    "waits for it and fails if it does not return")

    def _wait_for_old_workers(self) -> None:
        """Wait up to _WORKER_JOIN_S for workers deactivate left in a pair; BackendStalledError if one
        stays."""
        end = time.monotonic() + _WORKER_JOIN_S
        for worker in self._old_workers:
            worker.join(max(end - time.monotonic(), 0.0))
        self._old_workers = [worker for worker in self._old_workers if worker.is_alive()]
        if not self._old_workers:
            return
        stalled = self._stall_s()
        busy = f" for {stalled:.0f} s" if stalled is not None else ""
        name = self.processor.backend.name if self.processor is not None else "?"
        raise BackendStalledError(
            f"backend {name} is still inside a pair from before the deactivate{busy} and runs in the "
            "node's process, so it cannot be stopped: activate again once it returns, or cleanup and "
            "configure for a new backend")

    # the stall watch (executor thread) -------------------------------------------------------
    def _backend_deadline(self) -> ComputeDeadline:
        """The deadline of a backend that keeps its own (a child process), else the node's."""
        backend = self.processor.backend if self.processor is not None else None
        own = getattr(backend, "deadline", None)
        return own if isinstance(own, ComputeDeadline) else self._deadline

    def _stall_s(self) -> float | None:
        """Seconds the oldest pair in progress has taken, when past its deadline; None otherwise."""
        starts = list(self._computing.values())
        if not starts:
            return None
        elapsed = time.monotonic() - min(starts)
        return elapsed if elapsed > self._backend_deadline().seconds() else None

    def _watch_backend(self) -> None:
        """Warn (throttled) about a pair past its deadline in a backend nothing can stop."""
        stalled = self._stall_s()
        backend = self.processor.backend if self.processor is not None else None
        if stalled is None or backend is None or getattr(backend, "watchdog", False):
            return   # a child backend kills and replaces itself at its deadline, and says so
        hint = (" (backend_process child runs it in a process that is killed and replaced)"
                if backend.name == "ccnext" else "")
        self._warn(InputError(
            backend.name, f"stalled: no answer for {stalled:.0f} s ({self._deadline.describe()}); it runs "
            f"in the node's process and cannot be stopped, depth resumes if it returns{hint}", "stalled"))

    def start_status(self) -> None:
        """Status line and /diagnostics every status_period_s (none when it is 0)."""
        self.stop_status()
        if self.config.status_period_s > 0:
            self._pub_diagnostics = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
            self._status_timer = self._housekeeping_timer(self.config.status_period_s, self._log_status)

    def _housekeeping_timer(self, period_s: float, callback: Any) -> Any:
        """A timer on the steady clock (it runs with use_sim_time and no /clock) whose callback
        cannot stop the executor: an unexpected exception is logged (throttled) and the node goes on."""
        def guarded() -> None:
            try:
                callback()
            except Exception as err:  # a housekeeping bug must not kill the node
                if not self.context.ok():
                    return
                name = getattr(callback, "__name__", "timer").lstrip("_")
                self._warn(InputError(name, f"internal error, skipped: {type(err).__name__}: {err}",
                                      "internal"), unhealthy=False)
        return self.create_timer(period_s, guarded, clock=self._steady_clock)

    def stop_status(self) -> None:
        if self._status_timer is not None:
            self.destroy_timer(self._status_timer)
            self._status_timer = None
        if self._pub_diagnostics is not None:
            self.destroy_publisher(self._pub_diagnostics)
            self._pub_diagnostics = None

    # live parameters ----------------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Any]) -> SetParametersResult:
        """Accept live parameters that validate (applied from the next pair on); refuse the rest."""
        parameters = [p for p in parameters if not is_ros_own(p.name)]  # qos_overrides: declared at start
        if self.processor is None or not parameters:  # not configured: configure reads and checks them
            return SetParametersResult(successful=True)
        try:
            config = live_update(self.config, {p.name: p.value for p in parameters},
                                 self._fixed_parameters_when)
        except ParameterError as err:
            self.get_logger().warning(f"parameter change refused: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        if "mask_image" in {p.name for p in parameters}:   # a new path, or the same path read again
            problem = self.processor.mask_problem(config)
            if problem:
                reason = f"parameter 'mask_image': {problem}"
                self.get_logger().warning(f"parameter change refused: {reason}")
                return SetParametersResult(successful=False, reason=reason)
        period_changed = config.status_period_s != self.config.status_period_s
        with self._warn_lock:
            # The worker compares with what the processor runs, so a later set before the next pair
            # (rclpy sets the parameters of one request one at a time) cannot hide an sgbm change.
            self._pending = config
            self.config = config
        if period_changed and self._pub_depth is not None:
            self.start_status()
        changed = ", ".join(f"{p.name}={p.value!r}" for p in parameters)
        self.get_logger().info(f"parameters set: {changed} (applied from the next pair on)")
        return SetParametersResult(successful=True)

    def _apply_pending(self) -> None:
        """Worker thread, between two pairs: hand the newest accepted parameters to the processor."""
        with self._warn_lock:
            pending, self._pending = self._pending, None
        if pending is None:
            return
        backend = None
        running = self.processor.backend
        if isinstance(running, SgbmMatcher) and running.config != pending.backend.sgbm:
            backend = SgbmMatcher(pending.backend.sgbm)
        self.processor.reconfigure(pending, backend)

    @property
    def input_reliability(self) -> dict[str, str]:
        """{resolved input topic: "reliable" / "best_effort"} of the subscriptions now."""
        return {entry.topic: entry.reliability for entry in self._inputs.values()}

    def _subscribe(self, entry: _Input) -> None:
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
        events = {"incompatible_qos": lambda event, r=role: self._on_incompatible_qos(r, event)}
        if entry.role in SIDES:
            events["message_lost"] = lambda event, r=role: self._on_message_lost(r, event)
        generation = entry.generation + 1
        try:
            try:
                subscription = self._create_input_subscription(entry, generation, profile, kinds, events)
            except UnsupportedEventTypeError:  # an RMW without message-lost events: stamps decide alone
                events.pop("message_lost")
                subscription = self._create_input_subscription(entry, generation, profile, kinds, events)
        except (RuntimeError, InvalidQosOverridesError) as err:  # rclpy's errors for a bad qos_override
            raise ParameterError(f"qos_overrides.{entry.topic}.subscription: {err}") from err
        if entry.subscription is not None:
            self._retire(entry)   # a handover still under way: its old one goes now
            entry.retiring, entry.retire_by = entry.subscription, time.monotonic() + _HANDOVER_MAX_S
            entry.handover.start()
        entry.subscription, entry.generation = subscription, generation
        entry.reliability = qos.policy_name(subscription.qos_profile.reliability)

    def _create_input_subscription(self, entry: _Input, generation: int, profile: QoSProfile,
                                   kinds: list[Any], events: dict[str, Any]) -> Any:
        return self.create_subscription(
            entry.msg_type, entry.topic, lambda msg: self._take_input(entry, generation, msg), profile,
            qos_overriding_options=QoSOverridingOptions(kinds),
            event_callbacks=SubscriptionEventCallbacks(**events))

    def _take_input(self, entry: _Input, generation: int, msg: Any) -> None:
        """A message from one of `entry`'s subscriptions: to its callback unless the other one of a
        handover delivered it already; the first such duplicate from the new one ends the overlap."""
        take, retire_old = entry.handover.offer(stamp_to_ns(msg.header.stamp), generation == entry.generation)
        if retire_old:
            self._retire(entry)
        if take:
            entry.callback(msg)
        else:
            self.duplicates_dropped += 1

    def _retire(self, entry: _Input) -> None:
        """Destroy the old subscription of a handover, if any."""
        if entry.retiring is not None:
            self.destroy_subscription(entry.retiring)
            entry.retiring = None
            entry.handover.old_gone()

    # executor thread: QoS and transport diagnosis ---------------------------------------------
    def _poll_publishers(self) -> None:
        offers = {}
        for entry in list(self._inputs.values()):
            if entry.retiring is not None and time.monotonic() >= entry.retire_by:
                self._retire(entry)   # no overlap seen (the publishers went quiet): nothing to lose
            infos = self.get_publishers_info_by_topic(entry.topic)
            offered = [qos.policy_name(info.qos_profile.reliability) for info in infos]
            offers[entry.role] = qos.offered_reliability(offered)
            change = entry.auto.update(offered) if entry.auto is not None else None
            if change is not None:
                entry.reliability = change.new
                self._subscribe(entry)
                self.qos_changes.append(change)
                self.get_logger().info(change.describe())
        image_offers = {offers.get(side) for side in SIDES} - {None}
        self._publishers_offer = (None if not image_offers else
                                  qos.RELIABLE if image_offers == {qos.RELIABLE} else qos.BEST_EFFORT)

    def _diagnose(self) -> None:
        cfg = self.config
        reliabilities = {self._inputs[side].reliability for side in SIDES if side in self._inputs}
        context = InputContext(
            subscription_reliability=qos.RELIABLE if reliabilities == {qos.RELIABLE} else qos.BEST_EFFORT,
            publishers_offer=self._publishers_offer, image_bytes=self._image_bytes,
            approximate_sync=cfg.approximate_sync, sync_slop_s=cfg.sync_slop)
        topics = f"{self.processor.topics['left']} + {self.processor.topics['right']}"
        for diagnosis in self._monitor.diagnose(context):
            if diagnosis.kind == "one_camera":
                self.diagnoses.append(diagnosis)
                self._warn(InputError(self.processor.topics[diagnosis.side], diagnosis.message, "one_camera"),
                           unhealthy=True)
                continue
            if diagnosis.kind == "stamps":
                if self._stamps_warned:
                    continue
                self._stamps_warned = True
            self.diagnoses.append(diagnosis)
            self._warn(InputError(topics, diagnosis.message, diagnosis.kind), unhealthy=False)

    def _on_message_lost(self, side: str, event: Any) -> None:
        self._monitor.lost(side, event.total_count_change)

    def _on_incompatible_qos(self, role: str, event: Any) -> None:
        entry = self._inputs.get(role)
        if entry is None or entry.auto is not None:
            return  # auto re-decides at the next graph poll
        policy = str(qos_policy_name_from_kind(event.last_policy_kind)).lower()
        self._warn(InputError(entry.topic, f"a publisher offers an incompatible QoS ({policy}); no messages "
                              f"from it reach the {entry.reliability} subscription (image_qos_reliability "
                              "auto follows the publishers)", "qos"), unhealthy=False)

    # executor thread -----------------------------------------------------------------------
    def _selection(self) -> OutputSelection:
        if self._pub_points is None:  # outputs closed
            return OutputSelection(False, False, False)
        return OutputSelection(
            depth=self._pub_depth.get_subscription_count() > 0
            or self._pub_depth_info.get_subscription_count() > 0,
            disparity=self._pub_disparity.get_subscription_count() > 0,
            points=self._pub_points.get_subscription_count() > 0,
            confidence=self._pub_confidence.get_subscription_count() > 0,
            uncertainty=self._pub_uncertainty.get_subscription_count() > 0,
            color=self._pub_color.get_subscription_count() > 0)

    def _on_info(self, side: str, msg: CameraInfo) -> None:
        try:
            self.processor.add_info(side, msg)
        except InputError as err:
            self._warn(err)

    def _on_image(self, side: str, msg: Image | CompressedImage) -> None:
        receive = time.monotonic_ns()
        with self._stats.lock:
            self._stats.images[side] += 1
        self._monitor.image(side, stamp_to_ns(msg.header.stamp))
        self._image_bytes = len(msg.data)
        if side == "left":
            self._hardware_id = msg.header.frame_id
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
        with self._warn_lock:
            problems, self._period = self._period, _PeriodProblems()
        dropped_total = self._mailbox.dropped
        dropped, self._dropped_reported = max(dropped_total - self._dropped_reported, 0), dropped_total
        selection = self._selection()
        figures = StatusFigures(
            period_s=seconds, left_images_per_s=images["left"] / seconds,
            right_images_per_s=images["right"] / seconds, pairs_per_s=pairs / seconds,
            outputs_per_s=outputs / seconds, pairs=pairs, outputs=outputs, dropped_newer=dropped,
            dropped_newer_total=dropped_total, dropped_unpaired_total=self.processor.dropped_unpaired,
            median_latency_s=statistics.median(latencies) if latencies else None,
            backend=self.processor.backend.name, idle=not selection.any, stalled_s=self._stall_s(),
            input_publishers=sum(self.count_publishers(self._inputs[side].topic)
                                 for side in SIDES if side in self._inputs),
            input_warnings=problems.input, backend_failures=problems.backend, last_problem=problems.last)
        latency = "n/a" if figures.median_latency_s is None else f"{1e3 * figures.median_latency_s:.0f} ms"
        idle = " (idle: no subscribers)" if figures.idle else ""
        if figures.stalled_s is not None:
            idle += f" (stalled: no answer for {figures.stalled_s:.0f} s)"
        self.get_logger().info(
            f"status: input {figures.left_images_per_s:.1f}/{figures.right_images_per_s:.1f} img/s (L/R), "
            f"{figures.pairs_per_s:.1f} pairs/s; output {figures.outputs_per_s:.1f}/s; "
            f"dropped {dropped_total} "
            f"pairs (newer arrived) + {figures.dropped_unpaired_total} unpaired images; median latency "
            f"{latency}; backend {figures.backend}{idle}")
        if self._pub_diagnostics is not None:
            array = build_diagnostics(figures, self.get_name(), self.get_namespace(), self._hardware_id,
                                      self.get_clock().now().to_msg())
            health = self.processor.calibration_health
            if health is not None:
                array.status.append(calibration_status(health, self.get_name(), self.get_namespace(),
                                                       self._hardware_id))
            self._pub_diagnostics.publish(array)

    # both threads --------------------------------------------------------------------------
    def _warn(self, err: InputError, unhealthy: bool = True) -> None:
        """Log `err` throttled per (topic, kind); `unhealthy` arms the "input is good again" line."""
        key = (err.topic, err.kind)
        now = time.monotonic()
        with self._warn_lock:
            self.warnings.append(str(err))
            self.warning_counts[err.kind] += 1
            self._period.add(err)
            self._unhealthy = self._unhealthy or unhealthy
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
    def _work(self, mailbox: LatestMailbox | None = None) -> None:
        """The worker thread's loop over `mailbox` (the node's current one by default) until it closes."""
        mailbox = mailbox if mailbox is not None else self._mailbox
        me = threading.get_ident()
        while True:
            pair = mailbox.get()
            if pair is None:
                return
            try:
                self._apply_pending()
                selection = self._selection()
                if not selection.any:
                    continue
                start = self._computing[me] = time.monotonic()
                try:
                    out = self.processor.process(pair, selection, self._info_wait_s)
                finally:
                    self._computing.pop(me, None)
                if not mailbox.closed:   # a pair deactivate gave up on says nothing about the next ones
                    self._deadline.record(time.monotonic() - start)
            except InputError as err:
                self._warn(err)
                continue
            except MaskSizeError as err:
                self._mask_size_error(err)
                continue
            except Exception as err:  # the worker must outlive any backend failure (e.g. out of memory)
                if self._shutting_down(mailbox):  # destroy_node / SIGINT invalidated the publishers
                    return
                problem = f"backend failed: {type(err).__name__}: {err}"
                self._warn(InputError(self.processor.backend.name, problem, "backend"))
                continue
            if mailbox.closed:   # deactivated meanwhile: a late result is dropped
                return
            try:
                self._publish(out)
            except Exception as err:  # a shutdown (SIGINT) can invalidate the context mid-publish
                if self._shutting_down(mailbox):
                    return
                self._warn(InputError("publish", f"{type(err).__name__}: {err}", "publish"))
                continue
            latency_s = (time.monotonic_ns() - out.receive_time_ns) / _NS_PER_S
            with self._stats.lock:
                self._stats.outputs += 1
                self._stats.latencies_s.append(latency_s)
            self.published += 1
            self._log_recovery()

    def _mask_size_error(self, err: MaskSizeError) -> None:
        """A robot mask of the wrong size: one error line per problem; the pair is not published (the
        robot's body would be in it) until mask_image is set to a fitting mask."""
        with self._warn_lock:
            self._period.add(InputError("mask_image", str(err), "mask"))
            said = str(err) in self._mask_errors_said
            self._mask_errors_said.add(str(err))
        if not said:
            self.get_logger().error(f"{err}; nothing is published until mask_image fits "
                                    "(ros2 param set ... mask_image PATH)")

    def _shutting_down(self, mailbox: LatestMailbox | None = None) -> bool:
        return (mailbox if mailbox is not None else self._mailbox).closed or not self.context.ok()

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
        if out.confidence is not None:
            self._pub_confidence.publish(out.confidence)
        if out.uncertainty is not None:
            self._pub_uncertainty.publish(out.uncertainty)
        if out.color is not None:
            self._pub_color.publish(out.color)

    def totals_line(self) -> str | None:
        """One line with the totals since start (the node logs it when it stops); None unconfigured."""
        if self.processor is None:
            return None
        return (f"totals: {self.pairs_total} pairs received, {self.published} published, "
                f"{self._mailbox.dropped} dropped (newer arrived), "
                f"{self.processor.dropped_unpaired} unpaired images")

    def destroy_node(self) -> None:
        self._closing = True
        if self.processor is not None:
            self.stop_worker()
            close_backend(self.processor.backend)
        super().destroy_node()


def ignore_stop_signals() -> None:
    """Ignore further SIGINT / SIGTERM: shutdown has begun and must finish quietly.

    Ctrl-C under `ros2 launch` reaches the node twice (the terminal's process group and launch
    itself), and launch escalates to SIGTERM; a second signal must not interrupt the clean-up
    with a KeyboardInterrupt traceback or kill the process with a non-zero status.
    """
    for stop in (signal.SIGINT, signal.SIGTERM):
        signal.signal(stop, signal.SIG_IGN)


def main(args: list[str] | None = None) -> int:
    """Entry point of `ros2 run ccnext_ros depth_node` / `ccnext-depth-node`; returns the exit code."""
    return run_node(DepthNode, args)


def run_node(node_class: type[DepthNode], args: list[str] | None = None) -> int:
    """Spin one `node_class()` until SIGINT / SIGTERM; 0 then, 1 with one `error:` line at start."""
    try:
        return _run(node_class, args)
    except KeyboardInterrupt:  # a second Ctrl-C before the clean-up could ignore it
        return 0


def _run(node_class: type[DepthNode], args: list[str] | None) -> int:
    try:   # before rcl reads them: it blocks on a FIFO and ignores what it cannot parse
        params_files = check_params_files(sys.argv if args is None else args)
    except ParameterError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    try:
        rclpy.init(args=args)
    except _rclpy.RCLError as err:  # e.g. an unreadable --params-file
        print(f"error: cannot start ROS: {printable(str(err).splitlines()[0], 500)}", file=sys.stderr)
        return 1
    except _rclpy.UnknownROSArgsError as err:  # e.g. --params-file=PATH: rcl takes the path as the next word
        print(f"error: unknown ROS arguments after --ros-args: {printable(err)} (ROS takes "
              "--params-file PATH, -p NAME:=VALUE, -r FROM:=TO)", file=sys.stderr)
        return 1
    # The executor exists before the node: a SIGTERM that ends the context right after the node
    # is built would otherwise break rclpy.spin's lazy executor construction (a traceback on exit).
    try:
        executor = SingleThreadedExecutor()
    except (TypeError, _rclpy.RCLError):
        if not rclpy.ok():  # a stop signal right after init: nothing started, nothing to clean
            return 0
        raise
    node = None
    try:
        node = node_class()
        for line in unused_params_files(params_files, node.get_fully_qualified_name()):
            node.get_logger().warning(line)
        executor.add_node(node)
        executor.spin()
    except (ParameterError, CCNeXtError) as err:
        if not rclpy.ok():  # SIGINT / SIGTERM during start-up ended the context: a stop, not an error
            return 0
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
        ignore_stop_signals()
        if node is not None:
            totals, logger = node.totals_line(), node.get_logger()
            node.destroy_node()
            # After destroy_node the logger no longer feeds /rosout, whose publisher a SIGINT has
            # already invalidated (rcl would print "Failed to publish log message to rosout").
            if totals:
                logger.info(totals)
        executor.shutdown()
        rclpy.try_shutdown()
        ignore_stop_signals()   # try_shutdown restores the handlers rclpy replaced
    return 0


if __name__ == "__main__":
    sys.exit(main())
