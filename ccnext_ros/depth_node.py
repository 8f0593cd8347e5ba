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

Several cameras (parameter `rigs`, docs/DEPTH_NODE.md "Several cameras"): one rig per name (rig.py),
each with its own topics under `<rig>/`, worker thread, warnings and /diagnostics entry, around one
backend: ccnext passes of rigs ready together go through one batched forward of at most `max_batch`
pairs, taken in the order they came (ccnext_core.runtime.batching), sgbm pairs run one at a time in
the order they came (FairTurn).

Run: `ros2 run ccnext_ros depth_node --ros-args --params-file config/kitti.yaml`.
"""

from __future__ import annotations

if __name__ == "__main__":   # python -m: a Ctrl-C during the imports below ends quietly
    from ccnext_ros.interrupt import quiet_until_started

    quiet_until_started()

import collections
import signal
import sys
import threading
import time
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from ccnext_core.cli import printable
from ccnext_core.errors import CCNeXtError
from ccnext_core.runtime.backend import close_backend, make_backend
from ccnext_core.runtime.batching import BatchingBackend
from ccnext_core.runtime.isolated import BackendStalledError, ChildProcessBackend, ComputeDeadline
from ccnext_core.runtime.memory import release_freed_memory
from ccnext_core.runtime.threadbound import ThreadBoundBackend
from ccnext_core.stereo.sgbm import SgbmMatcher
from ccnext_ros.interrupt import started

from . import qos
from .diagnostics import build_diagnostics, calibration_status
from .params import (
    RIGS,
    DepthNodeConfig,
    ParameterError,
    check_params_files,
    declare_parameters,
    declare_rig_parameters,
    declared_rigs,
    is_ros_own,
    live_update,
    rig_config,
    split_rig_values,
    unused_params_files,
)
from .processor import DepthOutputs, DepthProcessor, InputError, MaskSizeError, OutputSelection
from .qos import ReliabilityChange
from .rig import LatestMailbox, PeriodProblems, Rig
from .transport_diagnosis import Diagnosis

_NS_PER_S = 1e9
_WORKER_JOIN_S = 10.0    # deactivate (and activate after it) waits this long for the pair in progress
_CANCEL_JOIN_S = 2.0     # then a backend that can be cancelled (a child process) is killed: this long
_SHUTDOWN_JOIN_S = 1.0   # at shutdown (SIGINT) the pair in progress gets this long before the cancel
_WATCH_PERIOD_S = 1.0    # how often the stall watch looks at the pair in progress
_GRAPH_POLL_S = 1.0      # how often auto reliability looks at the input topics' publishers
_DIAGNOSIS_PERIOD_S = 2.0


class FairTurn:
    """A lock taken in the order it was asked for (threading.Lock is not fair): rigs whose backend
    runs one pair at a time (sgbm) take turns, so none waits for more than one pair of each other."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._next_ticket = 0
        self._serving = 0

    def __enter__(self) -> FairTurn:
        with self._condition:
            ticket, self._next_ticket = self._next_ticket, self._next_ticket + 1
            self._condition.wait_for(lambda: self._serving == ticket)
        return self

    def __exit__(self, *exc: Any) -> None:
        with self._condition:
            self._serving += 1
            self._condition.notify_all()


def _rig_attribute(name: str, doc: str) -> property:
    """A node attribute that is the first rig's (the single-rig node's names from before rigs)."""
    def get(self: DepthNode) -> Any:
        return getattr(self._rigs[0], name) if self._rigs else None

    def put(self: DepthNode, value: Any) -> None:
        setattr(self._rigs[0], name, value)

    return property(get, put, doc=doc)


def _rig_publisher(name: str) -> property:
    def get(self: DepthNode) -> Any:
        return self._rigs[0].publishers[name] if self._rigs else None

    return property(get, doc=f"the first rig's {name} publisher")


