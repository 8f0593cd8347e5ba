"""`ccnext-bag`: bag tools that need no `ros2 bag` install.

    ccnext-bag info BAG
    ccnext-bag play BAG [--rate R] [--loop] [--topics T ...] [--remap FROM:=TO ...] [--clock]
                        [--start-offset S] [--wait-for-subscribers S] [--delay S]
    ccnext-bag record -o OUT TOPIC ... [--duration S] [--max-messages N]
    ccnext-bag process BAG -o OUT [--backend B] [--weights W] [--params-file F]
                        [--left-image T --right-image T --left-info T --right-info T] ...
    ccnext-bag convert kitti --kitti-dir D --date 2011_09_26 --drive 0001 -o OUT [--frames N] [--gray]
    ccnext-bag convert pairs DIR --calib FILE -o OUT [--rate HZ]

BAG is a rosbag2 directory (MCAP or sqlite3) or a bare .mcap file. User mistakes (missing or
damaged bag, unknown topic, bad parameter) end with one `error: ...` line and exit code 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ccnext_core.bagio import BagReader, StereoTopics, stereo_rigs
from ccnext_core.errors import CCNeXtError

# Parameters the process subcommand exposes as options (the rest through --params-file / --param).
_PROCESS_OPTIONS = ("backend", "weights", "device", "approximate_sync", "sync_slop")


def _error(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 1


def cmd_info(args: argparse.Namespace) -> int:
    with BagReader(args.bag) as reader:
        topics = reader.topics
        duration = (reader.end_ns - reader.start_ns) / 1e9 if topics else 0.0
        print(f"bag:       {args.bag}")
        print(f"messages:  {reader.message_count}")
        print(f"duration:  {duration:.3f} s (log time {reader.start_ns} .. {reader.end_ns} ns)")
        if reader.damage:
            print(f"damaged:   {reader.damage} (everything before it is readable)")
        width = max((len(t.topic) for t in topics), default=5)
        print("topics:")
        for t in topics:
            print(f"  {t.topic:<{width}}  {t.msgtype:<32} {t.count:>7}")
        rigs = stereo_rigs(reader)
        print("stereo rigs:" if rigs else "stereo rigs: none found (image topics named left/right "
              "with a camera_info beside each)")
        for rig in rigs:
            print(f"  left {rig.left_image} + {rig.left_info}")
            print(f"  right {rig.right_image} + {rig.right_info}")
            if any(topic.rstrip("/").endswith("image_raw") for topic in (rig.left_image, rig.right_image)):
                print("  note: image_raw topics; depth_node needs rectified images, so the remaps below are "
                      "right only if they are rectified already (KITTI synced+rectified drives are); for "
                      "a raw camera add -p rectify:=true")
            if rig.depth:
                print(f"  ground-truth depth {rig.depth}")
            remaps = (f"-r left/image_rect:={rig.left_image} -r right/image_rect:={rig.right_image} "
                      f"-r left/camera_info:={rig.left_info} -r right/camera_info:={rig.right_info}")
            print(f"  depth_node remaps: --ros-args {remaps}")
    return 0


def _process_config(args: argparse.Namespace):
    from .params import build_config, load_params_file

    values = dict(load_params_file(args.params_file).values) if args.params_file else {}
    for name in _PROCESS_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            values[name] = value
    for item in args.param:
        name, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--param must look like NAME=VALUE, got {item!r}")
        import yaml

        values[name] = yaml.safe_load(text)
    return build_config(values)


def cmd_process(args: argparse.Namespace) -> int:
    from .bag_process import process_bag
    from .processor import OutputSelection

    config = _process_config(args)
    given = [args.left_image, args.right_image, args.left_info, args.right_info]
    if any(given) and not all(given):
        return _error("give all four of --left-image, --right-image, --left-info, --right-info, or none")
    topics = StereoTopics(*given) if all(given) else None
    wanted = set(args.outputs.split(","))
    unknown = wanted - {"depth", "disparity", "points"}
    if unknown:
        return _error(f"--outputs: unknown output(s) {', '.join(sorted(unknown))} (depth, disparity, points)")
    outputs = OutputSelection(depth="depth" in wanted, disparity="disparity" in wanted,
                              points="points" in wanted)
    if config.backend_auto_selected:
        print("backend: sgbm (no CCNeXt weights given; pass --weights FILE_OR_DIR to run the network)",
              file=sys.stderr)
    summary = process_bag(args.bag, args.out, config, topics, outputs, include_input=args.include_input,
                          output_ns=args.output_ns, progress=not args.quiet)
    for line in summary.lines():
        print(line)
    written = ", ".join(summary.output_topics[n] for n in ("depth", "disparity", "points2"))
    print(f"output: {args.out} ({written})")
    if summary.damage:
        return _error(f"{summary.damage}; {args.out} holds the {summary.pairs} pairs processed before it")
    if summary.pairs == 0 and not config.approximate_sync:
        gap = summary.largest_stamp_gap_s()
        if gap is not None and gap > 0:
            lefts, rights = len(summary.stamps_ns["left"]), len(summary.stamps_ns["right"])
            return _error(f"no stereo pairs were formed from {lefts} left and {rights} right images with "
                          f"exact stamp matching; the stamps differ by up to {1e3 * gap:.1f} ms — try "
                          f"--approximate-sync (and --sync-slop, seconds, at least {gap:.3g})")
    if summary.pairs == 0:
        return _error(f"no stereo pair was processed from {summary.images} images "
                      f"({summary.unpaired} unpaired, {summary.input_errors} unusable messages: see the "
                      "warnings above)")
    return 0


def _with_rclpy(run, handle_signals: bool = True) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.ALL if handle_signals else SignalHandlerOptions.NO)
    try:
        return run()
    except KeyboardInterrupt:
        return 0
    finally:
        rclpy.try_shutdown()


def cmd_play(args: argparse.Namespace) -> int:
    from .bag_play import PlayOptions, parse_remap, play

    try:
        remaps = tuple(parse_remap(r) for r in args.remap)
    except ValueError as err:
        return _error(str(err))
    if not args.rate > 0:
        return _error(f"--rate must be > 0, got {args.rate}")
    options = PlayOptions(rate=args.rate, loop=args.loop, topics=tuple(args.topics), remaps=remaps,
                          clock=args.clock, start_offset_s=args.start_offset,
                          wait_for_subscribers_s=args.wait_for_subscribers, delay_s=args.delay)
    BagReader(args.bag).close()  # fail on a bad bag before starting ROS

    def run() -> int:
        count = play(args.bag, options)
        print(f"published {count} messages", file=sys.stderr)
        return 0

    return _with_rclpy(run)


def cmd_record(args: argparse.Namespace) -> int:
    from .bag_record import RecordOptions, record

    if Path(args.out).exists():
        return _error(f"{args.out}: output exists already, not overwriting")
    options = RecordOptions(duration_s=args.duration, max_messages=args.max_messages)

    def run() -> int:
        counts = record(args.out, args.topics, options)
        print(f"recorded {sum(counts.values())} messages into {args.out}: "
              + ", ".join(f"{t} {n}" for t, n in counts.items()), file=sys.stderr)
        return 0

    return _with_rclpy(run, handle_signals=False)


def cmd_convert_kitti(args: argparse.Namespace) -> int:
    from .bag_convert import convert_kitti

    counts = convert_kitti(args.kitti_dir, args.date, args.drive, args.out, args.frames, args.gray)
    print(f"wrote {args.out}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


def cmd_convert_pairs(args: argparse.Namespace) -> int:
    from .bag_convert import convert_pairs

    count = convert_pairs(args.folder, args.calib, args.out, args.rate)
    print(f"wrote {args.out}: {count} stereo pairs at {args.rate:g} Hz on /stereo/left|right/image_rect "
          "+ camera_info")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ccnext-bag",
                                     description="Bag tools for ccnext_ros (no ros2 bag needed).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="topics, types, counts, duration and stereo rigs of a bag")
    p.add_argument("bag")
    p.set_defaults(run=cmd_info)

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
    p.set_defaults(run=cmd_play)

    p = sub.add_parser("record", help="record live topics into a rosbag2 MCAP bag")
    p.add_argument("topics", nargs="+", metavar="TOPIC")
    p.add_argument("-o", "--out", required=True, help="output bag directory (must not exist)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds")
    p.add_argument("--max-messages", type=int, default=0, metavar="N", help="stop after N messages")
    p.set_defaults(run=cmd_record)

    p = sub.add_parser("process", help="run the depth_node pipeline over a bag, as fast as possible")
    p.add_argument("bag")
    p.add_argument("-o", "--out", required=True, help="output bag directory (must not exist)")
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
    p.add_argument("--outputs", default="depth,disparity,points",
                   help="comma list of depth, disparity, points")
    p.add_argument("--output-ns",
                   help="namespace of the output topics (default: the image topics' common one)")
    p.add_argument("--include-input", action="store_true", help="copy every input topic into the output bag")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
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
    k.set_defaults(run=cmd_convert_kitti)
    q = conv.add_parser("pairs", help="NAME_left/NAME_right images (or left/ right/ folders) + a calibration")
    q.add_argument("folder")
    q.add_argument("--calib", required=True,
                   help="KITTI calib, Middlebury calib.txt, or YAML (fx, cx, cy, baseline)")
    q.add_argument("-o", "--out", required=True)
    q.add_argument("--rate", type=float, default=10.0, help="frame rate of the stamps, Hz (default 10)")
    q.set_defaults(run=cmd_convert_pairs)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .params import ParameterError

    try:
        return args.run(args)
    except (CCNeXtError, ParameterError, ValueError, OSError) as err:
        return _error(str(err).splitlines()[0] if str(err) else type(err).__name__)


if __name__ == "__main__":
    sys.exit(main())
