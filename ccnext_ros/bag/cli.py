"""`ccnext-bag`: bag tools that need no `ros2 bag` install.

    ccnext-bag info BAG
    ccnext-bag play BAG [--rate R] [--loop] [--topics T ...] [--remap FROM:=TO ...] [--clock]
                        [--start-offset S] [--wait-for-subscribers S] [--delay S] [--strict]
    ccnext-bag record -o OUT TOPIC ... [--duration S] [--max-messages N] [--chunk-interval S]
    ccnext-bag reindex BAG
    ccnext-bag process BAG -o OUT [--backend B] [--weights W] [--params-file F] [--strict]
                        [--left-image T --right-image T --left-info T --right-info T]
                        [--rigs auto|NAME,...] [--preview FILE.mp4] ...
    ccnext-bag process IN... -o OUT_DIR [--jobs N] [--ray [ADDRESS]] [--split-seconds S] [--verify]
    ccnext-bag convert kitti --kitti-dir D --date 2011_09_26 --drive 0001 -o OUT [--frames N] [--gray]
                        [--compress jpeg|png]
    ccnext-bag convert pairs DIR --calib FILE -o OUT [--rate HZ] [--compress jpeg|png]

BAG is a rosbag2 directory (MCAP or sqlite3) or a bare .mcap file. Every failure ends with one
`error: ...` line: exit code 2 for a user mistake (bad option or parameter, unknown topic or one
of the wrong type, existing output), 1 when the run failed (unreadable bag, damaged pieces
skipped, nothing processed). SIGINT (Ctrl-C) and SIGTERM stop a tool at the next message with a
one-line note; the output bag is closed (readable) and the exit code is 128 + the signal number:
130 for SIGINT, 143 for SIGTERM.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import stat
import sys
from pathlib import Path
from typing import Any

from ccnext_core.bags.io import BagReader, StereoTopics, stereo_rigs
from ccnext_core.cli import printable, quiet_closed_pipe
from ccnext_core.errors import CCNeXtError
from ccnext_core.paths import shown_path
from ccnext_core.runtime.hardware import UnsupportedPrecisionError

from .signals import StopRequest

# Parameters the process subcommand exposes as options (the rest through --params-file / --param).
_PROCESS_OPTIONS = ("backend", "weights", "device", "approximate_sync", "sync_slop")
# --outputs of process
_OUTPUT_NAMES = ("depth", "disparity", "points", "confidence", "uncertainty", "depth/color")
EXIT_FAILED, EXIT_USAGE = 1, 2
_ERROR_LIMIT = 2000     # characters of an error line (a huge topic list is cut, not flooded)


class UsageError(CCNeXtError):
    """The command line asks for something impossible (exit code 2)."""


def _error(message: object, code: int = EXIT_FAILED) -> int:
    text = str(message).strip()
    # escaped: an error may quote a topic name or a path read from a bag
    line = printable(text.splitlines()[0], limit=_ERROR_LIMIT) if text else type(message).__name__
    print(f"error: {line}", file=sys.stderr)
    return code


def _new_output(path: str) -> None:
    out = Path(path)
    if not out.exists():
        return
    hint = ""
    shown = shown_path(path)   # escaped here: the error line is cut at a newline in the name
    try:   # a bag folder without metadata.yaml: what a run killed mid-way (SIGKILL, power) leaves
        if out.is_dir() and not out.is_symlink() and not (out / "metadata.yaml").exists() and any(
                p.suffix == ".mcap" and stat.S_ISREG(p.lstat().st_mode) for p in out.iterdir()):
            hint = (" (a bag without metadata.yaml, as a run killed before it closed the bag leaves: "
                    f"`ccnext-bag reindex {shown}` recovers what it holds, or remove it to start again)")
    except OSError:   # unreadable: the plain line
        pass
    raise UsageError(f"{shown}: output exists already, not overwriting{hint}")


def _positive(value: float | None, option: str) -> None:
    if value is not None and not value > 0:
        raise UsageError(f"{option} must be > 0, got {value:g}")


_PLAY_RATE_MIN, _PLAY_RATE_MAX = 1e-4, 1e6   # play's speed factor: 10 Hz -> one message per 1000 s at most
_SECONDS_MAX = 1e9   # 31 years: more than any bag lasts, and its nanoseconds fit an int64


def _seconds(value: float, option: str, forever: bool = False) -> None:
    """A duration option: >= 0 and not NaN, at most _SECONDS_MAX unless ``forever`` (inf: wait without
    end). --start-offset 1e300 was an OverflowError traceback, nan a line naming no option."""
    if math.isnan(value) or value < 0 or (value > _SECONDS_MAX and not (forever and math.isinf(value))):
        raise UsageError(f"{option} must be a number of seconds from 0 to {_SECONDS_MAX:g}"
                         f"{' (or inf)' if forever else ''}, got {value:g}")


def _report_skipped(skipped: list, bag: str, kept: str) -> int:
    """The closing error line of a run that skipped damaged pieces (each was warned about)."""
    return _error(f"{bag}: skipped {len(skipped)} damaged piece{'s' * (len(skipped) != 1)} (listed "
                  f"above); {kept}")


def cmd_info(args: argparse.Namespace) -> int:
    with BagReader(args.bag) as reader:
        topics = reader.topics
        duration = (reader.end_ns - reader.start_ns) / 1e9 if topics else 0.0
        print(f"bag:       {printable(args.bag, _ERROR_LIMIT)}")
        print(f"messages:  {reader.message_count}")
        print(f"duration:  {duration:.3f} s (log time {reader.start_ns} .. {reader.end_ns} ns)")
        damaged = _verify(reader)
        # names and types come from the file: escaped, so no control character reaches the terminal
        names = {t.topic: printable(t.topic) for t in topics}
        width = max((len(name) for name in names.values()), default=5)
        print("topics:")
        for t in topics:
            print(f"  {names[t.topic]:<{width}}  {printable(t.msgtype):<32} {t.count:>7}")
        rigs = stereo_rigs(reader)
        print("stereo rigs:" if rigs else "stereo rigs: none found (image topics named left/right "
              "with a camera_info beside each)")
        for rig in rigs:
            print(f"  left {printable(rig.left_image)} + {printable(rig.left_info)}")
            print(f"  right {printable(rig.right_image)} + {printable(rig.right_info)}")
            if any(topic.rstrip("/").endswith("image_raw") for topic in (rig.left_image, rig.right_image)):
                print("  note: image_raw topics; depth_node needs rectified images, so the remaps below are "
                      "right only if they are rectified already (KITTI synced+rectified drives are); for "
                      "a raw camera add -p rectify:=true")
            if rig.depth:
                print(f"  ground-truth depth {printable(rig.depth)}")
            print(f"  depth_node remaps: --ros-args {printable(_node_remaps(rig), _ERROR_LIMIT)}")
    if damaged:
        return _report_skipped(damaged, args.bag, "the other pieces are readable")
    return 0


def _node_remaps(rig: StereoTopics) -> str:
    """depth_node arguments for a rig; CompressedImage topics (``<image>/compressed``) need the node's
    compressed transport, which subscribes ``<image>/compressed`` itself."""
    left, right = rig.left_image, rig.right_image
    compressed = left.endswith("/compressed") and right.endswith("/compressed")
    if compressed:
        left, right = left.removesuffix("/compressed"), right.removesuffix("/compressed")
    remaps = (f"-r left/image_rect:={left} -r right/image_rect:={right} "
              f"-r left/camera_info:={rig.left_info} -r right/camera_info:={rig.right_info}")
    return remaps + (" -p image_transport:=compressed" if compressed else "")


def _verify(reader: BagReader) -> list:
    """Print the bag's integrity check (``BagReader.verify``): a ``damaged:`` line per damaged piece,
    an ``unchecked:`` line per chunk written without a CRC; returns the damaged pieces."""
    found = reader.verify()
    unchecked = [d for d in found if d.status == "unchecked"]
    damaged = [d for d in found if d.status != "unchecked"]
    for damage in damaged:
        print(f"damaged:   {printable(damage.path.name)}: {printable(damage.describe(), _ERROR_LIMIT)}")
    for damage in unchecked:
        print(f"unchecked: {printable(damage.path.name)}: {printable(damage.describe(), _ERROR_LIMIT)} "
              "(CRC unchecked)")
    if not damaged:
        n = len(unchecked)
        print("integrity: no damage found" + (f", {n} chunk{'s' * (n != 1)} without CRC" if n else ""))
    return damaged


def _param_value(item: str) -> tuple[str, object]:
    from ccnext_core.bags.params_file import parse_param_value
    from ccnext_core.cli import printable
    from ccnext_core.errors import ParamsFileError

    name, sep, text = item.partition("=")
    if not sep or not name:
        raise UsageError(f"--param must look like NAME=VALUE, got {item!r}")
    try:   # typed as `-p name:=value` types it (1e-20 is a float), not by PyYAML's YAML 1.1 rules
        return name, parse_param_value(text, f"--param {printable(item, 100)}")
    except ParamsFileError as err:
        raise UsageError(str(err)) from err


def _process_config(args: argparse.Namespace):
    from ccnext_ros.params import build_config, load_params_file

    values = dict(load_params_file(args.params_file).values) if args.params_file else {}
    for name in _PROCESS_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            values[name] = value
    values.update(_param_value(item) for item in args.param)
    return build_config(values)


def _check_output_ns(ns: str) -> None:
    """UsageError unless the outputs' topics under ``ns`` are names ROS 2 accepts: a bag written with
    others (a space, a control character, a relative or 3000-character name) cannot be played."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_full_topic_name import validate_full_topic_name

    longest = f"{ns.rstrip('/')}/depth/camera_info"
    try:
        validate_full_topic_name(longest)
    except InvalidTopicNameException as err:
        raise UsageError(printable(f"--output-ns {ns}: {longest} is not a valid topic name "
                                   f"({str(err).splitlines()[0]})", 300)) from err