class DepthNode(Node):
    """The depth node. `backend` replaces the configured one (tests); kwargs go to rclpy Node.

    Raises ParameterError for bad parameters and CCNeXtError when the backend cannot be built.
    Its life in four steps, which DepthLifecycleNode calls from its transitions and this node
    runs at construction: `configure_pipeline` (parameters, backend), `activate_pipeline`
    (publishers, subscriptions, worker, status), `deactivate_pipeline`, `release_pipeline`.
    Live parameters (params.LIVE_PARAMETERS) are validated when set and reach the processor
    between two pairs.
    Rigs (rig.py): one per name of parameter `rigs`, or the single rig "" on the plain topics; each
    has its inputs, processor, publishers, worker thread and status entry; the backend is shared
    (ccnext: concurrent passes batched, runtime/batching.py; sgbm: one pair at a time, FairTurn).
    Test hooks: `warnings` (every input problem, logged or throttled), `warning_counts` (per
    kind), `pairs_total` (complete pairs received), `published` (pairs published),
    `diagnoses` (transport / stamp diagnoses made), `qos_changes` (auto reliability changes),
    `duplicates_dropped` (messages both subscriptions of a handover delivered, taken once);
    `rigs` ({name: Rig}); `processor`, `_inputs`, `_mailbox`, ... are the first rig's.
    """

    # True: the node configures and activates itself at construction; DepthLifecycleNode waits for
    # its lifecycle transitions instead.
    _starts_active = True
    # backend_process auto: ccnext in the node's process (no copy per pair); the lifecycle node
    # runs it in a child so that cleanup gives its memory back.
    _backend_in_child_by_default = False
    # When the parameters that are not live can be set (the refusal says it).
    _fixed_parameters_when = "at start (read-only)"

    processor = _rig_attribute("processor", "the first rig's DepthProcessor (None unconfigured)")
    input_topics = _rig_attribute("input_topics", "the first rig's resolved input topics per side")
    _inputs = _rig_attribute("inputs", "the first rig's input subscriptions by role")
    _mailbox = _rig_attribute("mailbox", "the first rig's one-slot mailbox")
    _worker = _rig_attribute("worker", "the first rig's worker thread")
    _info_wait_s = _rig_attribute("info_wait_s", "the first rig's camera_info wait, s")
    _pub_depth = _rig_publisher("depth")
    _pub_points = _rig_publisher("points")

    def __init__(self, node_name: str = "depth_node", backend: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._given_backend = backend
        self._rigs: list[Rig] = []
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

    @property
    def rigs(self) -> dict[str, Rig]:
        """{rig name: Rig}; the single-rig node's one rig is named ""."""
        return {rig.name: rig for rig in self._rigs}

    def configure_pipeline(self) -> None:
        """Parameters and backend (weights loaded), the rigs with their processors and counters;
        nothing opened.

        Raises ParameterError for bad parameters and CCNeXtError when the backend cannot be built.
        """
        writable = not self._starts_active
        self.config: DepthNodeConfig = declare_parameters(self, writable)
        cfg = self.config
        names = declared_rigs(self, writable)
        overrides = declare_rig_parameters(self, names, writable)
        rigs = [Rig(self, name, rig_config(cfg.values, overrides[name], name) if overrides.get(name) else cfg,
                    overrides.get(name)) for name in names or ("",)]
        problems = qos.override_problems(self._given_overrides(),
                                         [topic for rig in rigs for topic in rig.topics.values()])
        if problems:
            raise ParameterError("; ".join(problems))
        backend = self._given_backend if self._given_backend is not None else self._build_backend(cfg)
        self._serial_turn: FairTurn | None = None
        try:
            shared = backend
            if len(rigs) > 1 and not isinstance(backend, SgbmMatcher):
                # one forward for the rigs ready together, at most max_batch pairs (fair turns)
                shared = BatchingBackend(backend, cfg.max_batch)
            elif len(rigs) > 1:
                self._serial_turn = FairTurn()
            for rig in rigs:
                rig_backend = shared
                if isinstance(backend, SgbmMatcher) and rig.config.backend.sgbm != cfg.backend.sgbm:
                    rig_backend = SgbmMatcher(rig.config.backend.sgbm)   # a rig's own search settings
                rig.processor = DepthProcessor(rig.config, rig_backend, rig.topics,
                                               notify=lambda text: self.get_logger().warning(text))
        except BaseException:
            close_backend(backend)   # a backend process must not outlive a failed configure
            raise
        self._rigs = rigs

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
        # Workers that deactivate could not stop (an in-process backend inside a pair): activate waits.
        self._old_workers: list[threading.Thread] = []
        self._computing: dict[int, float] = {}   # worker thread id -> monotonic start of its pair
        self._deadline = ComputeDeadline()      # of the pairs measured here (in-process backends)
        self._input_timers: list[Any] = []
        self._mask_errors_said: set[str] = set()
        if self._parameters_callback is None:
            self._parameters_callback = self.add_on_set_parameters_callback(self._on_set_parameters)

    def activate_pipeline(self) -> None:
        """Publishers, subscriptions, the workers, the status line and /diagnostics: the node works.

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
        if cfg.backend.name == "ccnext":   # built and run in one thread: one OpenMP team (threadbound.py)
            return ThreadBoundBackend(lambda: make_backend(cfg.backend))
        return make_backend(cfg.backend)

    def _close_backends(self) -> None:
        """Close every backend the rigs hold, each once (they share one)."""
        backends = {id(rig.processor.backend): rig.processor.backend for rig in self._rigs
                    if rig.processor is not None}
        for backend in backends.values():
            close_backend(backend)

    def release_pipeline(self) -> None:
        """Drop the rigs with their processors and the backend (its process ended); the freed memory
        goes back."""
        self._close_backends()
        # A pair left in a rig's mailbox holds images; a worker still stuck in the old backend
        # publishes nothing (its mailbox is closed); the next configure builds a new backend that
        # does not wait for it.
        self._rigs = []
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
        if len(self._rigs) > 1:
            backend_line += f"; rigs {', '.join(rig.name for rig in self._rigs)}"
            if isinstance(self.processor.backend, BatchingBackend):
                backend_line += f" (max_batch {cfg.max_batch or 'no cap'})"
        inputs = ", ".join(f"{i.topic} ({i.reliability}{' auto' if i.auto else ''})"
                           for rig in self._rigs for i in rig.inputs.values())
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
        """Create every rig's output publishers (reliable, keep last 1)."""
        for rig in self._rigs:
            rig.open_outputs()

    def close_outputs(self) -> None:
        for rig in self._rigs:
            rig.close_outputs()

    def open_inputs(self) -> None:
        """Subscribe every rig's images and camera_infos with their QoS; poll the graph for auto
        reliability."""
        for rig in self._rigs:
            rig.open_inputs()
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
        for rig in self._rigs:
            rig.close_inputs()

    def start_worker(self) -> None:
        """Start each rig's inference thread with a fresh one-slot mailbox, and the stall watch.

        A previous worker still alive keeps its own (closed) mailbox and ends after its pair: it is
        never reused, since it leaves at the closed mailbox it holds.
        """
        for rig in self._rigs:
            if rig.worker is not None and rig.worker.is_alive():
                if not rig.mailbox.closed:
                    continue   # running already
                self._old_workers.append(rig.worker)
            mailbox = rig.mailbox = LatestMailbox()
            rig.dropped_reported = 0
            name = "depth_node_worker" + (f"_{rig.name}" if rig.name else "")
            rig.worker = threading.Thread(target=self._work, args=(mailbox, rig), name=name, daemon=True)
            rig.worker.start()
        if self._watch_timer is None:
            self._watch_timer = self._housekeeping_timer(_WATCH_PERIOD_S, self._watch_backend)

    def stop_worker(self) -> None:
        """Close the mailboxes and let the workers finish their pairs: _WORKER_JOIN_S (at shutdown
        _SHUTDOWN_JOIN_S), then a backend that can be cancelled (a child process) is killed; a worker
        still inside a pair after that (an in-process backend) is left to finish it, its result
        dropped, and activate_pipeline waits for it."""
        if self._watch_timer is not None:
            self.destroy_timer(self._watch_timer)
            self._watch_timer = None
        for rig in self._rigs:
            rig.mailbox.close()
        workers = [rig.worker for rig in self._rigs if rig.worker is not None and rig.worker.is_alive()]
        if not workers:
            return
        waited = _SHUTDOWN_JOIN_S if self._closing else _WORKER_JOIN_S
        end = time.monotonic() + waited
        for worker in workers:
            worker.join(max(end - time.monotonic(), 0.0))
        backend = self.processor.backend if self.processor is not None else None
        cancel = getattr(backend, "cancel", None)
        if any(worker.is_alive() for worker in workers) and cancel is not None:
            if not self._closing:
                self.get_logger().warning(
                    f"backend {backend.name}: the pair in progress did not finish within {waited:g} s; "
                    "its process is killed (a new one starts with the next pair)")
            cancel()
            end = time.monotonic() + _CANCEL_JOIN_S
            for worker in workers:
                worker.join(max(end - time.monotonic(), 0.0))
        stuck = [worker for worker in workers if worker.is_alive()]
        if stuck:
            self._old_workers.extend(stuck)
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
        """Accept live parameters that validate (applied from the next pair on); refuse the rest.

        A node-wide name reaches every rig that does not override it; `<rig>.<name>` that rig only."""
        parameters = [p for p in parameters if not is_ros_own(p.name)]  # qos_overrides: declared at start
        if self.processor is None or not parameters:  # not configured: configure reads and checks them
            return SetParametersResult(successful=True)
        changes = {p.name: p.value for p in parameters}
        try:
            if RIGS in changes:
                raise ParameterError(f"parameter {RIGS} can only be set {self._fixed_parameters_when}")
            plain, per_rig = split_rig_values(changes, self.rigs)
            config = live_update(self.config, plain, self._fixed_parameters_when) if plain else self.config
            updates = {}
            for rig in self._rigs:
                own = {name: value for name, value in plain.items() if name not in rig.overrides}
                own.update(per_rig.get(rig.name, {}))
                if not own:
                    continue
                if rig.config is self.config and not per_rig.get(rig.name):
                    updates[rig.name] = config   # no overrides: the rig runs the node-wide config
                else:
                    updates[rig.name] = _for_rig(rig, lambda r=rig, o=own: live_update(
                        r.config, o, self._fixed_parameters_when))
        except ParameterError as err:
            self.get_logger().warning(f"parameter change refused: {err}")
            return SetParametersResult(successful=False, reason=str(err))
        for rig in self._rigs:
            if rig.name not in updates:
                continue
            own = set(plain) - set(rig.overrides) | set(per_rig.get(rig.name, {}))
            if "mask_image" in own:   # a new path, or the same path read again
                problem = rig.processor.mask_problem(updates[rig.name])
                if problem:
                    per = "mask_image" in per_rig.get(rig.name, {})
                    name = f"{rig.name}.mask_image" if per else "mask_image"
                    reason = f"parameter '{name}': {problem}"
                    self.get_logger().warning(f"parameter change refused: {reason}")
                    return SetParametersResult(successful=False, reason=reason)
        period_changed = config.status_period_s != self.config.status_period_s
        with self._warn_lock:
            # The worker compares with what the processor runs, so a later set before the next pair
            # (rclpy sets the parameters of one request one at a time) cannot hide an sgbm change.
            for rig in self._rigs:
                if rig.name in updates:
                    rig.pending = rig.config = updates[rig.name]
                    rig.overrides.update(per_rig.get(rig.name, {}))
            self.config = config
        if period_changed and self._pub_depth is not None:
            self.start_status()
        changed = ", ".join(f"{p.name}={p.value!r}" for p in parameters)
        self.get_logger().info(f"parameters set: {changed} (applied from the next pair on)")
        return SetParametersResult(successful=True)

    def _apply_pending(self, rig: Rig | None = None) -> None:
        """Worker thread, between two pairs: hand the newest accepted parameters to the processor."""
        rig = rig if rig is not None else self._rigs[0]
        with self._warn_lock:
            pending, rig.pending = rig.pending, None
        if pending is None:
            return
        backend = None
        running = rig.processor.backend
        if isinstance(running, SgbmMatcher) and running.config != pending.backend.sgbm:
            backend = SgbmMatcher(pending.backend.sgbm)
        rig.processor.reconfigure(pending, backend)

    @property
    def input_reliability(self) -> dict[str, str]:
        """{resolved input topic: "reliable" / "best_effort"} of the subscriptions now."""
        return {entry.topic: entry.reliability for rig in self._rigs for entry in rig.inputs.values()}

    # executor thread: QoS and transport diagnosis ---------------------------------------------
    def _poll_publishers(self) -> None:
        for rig in self._rigs:
            rig.poll_publishers()

    def _diagnose(self) -> None:
        for rig in self._rigs:
            rig.diagnose()

    # executor thread -----------------------------------------------------------------------
    def _selection(self) -> OutputSelection:
        """The first rig's outputs with subscribers."""
        return self._rigs[0].selection()

    def _on_info(self, side: str, msg: CameraInfo) -> None:
        self._rigs[0].on_info(side, msg)

    def _on_image(self, side: str, msg: Image | CompressedImage) -> None:
        self._rigs[0].on_image(side, msg)

    def _log_status(self) -> None:
        """Each rig's status line and /diagnostics entry (+ its calibration health), in one array."""
        array = None
        for rig in self._rigs:
            with self._warn_lock:
                problems, rig.period = rig.period, PeriodProblems()
            figures = rig.figures(problems, self._stall_s())
            median = figures.median_latency_s
            latency = "n/a" if median is None else f"{1e3 * median:.0f} ms"
            if median is not None and figures.median_compute_s is not None:
                latency += (f" (queued {1e3 * figures.median_queued_s:.0f} ms, "
                            f"backend {1e3 * figures.median_compute_s:.0f} ms)")
            idle = " (idle: no subscribers)" if figures.idle else ""
            if figures.stalled_s is not None:
                idle += f" (stalled: no answer for {figures.stalled_s:.0f} s)"
            named = f"{rig.describe()}: " if rig.name else ""
            self.get_logger().info(
                f"{named}status: input {figures.left_images_per_s:.1f}/{figures.right_images_per_s:.1f} "
                f"img/s (L/R), {figures.pairs_per_s:.1f} pairs/s; output {figures.outputs_per_s:.1f}/s; "
                f"dropped {figures.dropped_newer_total} "
                f"pairs (newer arrived) + {figures.dropped_unpaired_total} unpaired images; median latency "
                f"{latency}; backend {figures.backend}{idle}")
            if self._pub_diagnostics is None:
                continue
            rig_array = build_diagnostics(figures, self.get_name(), self.get_namespace(), rig.hardware_id,
                                          self.get_clock().now().to_msg(), rig=rig.name)
            if array is None:
                array = rig_array
            else:
                array.status.extend(rig_array.status)
            health = rig.processor.calibration_health
            if health is not None:
                array.status.append(calibration_status(health, self.get_name(), self.get_namespace(),
                                                       rig.hardware_id, rig.name))
        if self._pub_diagnostics is not None and array is not None:
            self._pub_diagnostics.publish(array)

    # both threads --------------------------------------------------------------------------
    def _warn(self, err: InputError, unhealthy: bool = True, rig: Rig | None = None) -> None:
        """Log `err` throttled per (topic, kind); `unhealthy` arms the "input is good again" line;
        it counts in `rig`'s /diagnostics entry (the first rig's by default)."""
        key = (err.topic, err.kind)
        now = time.monotonic()
        rig = rig if rig is not None else (self._rigs[0] if self._rigs else None)
        with self._warn_lock:
            self.warnings.append(str(err))
            self.warning_counts[err.kind] += 1
            if rig is not None:
                rig.period.add(err)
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

    # worker threads, one per rig ---------------------------------------------------------------
    def _work(self, mailbox: LatestMailbox | None = None, rig: Rig | None = None) -> None:
        """A rig's worker loop (the first rig's by default) over `mailbox` (the rig's current one by
        default) until it closes."""
        rig = rig if rig is not None else self._rigs[0]
        mailbox = mailbox if mailbox is not None else rig.mailbox
        me = threading.get_ident()
        while True:
            pair = mailbox.get()
            if pair is None:
                return
            try:
                self._apply_pending(rig)
                selection = rig.selection()
                if not selection.any:
                    continue
                start = self._computing[me] = time.monotonic()
                try:
                    out = self._process(rig, pair, selection)
                finally:
                    self._computing.pop(me, None)
                if not mailbox.closed:   # a pair deactivate gave up on says nothing about the next ones
                    self._deadline.record(time.monotonic() - start)
            except InputError as err:
                self._warn(err, rig=rig)
                continue
            except MaskSizeError as err:
                self._mask_size_error(err, rig)
                continue
            except Exception as err:  # the worker must outlive any backend failure (e.g. out of memory)
                if self._shutting_down(mailbox):  # destroy_node / SIGINT invalidated the publishers
                    return
                problem = f"backend failed: {type(err).__name__}: {err}"
                self._warn(InputError(rig.processor.backend.name, problem, "backend"), rig=rig)
                continue
            if mailbox.closed:   # deactivated meanwhile: a late result is dropped
                return
            try:
                rig.publish(out)
            except Exception as err:  # a shutdown (SIGINT) can invalidate the context mid-publish
                if self._shutting_down(mailbox):
                    return
                self._warn(InputError("publish", f"{type(err).__name__}: {err}", "publish"), rig=rig)
                continue
            latency_s = (time.monotonic_ns() - out.receive_time_ns) / _NS_PER_S
            with rig.stats.lock:
                rig.stats.outputs += 1
                queued_s = max(start - out.receive_time_ns / _NS_PER_S, 0.0)   # both CLOCK_MONOTONIC
                rig.stats.latencies_s.append((latency_s, queued_s, out.compute_s))
            rig.published += 1
            self.published += 1
            self._log_recovery()

    def _process(self, rig: Rig, pair: Any, selection: OutputSelection) -> DepthOutputs:
        """One pair of `rig`; with several rigs on sgbm, one pair at a time in the order they came."""
        if self._serial_turn is None:
            return rig.processor.process(pair, selection, rig.info_wait_s)
        with self._serial_turn:
            return rig.processor.process(pair, selection, rig.info_wait_s)

    def _mask_size_error(self, err: MaskSizeError, rig: Rig | None = None) -> None:
        """A robot mask of the wrong size: one error line per problem; the pair is not published (the
        robot's body would be in it) until mask_image is set to a fitting mask."""
        rig = rig if rig is not None else self._rigs[0]
        with self._warn_lock:
            rig.period.add(InputError("mask_image", str(err), "mask"))
            said = str(err) in self._mask_errors_said
            self._mask_errors_said.add(str(err))
        if not said:
            where = f"{rig.name}." if "mask_image" in rig.overrides else ""
            self.get_logger().error(f"{err}; nothing is published until mask_image fits "
                                    f"(ros2 param set ... {where}mask_image PATH)")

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
        self._rigs[0].publish(out)

    def totals_line(self) -> str | None:
        """One line with the totals since start (the node logs it when it stops); None unconfigured."""
        if self.processor is None:
            return None
        line = (f"totals: {self.pairs_total} pairs received, {self.published} published, "
                f"{sum(rig.mailbox.dropped for rig in self._rigs)} dropped (newer arrived), "
                f"{sum(rig.processor.dropped_unpaired for rig in self._rigs)} unpaired images")
        if len(self._rigs) > 1:   # the share each rig got (the fairness rule, docs/DEPTH_NODE.md)
            line += "; per rig: " + ", ".join(f"{rig.name} {rig.published} of {rig.pairs_total}"
                                              for rig in self._rigs)
        return line

    def destroy_node(self) -> None:
        self._closing = True
        if self.processor is not None:
            self.stop_worker()
            self._close_backends()
        super().destroy_node()


def _for_rig(rig: Rig, build: Any) -> DepthNodeConfig:
    """`build()` for `rig`, a ParameterError prefixed with the rig's name."""
    try:
        return build()
    except ParameterError as err:
        raise ParameterError(f"rig {rig.name}: {err}") from err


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
    started()   # rclpy.init chains to the handler in force: Python's default from here on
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
