"""`ccnext-bag process`: the depth_node pipeline over a bag, without middleware.

Every bag message is deserialized into its rclpy class and handed to the same `DepthProcessor`
the live node uses (add_info / add_image / process), with the same parameters (a params file
and/or command-line overrides); the outputs are serialized with rclpy and written into a rosbag2
MCAP bag. Pairs are processed one after another as fast as the machine allows, so nothing is
dropped for lack of time (only images without a partner are). A pair whose camera_info comes later
in the file (some converters write it after its image) is held back until that camera_info has been
read (`DepthProcessor.calibration_ready`), so the write order of the file loses no pair.

Several rigs (`--rigs auto|NAME,...`): every selected rig in one pass over the bag, each with its own
processor around one backend and its outputs under its namespace. With ccnext the rigs' ready pairs are
computed together, their network passes in batched forwards of at most `max_batch` pairs (as in the
node); sgbm, and ccnext with max_batch 1, compute them one after another in the bag's order.
"""

from __future__ import annotations

import bisect
import collections
import importlib
import statistics
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rclpy.serialization import deserialize_message, serialize_message

from ccnext_core.bags.io import (
    CAMERA_INFO,
    IMAGE_TYPES,
    BagReader,
    BagWriter,
    StereoTopics,
    detect_stereo_topics,
    stereo_rigs,
)
from ccnext_core.cli import printable
from ccnext_core.errors import BagError
from ccnext_core.runtime.backend import make_backend
from ccnext_core.runtime.batching import BatchingBackend
from ccnext_core.runtime.threadbound import ThreadBoundBackend
from ccnext_core.stereo.sgbm import SgbmMatcher
from ccnext_ros.params import DepthNodeConfig
from ccnext_ros.processor import ALL_OUTPUTS, DepthProcessor, InputError, OutputSelection

from .ranges import SplitError, TimeWindow, WindowGate, check_lead, lead_ns, split_refusal
from .signals import StopRequest

OUTPUT_TYPES = {"depth": "sensor_msgs/msg/Image", "depth/camera_info": "sensor_msgs/msg/CameraInfo",
                "disparity": "stereo_msgs/msg/DisparityImage", "points2": "sensor_msgs/msg/PointCloud2",
                "confidence": "sensor_msgs/msg/Image", "depth/uncertainty": "sensor_msgs/msg/Image",
                "depth/color": "sensor_msgs/msg/Image"}
# OutputSelection flag of each output topic
_SELECTED_BY = {"depth": "depth", "depth/camera_info": "depth", "disparity": "disparity", "points2": "points",
                "confidence": "confidence", "depth/uncertainty": "uncertainty", "depth/color": "color"}
_WARNINGS_SHOWN = 5
_LINE_LIMIT = 1000  # characters of a printed line that holds text from the bag (topic names, types)
_PAIRS_HELD = 100   # decoded pairs waiting for a camera_info written later (KITTI size: ~2.8 MB each)
_BATCH_WAIT = 3     # --rigs with a batching backend: pairs a rig holds before it goes on without the others


def message_class(msgtype: str) -> Any:
    """rclpy message class of ``pkg/msg/Type``."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def output_namespace(topics: StereoTopics) -> str:
    """The deepest namespace shared by the left and right image topics (``/stereo`` for
    ``/stereo/left/image_rect`` + ``/stereo/right/image_rect``); outputs go below it like the
    node's relative topics would with that namespace."""
    left, right = topics.left_image.strip("/").split("/"), topics.right_image.strip("/").split("/")
    common = []
    for a, b in zip(left[:-1], right[:-1], strict=False):
        if a != b:
            break
        common.append(a)
    return "/" + "/".join(common) if common else ""