def _process_rigs(args: argparse.Namespace, config: Any, topics: Any) -> tuple[Any, dict[str, Any],
                                                                             dict[str, Any]]:
    """(rigs for process_bag: None, "auto" or names; {rig: its overrides} of the params file's `<rig>:`
    sections; {rig: its config}, each over the node-wide values), checked before anything runs."""
    from ccnext_ros.params import ParameterError, check_rig_names, load_rig_overrides, rig_config

    if args.rigs is None:
        return None, {}, {}
    if topics is not None:
        raise UsageError("--rigs finds each rig's topics itself; give it or the four topic options, not both")
    if args.rigs.strip() == "auto":
        rigs: Any = "auto"
    else:
        try:
            rigs = check_rig_names(name.strip() for name in args.rigs.split(","))
        except ParameterError as err:
            raise UsageError(f"--rigs: {err}") from err
    overrides = load_rig_overrides(args.params_file) if args.params_file else {}
    try:
        configs = {rig: rig_config(config.values, values, rig) for rig, values in overrides.items() if values}
    except ParameterError as err:
        raise UsageError(str(err)) from err
    return rigs, overrides, configs


def cmd_process(args: argparse.Namespace) -> int:
    from ccnext_core.cli import printable
    from ccnext_ros.processor import OutputSelection

    from .fleet import FleetError, check_outside_inputs, is_bag, process_many
    from .process import OUTPUT_TYPES, TopicError, output_selected, process_bag

    config = _process_config(args)
    given = [args.left_image, args.right_image, args.left_info, args.right_info]
    if any(given) and not all(given):
        raise UsageError("give all four of --left-image, --right-image, --left-info, --right-info, or none")
    topics = StereoTopics(*given) if all(given) else None
    if args.output_ns is not None:
        _check_output_ns(args.output_ns)
    wanted = set(args.outputs.split(","))
    unknown = wanted - set(_OUTPUT_NAMES)
    if unknown:
        raise UsageError(f"--outputs: unknown output(s) {', '.join(sorted(unknown))} "
                         f"({', '.join(_OUTPUT_NAMES)})")
    outputs = OutputSelection(depth="depth" in wanted, disparity="disparity" in wanted,
                              points="points" in wanted, confidence="confidence" in wanted,
                              uncertainty="uncertainty" in wanted,
                              color="depth/color" in wanted)
    if config.backend_auto_selected:
        print("backend: sgbm (no CCNeXt weights given; pass --weights FILE_OR_DIR to run the network)",
              file=sys.stderr)
    fleet = args.jobs != 1 or args.ray is not None or args.split_seconds is not None
    item = Path(args.bags[0])
    many = len(args.bags) > 1 or (item.is_dir() and not is_bag(item)) or (
        not item.exists() and any(c in args.bags[0] for c in "*?["))
    rigs, rig_values, rig_configs = _process_rigs(args, config, topics)
    if args.preview is not None:
        _check_preview(args, fleet or many, wanted)
    if fleet or many:
        ray_executor = None
        if args.ray is not None:
            from .ray_runner import RayExecutor, check_address

            ray_executor = RayExecutor
        try:
            if args.ray is not None:
                check_address(args.ray)
            chosen = tuple(name for name in OutputSelection.__dataclass_fields__ if getattr(outputs, name))
            return process_many(args, dict(config.values), topics, chosen, ray_executor, rigs, rig_values)
        except FleetError as err:   # may quote a file's text (a path, a topic): escaped
            raise UsageError(printable(str(err), 1000)) from err
    args.bag = args.bags[0]
    try:
        check_outside_inputs(Path(args.out), [Path(args.bag)])
    except FleetError as err:
        raise UsageError(printable(str(err), 1000)) from err
    _new_output(args.out)   # so the folder is this run's own from here on: a failure may remove it
    preview = None if args.preview is None else _preview_writer(args, config, topics)
    written: list[None] = []
    created: list[os.stat_result] = []   # the output folder as this run created it

    def on_pair(pair: Any, out: Any) -> None:
        if preview is not None:   # first: a video OpenCV cannot open fails the run with no pair counted
            preview.add(pair, out)
        written.append(None)

    try:
        summary = process_bag(args.bag, args.out, config, topics, outputs, include_input=args.include_input,
                              output_ns=args.output_ns, progress=not args.quiet, strict=args.strict,
                              stop=args.stop, rigs=rigs, rig_configs=rig_configs, on_pair=on_pair,
                              on_created=lambda path: created.append(os.lstat(path)))
    except TopicError as err:   # names the bag's topics and types: escaped
        raise UsageError(printable(str(err), 1000)) from err
    except Exception:   # a wrong mask, bad parameters: the same command with the fix must run again
        if not written:
            _remove_own_output(args.out, created)
        raise
    finally:
        if preview is not None:
            preview.close()
    for name, part in summary.rigs.items():
        print(f"rig {printable(name)}: {part.pairs} pairs from {part.images} images, {part.unpaired} "
              f"unpaired, {part.input_errors} unusable messages")
    for line in summary.lines():
        print(line)
    # Nothing processed (also when stopped by a signal before the first pair): the empty bag is removed,
    # so that the same command (with the fix) does not stop at "output exists".
    removed = summary.pairs == 0 and _remove_own_output(args.out, created)
    if removed:
        kept = f"nothing was written ({args.out} removed)"
    else:
        every = list(summary.rigs.values()) or [summary]
        topic_list = ", ".join(printable(part.output_topics[n]) for part in every for n in OUTPUT_TYPES
                               if output_selected(n, outputs))
        print(f"output: {printable(args.out)} ({topic_list})")
        kept = f"{args.out} holds the {summary.pairs} intact pairs"
    if preview is not None and preview.frames:
        readable = preview.readable_frames()
        if readable != preview.frames:   # a write failed (full disk): the file is of no use, and in the way
            Path(args.preview).unlink(missing_ok=True)
            return _error(f"--preview {args.preview}: the video could not be written whole "
                          f"({readable} of {preview.frames} frames readable; is the disk full?), removed; "
                          f"{kept}")
        print(f"preview: {printable(args.preview)} ({preview.frames} frames at {preview.fps:.3g} fps)")
    if summary.interrupted:
        return 0  # main reports the interruption
    if summary.skipped:
        return _report_skipped(summary.skipped, args.bag, kept)
    if summary.damage:
        before = kept if removed else f"{args.out} holds the {summary.pairs} pairs processed before it"
        return _error(f"{printable(summary.damage, 1000)}; {before}")
    if summary.pairs == 0 and not config.approximate_sync:
        gap = summary.largest_stamp_gap_s()
        if gap is not None and gap > 0:
            lefts, rights = len(summary.stamps_ns["left"]), len(summary.stamps_ns["right"])
            return _error(f"no stereo pairs were formed from {lefts} left and {rights} right images with "
                          f"exact stamp matching; the stamps differ by up to {1e3 * gap:.1f} ms — try "
                          f"--approximate-sync (and --sync-slop, seconds, at least {gap:.3g}); {kept}")
    if summary.pairs == 0:
        return _error(f"no stereo pair was processed from {summary.images} images "
                      f"({summary.unpaired} unpaired, {summary.input_errors} unusable messages: see the "
                      f"warnings above); {kept}")
    return 0


def _check_preview(args: argparse.Namespace, fleet: bool, outputs: set[str]) -> None:
    """UsageError unless --preview can be written: one bag, one rig, the depth output, a new .mp4."""
    from .preview import PreviewError, check_preview_path

    if fleet:   # frames of parallel tasks would come in any order; one video per run of one bag
        raise UsageError("--preview writes one video of one bag in pair order: not with several inputs, "
                         "--jobs, --ray or --split-seconds")
    if args.rigs is not None:
        raise UsageError("--preview shows one stereo rig: not with --rigs (choose the rig's four topics)")
    if "depth" not in outputs:
        raise UsageError("--preview draws the depth output: add depth to --outputs")
    try:
        check_preview_path(args.preview)
    except PreviewError as err:
        raise UsageError(str(err)) from err
    video, out = (os.path.abspath(p) for p in (args.preview, args.out))
    if video == out or video.startswith(out.rstrip(os.sep) + os.sep):
        raise UsageError(f"--preview {args.preview}: the output bag's path; write the video "
                         "beside it")


def _preview_writer(args: argparse.Namespace, config: Any, topics: StereoTopics | None) -> Any:
    """The --preview video at the bag's pair rate (the left camera's)."""
    from ccnext_core.bags.io import detect_stereo_topics

    from .preview import PreviewWriter, pair_rate

    left = topics.left_image if topics is not None else detect_stereo_topics(args.bag).left_image
    return PreviewWriter(args.preview, pair_rate(args.bag, left), config.backend.name,
                         config.min_depth, config.max_depth)