@dataclass
class ProcessSummary:
    """What one run did. latencies_s: per pair, from reading the completing image to the outputs
    being written; compute_s: backend time per pair."""

    pairs: int = 0
    pairs_formed: int = 0   # pairs the synchroniser formed (written or dropped as unusable)
    images: int = 0
    unpaired: int = 0
    input_errors: int = 0
    wall_s: float = 0.0
    latencies_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    damage: str | None = None                          # what ended the run early, or the skipped pieces
    skipped: list[Any] = field(default_factory=list)   # bagio.Damage of every piece skipped
    interrupted: str | None = None                     # name of the signal that stopped the run
    output_topics: dict[str, str] = field(default_factory=dict)
    rigs: dict[str, ProcessSummary] = field(default_factory=dict)   # --rigs: each rig's own summary
    stamps_ns: dict[str, list[int]] = field(default_factory=lambda: {"left": [], "right": []})
    # pairs waiting for their camera_info, oldest first: (pair, log time, read time of the image)
    held: collections.deque[tuple[Any, int, float]] = field(default_factory=collections.deque, repr=False)

    @property
    def fps(self) -> float:
        return self.pairs / self.wall_s if self.wall_s > 0 else 0.0

    def lines(self) -> list[str]:
        def median(values: list[float]) -> str:
            return f"{1e3 * statistics.median(values):.1f} ms" if values else "n/a"

        return [
            f"pairs processed: {self.pairs} (from {self.images} images)",
            f"dropped: {self.unpaired} unpaired images, {self.input_errors} unusable messages",
            f"throughput: {self.fps:.2f} pairs/s over {self.wall_s:.2f} s",
            f"median latency: {median(self.latencies_s)} per pair (backend {median(self.compute_s)})",
        ]

    def largest_stamp_gap_s(self) -> float | None:
        """Over the left images, the largest distance (s) to the nearest right image stamp: the
        smallest sync slop that would pair every left image; None without images on both sides."""
        lefts, rights = self.stamps_ns["left"], sorted(self.stamps_ns["right"])
        if not lefts or not rights:
            return None
        gap = 0
        for stamp in lefts:
            i = bisect.bisect_left(rights, stamp)
            gap = max(gap, min(abs(stamp - rights[j]) for j in (i - 1, i) if 0 <= j < len(rights)))
        return gap / 1e9


class _Progress:
    """A plain stderr progress bar (redrawn in place on a terminal, a line per 10 % otherwise)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled = max(total, 1), enabled
        self.tty = sys.stderr.isatty()
        self.last_decile = -1

    def update(self, done: int, pairs: int) -> None:
        if not self.enabled:
            return
        fraction = min(done / self.total, 1.0)
        bar = "#" * int(30 * fraction)
        text = f"[{bar:<30}] {100 * fraction:5.1f} % {done}/{self.total} messages, {pairs} pairs"
        if self.tty:
            print("\r" + text, end="", file=sys.stderr, flush=True)
        elif int(10 * fraction) > self.last_decile:
            self.last_decile = int(10 * fraction)
            print(text, file=sys.stderr, flush=True)

    def finish(self) -> None:
        if self.enabled and self.tty:
            print(file=sys.stderr)


class TopicError(BagError):
    """An input topic is missing from the bag or has the wrong message type (a user mistake)."""


class OutputWriteError(BagError):
    """The output bag could not be written (full disk, I/O error); ``os_error`` says why."""

    def __init__(self, text: str, os_error: OSError | None) -> None:
        super().__init__(text)
        self.os_error = os_error


class _Output:
    """The output BagWriter whose write failures are OutputWriteError, so that a full disk is
    never taken for damage of the input bag being read."""

    def __init__(self, writer: BagWriter, on_pair: Callable[[Any, Any], None] | None = None) -> None:
        self._writer = writer
        self.on_pair = on_pair   # called with (pair, DepthOutputs) after each pair is written

    def add_topic(self, topic: str, msgtype: str) -> None:
        self._writer.add_topic(topic, msgtype)

    def write(self, topic: str, log_time_ns: int, data: bytes, msgtype: str | None = None) -> None:
        try:
            self._writer.write(topic, log_time_ns, data, msgtype)
        except BagError as err:
            cause = err.__cause__ if isinstance(err.__cause__, OSError) else None
            raise OutputWriteError(str(err), cause) from err


def check_input_topics(reader: BagReader, topics: StereoTopics) -> None:
    """Raise ``TopicError`` unless both image topics are Image / CompressedImage and both info
    topics CameraInfo (checked before any output is opened)."""
    try:
        reader.require_topics([topics.left_image, topics.right_image, topics.left_info, topics.right_info])
    except BagError as err:
        raise TopicError(str(err)) from err
    wrong = [f"{topic} is {reader.topic_type(topic)}, not {' or '.join(expected)}"
             for topic, expected in ((topics.left_image, IMAGE_TYPES), (topics.right_image, IMAGE_TYPES),
                                     (topics.left_info, (CAMERA_INFO,)), (topics.right_info, (CAMERA_INFO,)))
             if reader.topic_type(topic) not in expected]
    if wrong:
        raise TopicError(f"{reader.path}: {'; '.join(wrong)}; {reader.describe_camera_topics()}")


@dataclass(frozen=True)
class BagRig:
    """One stereo rig of a run: its name, input topics, config and the namespace of its outputs."""

    name: str
    topics: StereoTopics
    config: DepthNodeConfig
    output_ns: str


def rig_name(topics: StereoTopics) -> str:
    """The name of a bag's rig: the last part of its output namespace (`/robot/front` -> `front`)."""
    return output_namespace(topics).rsplit("/", 1)[-1]


def bag_rigs(reader: BagReader, rigs: str | Sequence[str], config: DepthNodeConfig,
             rig_configs: Mapping[str, DepthNodeConfig] | None = None,
             output_ns: str | None = None) -> list[BagRig]:
    """The rigs `rigs` selects in the bag: "auto" every stereo rig `ccnext-bag info` finds (one per
    camera namespace, the best topics of each), else the named ones (a rig's name or its namespace).
    Each takes `rig_configs[name]` when given, else `config`; outputs go under the rig's namespace
    (`output_ns/<name>` when `output_ns` is given). Raises TopicError naming what the bag has."""
    found: dict[str, StereoTopics] = {}
    for topics in stereo_rigs(reader):   # best first: the first of a namespace wins
        if output_namespace(topics) and rig_name(topics) not in found:
            found[rig_name(topics)] = topics
    listed = ", ".join(f"{name} ({output_namespace(t)})" for name, t in found.items()) or "none"
    if rigs == "auto":
        names = list(found)
        if not names:
            raise TopicError(f"{reader.path}: --rigs auto found no stereo rig in a namespace of its own; "
                             f"{reader.describe_camera_topics()}")
    else:
        names = []
        for wanted in rigs:
            name = next((n for n, t in found.items() if wanted in (n, output_namespace(t))), None)
            if name is None:
                raise TopicError(f"{reader.path}: no stereo rig {printable(wanted, 100)!r} (rigs found: "
                                 f"{printable(listed, _LINE_LIMIT)})")
            names.append(name)
    rig_configs = rig_configs or {}

    def namespace(name: str) -> str:
        return f"{output_ns.rstrip('/')}/{name}" if output_ns is not None else output_namespace(found[name])

    return [BagRig(name, found[name], rig_configs.get(name, config), namespace(name))
            for name in dict.fromkeys(names)]


@dataclass
class _RigRun:
    """One rig's state in a run: its processor, its summary (held pairs, output topics) and gate."""

    rig: BagRig
    processor: DepthProcessor
    summary: ProcessSummary
    gate: WindowGate | None = None