def _remove_own_output(out: str, created: list[os.stat_result]) -> bool:
    """Remove the output bag folder ``out`` if it is still the folder this run created (``created``:
    its lstat then; empty: the run failed before creating it, so a folder there now is another run's);
    True when it is gone. Never through a symbolic link: a link put in its place is left alone."""
    path = Path(out)
    try:
        now = path.lstat()
    except FileNotFoundError:
        return True
    if not created or (now.st_dev, now.st_ino) != (created[0].st_dev, created[0].st_ino) or path.is_symlink():
        return False
    try:
        shutil.rmtree(path)
    except OSError:
        return False
    return True


def _with_rclpy(run) -> int:
    """rclpy without its signal handlers: ours (bag_signals) stop the tools at a message boundary,
    whereas rclpy's SIGTERM handler invalidates the context under a publishing player."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    try:
        return run()
    finally:
        rclpy.try_shutdown()


def cmd_play(args: argparse.Namespace) -> int:
    from .play import PlayOptions, check_topics, parse_remap, play
    from .process import TopicError

    try:
        remaps = tuple(parse_remap(r) for r in args.remap)
    except ValueError as err:
        raise UsageError(str(err)) from err
    _positive(args.rate, "--rate")
    # A speed factor of 1e-300 spaced the messages 1e299 s apart: a play that never ends.
    if not _PLAY_RATE_MIN <= args.rate <= _PLAY_RATE_MAX:
        raise UsageError(f"--rate must be between {_PLAY_RATE_MIN:g} and {_PLAY_RATE_MAX:g} "
                         f"(a speed factor), got {args.rate:g}")
    _seconds(args.start_offset, "--start-offset")
    _seconds(args.delay, "--delay")
    _seconds(args.wait_for_subscribers, "--wait-for-subscribers", forever=True)
    options = PlayOptions(rate=args.rate, loop=args.loop, topics=tuple(args.topics), remaps=remaps,
                          clock=args.clock, start_offset_s=args.start_offset,
                          wait_for_subscribers_s=args.wait_for_subscribers, delay_s=args.delay,
                          strict=args.strict)
    with BagReader(args.bag) as reader:  # fail on a bad bag or topic before starting ROS
        try:
            check_topics(reader, options)
        except TopicError as err:
            raise UsageError(str(err)) from err

    def run() -> int:
        result = play(args.bag, options, stop=args.stop)
        print(f"published {result.published} messages", file=sys.stderr)
        if result.skipped and not args.stop.requested:
            return _report_skipped(result.skipped, args.bag, "every intact message was published")
        return 0

    return _with_rclpy(run)


def _absolute_topics(topics: list[str]) -> list[str]:
    """Topic names resolved against ``/`` (the recorder runs in the root namespace), with a note
    for each relative one; raises UsageError for a name ROS 2 would refuse."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_full_topic_name import validate_full_topic_name

    resolved = []
    for topic in topics:
        if topic.startswith("~"):
            raise UsageError(f"{topic}: private (~) topic names have no meaning for the recorder; "
                             "give the full name")
        if not topic.startswith("/"):
            absolute = "/" + topic
            print(f"note: relative topic {topic} resolves to {absolute}", file=sys.stderr)
            topic = absolute
        try:
            validate_full_topic_name(topic)
        except InvalidTopicNameException as err:
            raise UsageError(f"{topic}: not a valid topic name ({str(err).splitlines()[0]})") from err
        resolved.append(topic)
    return resolved