def process_bag(bag_path: str | Path, out_path: str | Path, config: DepthNodeConfig,
                topics: StereoTopics | None = None, outputs: OutputSelection = ALL_OUTPUTS,
                include_input: bool = False, output_ns: str | None = None, backend: Any = None,
                progress: bool = True, strict: bool = False, stop: StopRequest | None = None,
                window: TimeWindow | None = None, rigs: str | Sequence[str] | None = None,
                rig_configs: Mapping[str, DepthNodeConfig] | None = None,
                on_pair: Callable[[Any, Any], None] | None = None,
                on_created: Callable[[Path], None] | None = None) -> ProcessSummary:
    """Run the node pipeline over ``bag_path`` and write the outputs to the new bag ``out_path``.

    topics: the stereo topics (default: detected). Output topics are ``<ns>/depth``,
    ``<ns>/depth/camera_info``, ``<ns>/disparity``, ``<ns>/points2`` (and ``<ns>/depth/color`` when
    ``outputs.color``) with ``ns`` =
    ``output_namespace(topics)`` unless given, log time = the completing image's log time.
    include_input copies the input topics into the output bag. Raises ``TopicError`` for a
    missing or mistyped topic (before the output exists), ``BagError`` for an unreadable bag.
    Damaged pieces the reader skips are printed as ``warning:`` lines when found and listed in
    ``summary.skipped`` (and summed up in ``summary.damage``); with ``strict`` the first damage
    ends the run (``summary.damage`` then says why).
    A requested ``stop`` ends the run at the next message (``summary.interrupted``). The output
    bag is closed with what was processed in every case.
    window: only the pairs completed in this log-time range are written, and only the copied input
    messages logged in it (``ranges``: the windows' outputs in order are the whole run's); raises
    ``SplitError`` (before the output exists) for settings that carry state from pair to pair.
    rigs: "auto" or rig names (``bag_rigs``): every selected rig in the same pass over the bag, each
    with its own processor (``rig_configs[name]`` or ``config``) around one backend, its outputs under
    its namespace; ``summary.rigs`` then holds each rig's summary (the totals are their sums).
    on_pair: called with (StereoPair of Frames, DepthOutputs) after each pair's outputs are written, in
    the order they are written (the --preview video). on_created: called with ``out_path`` once this
    run has created it (what a failed run may remove: a folder there before is another's).
    """
    if window is not None:
        refusal = split_refusal(config.values, bool(outputs.points))
        if refusal:
            raise SplitError(refusal)
    summary = ProcessSummary()
    stop = stop or StopRequest()
    with (BagReader(bag_path, strict=True) if strict else BagReader(bag_path)) as reader:
        if rigs is None:
            topics = topics or detect_stereo_topics(reader)
            ns = output_namespace(topics) if output_ns is None else output_ns.rstrip("/")
            chosen = [BagRig("", topics, config, ns)]
        else:
            chosen = bag_rigs(reader, rigs, config, rig_configs, output_ns)
            if backend is None:   # ccnext: built where its batched forwards run (one OpenMP team)
                backend = (ThreadBoundBackend(lambda: make_backend(config.backend))
                           if config.backend.name == "ccnext" else make_backend(config.backend))
        for rig in chosen:
            check_input_topics(reader, rig.topics)
        # ccnext (a backend with compute_batch): the rigs' passes through one batched forward of at most
        # max_batch pairs; max_batch 1 and a range of a split run (its gates decide pair by pair): one
        # after another
        together = (len(chosen) > 1 and callable(getattr(backend, "compute_batch", None)) and window is None
                    and config.max_batch != 1)
        if together:
            backend = BatchingBackend(backend, config.max_batch)
        runs = []
        for rig in chosen:
            run_summary = summary if rigs is None else ProcessSummary()
            run_summary.output_topics = {name: f"{rig.output_ns}/{name}" for name in OUTPUT_TYPES}
            rig_backend = backend
            if isinstance(backend, SgbmMatcher) and rig.config.backend.sgbm != backend.config:
                rig_backend = SgbmMatcher(rig.config.backend.sgbm)   # the rig's own search settings
            processor = DepthProcessor(rig.config, rig_backend, {
                "left": rig.topics.left_image, "right": rig.topics.right_image,
                "left_info": rig.topics.left_info, "right_info": rig.topics.right_info}, notify=_notice)
            runs.append(_RigRun(rig, processor, run_summary))
            if rigs is not None:
                summary.rigs[rig.name] = run_summary
        if rigs is None:
            summary.output_topics = runs[0].summary.output_topics
        side_of = {}
        for run in runs:
            t = run.rig.topics
            side_of.update({t.left_image: (run, "image", "left"), t.right_image: (run, "image", "right"),
                            t.left_info: (run, "info", "left"), t.right_info: (run, "info", "right")})
        gate = None   # the single rig's, or the first rig's (read_from_ns: the earliest of all)
        if window:
            for run in runs:
                if rigs is not None:
                    refusal = split_refusal(run.rig.config.values, bool(outputs.points))
                    if refusal:
                        raise SplitError(f"rig {run.rig.name}: {refusal}")
                run.gate = _window_gate(window, reader, run.rig.topics, run.rig.config if rigs is not None
                                        else config, run.processor, outputs)
            gate = runs[0].gate
            starts = [run.gate.read_from_ns for run in runs]
            read_from = None if None in starts else min(starts)
        input_topics = set(side_of)
        copied = set(t.topic for t in reader.topics) if include_input else set()
        wanted = input_topics | copied
        total = sum(t.count for t in reader.topics if t.topic in wanted)
        bar = _Progress(total, progress)
        start = time.perf_counter()
        with BagWriter(out_path) as bag:
            if on_created is not None:
                on_created(Path(out_path))
            writer = _Output(bag, on_pair)
            for run in runs:
                for name, msgtype in OUTPUT_TYPES.items():
                    if output_selected(name, outputs):
                        writer.add_topic(run.summary.output_topics[name], msgtype)
            done = 0
            try:
                for raw in reader.messages(wanted, None if gate is None else read_from):
                    report_damage(reader, summary.skipped)
                    if stop.requested:
                        summary.interrupted = stop.name
                        break
                    if gate is not None and all(run.gate.finished(raw.log_time_ns, run.summary.held)
                                                for run in runs):
                        break
                    done += 1
                    read_at = time.perf_counter()
                    if raw.topic in copied and (gate is None or gate.window.contains(raw.log_time_ns)):
                        writer.write(raw.topic, raw.log_time_ns, raw.data, raw.msgtype)
                    if raw.topic in side_of:
                        run, kind, side = side_of[raw.topic]
                        _feed(run.processor, (kind, side), raw, read_at, outputs, writer, run.summary,
                              run.gate, release=not together)
                        if together:
                            _release_together(runs, outputs, writer, final=False)
                    bar.update(done, sum(run.summary.pairs for run in runs))
            except OutputWriteError:
                raise   # the output, not the input: no "damage" of the bag to report
            except BagError as err:
                summary.damage = str(err)
            report_damage(reader, summary.skipped)
            if summary.skipped and summary.damage is None:
                summary.damage = reader.damage
            bar.finish()
            if together:
                _release_together(runs, outputs, writer, final=True)
            for run in runs:   # the pairs still held
                _release(run.processor, outputs, writer, run.summary, final=True, gate=run.gate)
        summary.wall_s = time.perf_counter() - start
        for run in runs:
            run.summary.unpaired = run.processor.dropped_unpaired
            run.summary.wall_s = summary.wall_s
        if rigs is not None:
            _add_up(summary, [run.summary for run in runs])
    return summary