def cmd_record(args: argparse.Namespace) -> int:
    from .record import RecordOptions, record

    _new_output(args.out)
    _positive(args.duration, "--duration")
    _positive(args.max_messages, "--max-messages")
    _positive(args.chunk_interval, "--chunk-interval")
    topics = _absolute_topics(args.topics)
    options = RecordOptions(duration_s=args.duration or 0.0, max_messages=args.max_messages or 0,
                            chunk_interval_s=args.chunk_interval)

    def run() -> int:
        counts = record(args.out, topics, options, stop=args.stop)
        print(f"recorded {sum(counts.values())} messages into {args.out}: "
              + ", ".join(f"{t} {n}" for t, n in counts.items()), file=sys.stderr)
        return 0

    return _with_rclpy(run)


def cmd_reindex(args: argparse.Namespace) -> int:
    from ccnext_core.bags.io import reindex_bag

    print(printable(reindex_bag(args.bag), _ERROR_LIMIT))
    return 0


def cmd_convert_kitti(args: argparse.Namespace) -> int:
    from .convert import convert_kitti

    _new_output(args.out)
    counts = convert_kitti(args.kitti_dir, args.date, args.drive, args.out, args.frames, args.gray,
                           compress=args.compress, stop=args.stop)
    print(f"wrote {args.out}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


def cmd_convert_pairs(args: argparse.Namespace) -> int:
    from .convert import convert_pairs

    _new_output(args.out)
    _positive(args.rate, "--rate")
    count = convert_pairs(args.folder, args.calib, args.out, args.rate, compress=args.compress,
                          stop=args.stop)
    images = "image_rect/compressed" if args.compress else "image_rect"
    print(f"wrote {args.out}: {count} stereo pairs at {args.rate:g} Hz on /stereo/left|right/{images} "
          "+ camera_info")
    return 0


_STRICT_HELP = "stop at the first damaged piece of the bag instead of skipping it"
COMPRESS_CHOICES = ("jpeg", "png")
_COMPRESS_HELP = ("write sensor_msgs/CompressedImage on <image topic>/compressed (jpeg quality 95, or "
                  "lossless png) instead of raw Image")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ccnext-bag",
                                     description="Bag tools for ccnext_ros (no ros2 bag needed).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="topics, types, counts, duration, integrity and stereo rigs of a bag")
    p.add_argument("bag")
    p.set_defaults(run=cmd_info, stop_at_once=True)

    p = sub.add_parser("play", help="publish a bag with its recorded timing")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--loop", action="store_true", help="play again and again until interrupted")
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="play only these topics")
    p.add_argument("--remap", action="append", default=[], metavar="FROM:=TO", help="publish FROM as TO")
    p.add_argument("--clock", action="store_true", help="publish /clock with the bag time")
    p.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for subscribers: until some played topic has one and no "
                   "new topic gets one for 1 s (topics nobody subscribes to are not waited for)")
    p.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="wait S seconds after creating the publishers (and after --wait-for-subscribers)")
    p.add_argument("--strict", action="store_true", help=_STRICT_HELP)
    p.set_defaults(run=cmd_play)

    p = sub.add_parser("record", help="record live topics into a rosbag2 MCAP bag")
    p.add_argument("topics", nargs="+", metavar="TOPIC")
    p.add_argument("-o", "--out", required=True, help="output bag directory (must not exist)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (> 0)")
    p.add_argument("--max-messages", type=int, metavar="N", help="stop after N messages (> 0)")
    p.add_argument("--chunk-interval", type=float, default=0.5, metavar="S",
                   help="write a chunk to disk at least every S seconds, so a killed recorder loses at "
                        "most that (default 0.5)")
    p.set_defaults(run=cmd_record)

    p = sub.add_parser("reindex", help="rebuild the summary, footer and metadata.yaml of a bag whose "
                                       "writer died (ros2 bag reindex)")
    p.add_argument("bag")
    # at once: the first SIGINT/SIGTERM stops the rewrite; the original file is kept, the copy removed
    p.set_defaults(run=cmd_reindex, stop_at_once=True)

    p = sub.add_parser("process", help="run the depth_node pipeline over bags, as fast as possible")
    p.add_argument("bags", nargs="+", metavar="IN",
                   help="a bag (rosbag2 folder, .mcap or .db3 file), a folder holding bags, or a quoted glob")
    p.add_argument("-o", "--out", required=True,
                   help="output bag directory (must not exist); with several inputs the output folder, "
                   "OUT/<input name>/ per input and OUT/manifest.jsonl (a rerun skips what it lists)")
    p.add_argument("--params-file", help="depth_node ROS 2 params file (same parameters as the node)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set one depth_node parameter (after the params file)")
    p.add_argument("--backend", choices=("auto", "ccnext", "sgbm"))
    p.add_argument("--weights", help="CCNeXt checkpoint file or the authors' release directory")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"))
    p.add_argument("--approximate-sync", action="store_const", const=True, default=None,
                   help="pair images by nearest stamp within --sync-slop (per-camera stamps, e.g. KITTI)")
    p.add_argument("--sync-slop", type=float, help="approximate sync tolerance, seconds")
    for name in ("left-image", "right-image", "left-info", "right-info"):
        p.add_argument(f"--{name}", metavar="TOPIC", help="input topic (default: detected)")
    p.add_argument("--rigs", metavar="auto|NAME,...",
                   help="several stereo rigs in one pass: auto (every rig `info` finds) or a comma list of "
                   "rig names (the last part of a rig's namespace); each rig's outputs under its namespace, "
                   "its overrides from the params file's <rig>: sections")
    p.add_argument("--outputs", default="depth,disparity,points",
                   help="comma list of " + ", ".join(_OUTPUT_NAMES) + " (confidence: confidence_method "
                   "lr_check, a second backend pass; uncertainty: depth/uncertainty, sigma_z metres; "
                   "depth/color: the viewer image)")
    p.add_argument("--output-ns",
                   help="namespace of the output topics (default: the image topics' common one)")
    p.add_argument("--include-input", action="store_true", help="copy every input topic into the output bag")
    p.add_argument("--preview", metavar="FILE.mp4",
                   help="also write a video: the left image beside its coloured depth (the demo's scale and "
                   "legend, invalid pixels grey, the stamp) for every processed pair, at the bag's pair "
                   "rate; one bag only (not with --jobs, --ray, --split-seconds, --rigs)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--strict", action="store_true", help=_STRICT_HELP)
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="worker processes (default 1; 0: one per core)")
    p.add_argument("--threads-per-job", type=int, metavar="T",
                   help="torch / OpenCV threads of each job or Ray task (default: cores / jobs)")
    p.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                   help="run each bag as a Ray task: no ADDRESS starts a local instance (127.0.0.1 "
                   "only), 'auto' joins `ray start` on this machine, ray://HOST:10001 a remote cluster")
    p.add_argument("--split-seconds", type=float, metavar="S",
                   help="cut each bag into S-second ranges processed in parallel and merged")
    p.add_argument("--verify", action="store_true",
                   help="resume by the inputs' sha256 instead of their size and modification time")
    p.add_argument("--progress-interval", type=float, default=10.0, metavar="S",
                   help="seconds between progress lines when stderr is not a terminal (default 10)")
    p.set_defaults(run=cmd_process)

    p = sub.add_parser("convert", help="image folders to bags")
    conv = p.add_subparsers(dest="source", required=True)
    k = conv.add_parser("kitti", help="a KITTI raw synced drive, kitti2bag/kitti2mcap topic layout")
    k.add_argument("--kitti-dir", required=True, help="folder holding <date>/")
    k.add_argument("--date", required=True, help="e.g. 2011_09_26")
    k.add_argument("--drive", required=True, help="e.g. 0001")
    k.add_argument("-o", "--out", required=True)
    k.add_argument("--frames", type=int, help="only the first N frames")
    k.add_argument("--gray", action="store_true", help="also the grey cameras 00/01")
    k.add_argument("--compress", choices=COMPRESS_CHOICES, help=_COMPRESS_HELP)
    k.set_defaults(run=cmd_convert_kitti)
    q = conv.add_parser("pairs", help="NAME_left/NAME_right images (or left/ right/ folders) + a calibration")
    q.add_argument("folder")
    q.add_argument("--calib", required=True,
                   help="KITTI calib, Middlebury calib.txt, or YAML (fx, cx, cy, baseline)")
    q.add_argument("-o", "--out", required=True)
    q.add_argument("--rate", type=float, default=10.0, help="frame rate of the stamps, Hz (default 10)")
    q.add_argument("--compress", choices=COMPRESS_CHOICES, help=_COMPRESS_HELP)
    q.set_defaults(run=cmd_convert_pairs)
    return parser


@quiet_closed_pipe
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ccnext_ros.params import ParameterError

    args.stop = StopRequest(at_once=getattr(args, "stop_at_once", False)).install()
    forced = False
    try:
        code = args.run(args)
    except KeyboardInterrupt:  # a second signal, or the first one for a tool that writes nothing
        code, forced = 0, not args.stop.at_once
    except (UsageError, ParameterError, UnsupportedPrecisionError) as err:  # configuration: exit 2
        code = _error(err, EXIT_USAGE)
    except (CCNeXtError, ValueError, OSError) as err:
        code = _error(err)
    except MemoryError:
        code = _error("out of memory (a damaged length field in the bag can ask for huge buffers)")
    finally:
        args.stop.restore()
    if args.stop.requested:
        out = getattr(args, "out", None)
        closed = ""
        if out and Path(out).exists():
            closed = f"; {out} may be incomplete" if forced else f"; {out} is closed and readable"
        print(f"interrupted by {args.stop.name}{' twice' if forced else ''}{closed}", file=sys.stderr)
        return args.stop.exit_code
    return code


if __name__ == "__main__":
    sys.exit(main())