def _add_up(total: ProcessSummary, parts: list[ProcessSummary]) -> None:
    """The totals of several rigs' summaries into `total`."""
    for part in parts:
        total.pairs += part.pairs
        total.pairs_formed += part.pairs_formed
        total.images += part.images
        total.unpaired += part.unpaired
        total.input_errors += part.input_errors
        total.latencies_s += part.latencies_s
        total.compute_s += part.compute_s
        for side in ("left", "right"):
            total.stamps_ns[side] += part.stamps_ns[side]


def output_selected(name: str, outputs: OutputSelection) -> bool:
    """Whether the output topic `name` (a key of OUTPUT_TYPES) is written under `outputs`."""
    return bool(getattr(outputs, _SELECTED_BY[name]))


def report_damage(reader: BagReader, reported: list) -> None:
    """Print ``warning: <Damage.describe()>`` for each piece the reader skipped since the last call
    (``reader.damage_found`` grows while ``messages`` iterates) and append it to ``reported``."""
    for damage in reader.damage_found[len(reported):]:
        print(f"warning: {printable(damage.describe(), _LINE_LIMIT)}", file=sys.stderr, flush=True)
        reported.append(damage)


def _window_gate(window: TimeWindow, reader: BagReader, topics: StereoTopics, config: DepthNodeConfig,
                 processor: DepthProcessor, outputs: OutputSelection) -> WindowGate:
    """The gate of one range: lead from the left camera's frame period and the processor's warm-up."""
    frames = next((t.count for t in reader.topics if t.topic == topics.left_image), 0)
    period = (reader.end_ns - reader.start_ns) // max(frames - 1, 1)
    warmup = int(getattr(processor, "warmup_frames", 0))

    def warm(pair: Any) -> None:
        try:
            processor.process(pair, outputs)
        except InputError:
            pass  # counted by the range that owns the pair

    lead = lead_ns(period, warmup, config.queue_size)
    check_lead(window, lead)
    return WindowGate(window, lead, warmup, warm)


def _feed(processor: DepthProcessor, role: tuple[str, str], raw: Any, read_at: float,
          outputs: OutputSelection, writer: _Output, summary: ProcessSummary,
          gate: WindowGate | None = None, release: bool = True) -> None:
    """One input message into its rig's processor; with `release` the held pairs that are ready are
    processed at once (else the caller releases them: `_release_together`)."""
    kind, side = role
    try:
        msg = deserialize_message(raw.data, message_class(raw.msgtype))
    except (RuntimeError, ValueError, TypeError) as err:  # rclpy: RMWError for undecodable CDR
        _warn(summary, f"{raw.topic}: cannot deserialize a {raw.msgtype} message: {err}")
        return
    try:
        if kind == "info":
            processor.add_info(side, msg)
        else:
            owned = gate is None or gate.window.contains(raw.log_time_ns)
            if owned:
                summary.images += 1
                stamp = msg.header.stamp
                summary.stamps_ns[side].append(stamp.sec * 1_000_000_000 + stamp.nanosec)
            pair = processor.add_image(side, msg, raw.log_time_ns)
            if pair is not None and (gate is None or gate.keep(raw.log_time_ns)):
                summary.pairs_formed += owned
                summary.held.append((pair, raw.log_time_ns, read_at))
    except InputError as err:
        if gate is None or gate.window.contains(raw.log_time_ns):
            _warn(summary, str(err))
    if release:
        _release(processor, outputs, writer, summary, final=False, gate=gate)


def _compute_into(results: dict[int, Any], i: int, run: _RigRun, pair: Any, outputs: OutputSelection,
                  leave: Any) -> None:
    """results[i] = the outputs of `pair`, or the exception it raised (raised again by the caller);
    `leave()` when done (the batching round goes on without this thread)."""
    try:
        results[i] = run.processor.process(pair, outputs)
    except Exception as err:  # InputError is warned, the rest raised again in the reading thread
        results[i] = err
    finally:
        leave()


def _release_together(runs: list[_RigRun], outputs: OutputSelection, writer: _Output, final: bool) -> None:
    """Several rigs around a batching backend: once every rig has a ready pair (or one rig holds more
    than _BATCH_WAIT), the oldest ready pair of each rig is computed in a thread of its own, so their
    backend passes meet in one batched forward (runtime.batching); outputs are written in log-time
    order. `final`: everything held, round by round."""
    while True:
        ready = [run for run in runs if run.summary.held and (
            final or len(run.summary.held) > _PAIRS_HELD
            or run.processor.calibration_ready(run.summary.held[0][0]))]
        if not ready or not (final or len(ready) == len(runs)
                             or any(len(run.summary.held) > _BATCH_WAIT for run in ready)):
            return
        taken = [(run, *run.summary.held.popleft()) for run in ready]
        results: dict[int, Any] = {}
        with runs[0].processor.backend.gathering(len(taken)) as leave:   # one forward for the round
            threads = [threading.Thread(target=_compute_into, args=(results, i, run, pair, outputs, leave),
                                        daemon=True) for i, (run, pair, _, _) in enumerate(taken)]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        for i, (run, pair, log_time, read_at) in sorted(enumerate(taken), key=lambda item: item[1][2]):
            result = results.get(i)
            if isinstance(result, InputError):
                _warn(run.summary, str(result))
            elif isinstance(result, BaseException):
                raise result
            else:
                _write(result, log_time, read_at, writer, run.summary, pair)


def _release(processor: DepthProcessor, outputs: OutputSelection, writer: _Output, summary: ProcessSummary,
             final: bool, gate: WindowGate | None = None) -> None:
    """Process the held pairs, in order, whose camera_infos are known (all of them when `final`;
    beyond _PAIRS_HELD the oldest goes on with the camera_infos there are). With a gate, pairs
    before its window are skipped or kept for warm-up instead."""
    held = summary.held
    while held and (final or len(held) > _PAIRS_HELD or processor.calibration_ready(held[0][0])):
        pair, log_time, read_at = held.popleft()
        if gate is not None and gate.route(pair, log_time) != "process":
            continue
        try:
            out = processor.process(pair, outputs)
        except InputError as err:
            _warn(summary, str(err))
            continue
        _write(out, log_time, read_at, writer, summary, pair)


def _write(out: Any, log_time: int, read_at: float, writer: _Output, summary: ProcessSummary,
           pair: Any = None) -> None:
    topics = summary.output_topics
    for name, msg_out in (("depth", out.depth), ("depth/camera_info", out.depth_info),
                          ("disparity", out.disparity), ("points2", out.points),
                          ("confidence", out.confidence), ("depth/uncertainty", out.uncertainty),
                          ("depth/color", out.color)):
        if msg_out is not None:
            writer.write(topics[name], log_time, serialize_message(msg_out))
    summary.pairs += 1
    summary.compute_s.append(out.compute_s)
    summary.latencies_s.append(time.perf_counter() - read_at)
    if writer.on_pair is not None:
        writer.on_pair(pair, out)


def _notice(text: str) -> None:
    print(f"warning: {printable(text, _LINE_LIMIT)}", file=sys.stderr)


def _warn(summary: ProcessSummary, text: str) -> None:
    summary.input_errors += 1
    if summary.input_errors <= _WARNINGS_SHOWN:
        print(f"warning: {printable(text, _LINE_LIMIT)}", file=sys.stderr)
    elif summary.input_errors == _WARNINGS_SHOWN + 1:
        print("warning: more unusable messages; counted in the summary", file=sys.stderr)


__all__ = ["OUTPUT_TYPES", "BagRig", "OutputWriteError", "ProcessSummary", "TopicError", "bag_rigs",
           "check_input_topics", "message_class", "output_namespace", "output_selected", "process_bag",
           "report_damage", "rig_name"]
