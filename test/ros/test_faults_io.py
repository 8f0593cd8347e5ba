"""Fault catalogue, input/output side: hostile compressed images (node and bag tools), a bag that
shrinks while it is read, a full disk, qos_overrides mistakes at start.

Each case asserts: no traceback, one clear warning / error line naming the problem, and (where the
tool goes on) that good input afterwards is processed.
"""

import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

import crafted_images as crafted  # noqa: E402
import depth_node_scene as scene  # noqa: E402
import test_depth_node as base  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage  # noqa: E402

from ccnext_core.bags.io import BagReader, BagWriter, deserialize, serialize  # noqa: E402
from ccnext_core.stereo.image_encoding import encode_compressed  # noqa: E402
from ccnext_ros.conversions import stamp_to_ns  # noqa: E402

SECOND = base.SECOND
harness_factory = base.harness_factory
ROOT = Path(__file__).resolve().parents[2]
SAMPLE_COMPRESSED = ROOT / "bags" / "synthetic_stereo_compressed"
SAMPLE_RAW = ROOT / "bags" / "synthetic_stereo"

# name -> (compressed bytes, what the one warning must say). Forged sizes stay small enough that the
# old, unguarded decoder would only waste ~75 MB on them.
_FORGED = crafted.with_size(crafted.jpeg(), 5000, 5000)
IMAGE_CASES = {
    "jpeg 5000x5000 with junk after APP0": (crafted.with_junk_after_app0(_FORGED),
                                            r"5000x5000 = 25.0 MP is over max_image_pixels"),
    "progressive jpeg 5000x5000": (crafted.with_size(crafted.jpeg(progressive=True), 5000, 5000),
                                   r"5000x5000 = 25.0 MP is over max_image_pixels"),
    "png with a huge IHDR": (crafted.png_with_size(crafted.png(), 100_000, 100_000), r"100000x100000"),
    "jpeg with a truncated header": (crafted.jpeg()[:10], "jpeg header truncated"),
    "bmp": (crafted.bmp(), "data is BMP, not jpeg or png"),
    "tiff": (crafted.other_format(".tiff"), "data is TIFF, not jpeg or png"),
    "webp": (crafted.other_format(".webp"), r"data is WebP \(RIFF\), not jpeg or png"),
}
COMPRESSED_TOPICS = {"left/image_rect": (CompressedImage, "/left/image_rect/compressed"),
                     "right/image_rect": (CompressedImage, "/right/image_rect/compressed"),
                     "left/camera_info": (CameraInfo, "/left/camera_info"),
                     "right/camera_info": (CameraInfo, "/right/camera_info")}


def _no_traceback(text: str) -> None:
    assert "Traceback" not in text and "rcutils" not in text and "invalid allocator" not in text, text


def _compressed(stamp_ns: int, data: bytes) -> CompressedImage:
    msg = CompressedImage(header=scene.header(stamp_ns), format="rgb8; jpeg compressed bgr8")
    msg.data = data
    return msg


def _good_pair(stamp_ns: int) -> list[CompressedImage]:
    return [_compressed(stamp_ns, encode_compressed(array, "png")[1]) for array in scene.stereo_arrays()]


# -- crafted images through the node -------------------------------------------------------------

@pytest.mark.ros
@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", sorted(IMAGE_CASES))
def test_crafted_image_through_the_node(harness_factory, case):
    data, problem = IMAGE_CASES[case]
    harness = harness_factory(input_topics=COMPRESSED_TOPICS, image_transport="compressed")
    node = harness.node
    stamp = 5 * SECOND
    harness.publish_infos(stamp)
    for k in range(3):   # the same bad left image three times: one warning (throttled), named
        bad_left = _compressed(stamp + k, data)
        harness.publish_pair(stamp + k, bad_left, _good_pair(stamp + k)[1])
    assert harness.spin_until(lambda: len(node.warnings) >= 3, timeout=5), node.warnings
    assert all(re.search(problem, w) for w in node.warnings), list(node.warnings)
    assert "/left/image_rect/compressed" in node.warnings[0]
    assert not harness.received["depth"]
    # Good input afterwards: depth within 1 s.
    good = stamp + SECOND
    harness.publish_infos(good)
    harness.publish_pair(good, *_good_pair(good))
    def arrived():
        return any(stamp_to_ns(m.header.stamp) == good for m in harness.received["depth"])

    assert harness.spin_until(arrived, timeout=1.0), list(node.warnings)


# -- crafted images through ccnext-bag process -----------------------------------------------------

def _bag_with_crafted_left(out: Path, data: bytes, frames: int = 3, bad_frame: int = 1) -> Path:
    """The first `frames` frames of the compressed sample bag, the left image of `bad_frame` crafted."""
    left_topic = "/stereo/left/image_rect/compressed"
    with BagReader(SAMPLE_COMPRESSED) as reader, BagWriter(out) as writer:
        lefts = 0
        for raw in reader.messages():
            if raw.topic == "/stereo/left/depth_gt":
                continue
            payload = raw.data
            if raw.topic == left_topic:
                if lefts == frames:
                    break
                if lefts == bad_frame:
                    msg = deserialize(raw)
                    msg.data = np.frombuffer(data, dtype="uint8")
                    payload = serialize(msg)
                lefts += 1
            writer.write(raw.topic, raw.log_time_ns, payload, raw.msgtype)
    return out


def _bag_cli(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


BAG_CASES = ("jpeg 5000x5000 with junk after APP0", "png with a huge IHDR", "bmp")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("case", BAG_CASES)
def test_crafted_image_through_bag_process(tmp_path, case):
    data, problem = IMAGE_CASES[case]
    bag = _bag_with_crafted_left(tmp_path / "in", data)
    result = _bag_cli("process", str(bag), "-o", str(tmp_path / "out"), "--quiet", "--outputs", "depth")
    _no_traceback(result.stderr)
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and re.search(problem, warnings[0]), result.stderr
    assert result.returncode == 0, result.stderr
    assert "pairs processed: 2 (from 6 images)" in result.stdout      # the frames before and after
    assert "1 unusable messages" in result.stdout
    # The summary names what was written (it used to list disparity and points2 whatever --outputs said).
    assert f"output: {tmp_path / 'out'} (/stereo/depth, /stereo/depth/camera_info)" in result.stdout
    with BagReader(tmp_path / "out") as out:
        assert {t.topic: t.count for t in out.topics}["/stereo/depth"] == 2


# -- a bag that shrinks while it is read -----------------------------------------------------------

_SHRINK = textwrap.dedent("""
    import os, sys
    from ccnext_core.bags import io as bagio
    from ccnext_ros.bag import cli as bag_cli
    source, out = sys.argv[1], sys.argv[2]
    write = bagio.BagWriter.write
    def write_then_truncate(self, topic, *args, **kwargs):
        write(self, topic, *args, **kwargs)
        if topic.endswith("/depth") and os.path.getsize(source) > 2_000_000:
            os.truncate(source, os.path.getsize(source) // 3)   # another process cuts the bag
    bagio.BagWriter.write = write_then_truncate
    sys.exit(bag_cli.main(["process", source, "-o", out, "--quiet", "--outputs", "depth"]))
""")


@pytest.mark.timeout(120)
def test_a_bag_that_shrinks_while_process_reads_it(tmp_path):
    """Deterministic: the input is truncated to a third right after the first depth image is written."""
    source = tmp_path / "copy.mcap"
    source.write_bytes((SAMPLE_RAW / "synthetic_stereo.mcap").read_bytes())
    result = subprocess.run([sys.executable, "-c", _SHRINK, str(source), str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1, (result.returncode, result.stderr)     # old mmap reader: -7 (SIGBUS)
    _no_traceback(result.stderr)
    errors = [line for line in result.stderr.splitlines() if line.startswith(("error:", "warning:"))]
    assert len(errors) == 1 and errors[0].startswith("error:") and "shrank while it was read" in errors[0], \
        result.stderr
    assert str(source) in errors[0]
    # The output is a complete bag (footer, summary, metadata.yaml) with the pairs written before.
    assert (tmp_path / "out" / "metadata.yaml").is_file()
    with BagReader(tmp_path / "out", strict=True) as out:
        depth = {t.topic: t.count for t in out.topics}["/stereo/depth"]
        assert depth >= 1 and len(list(out.messages())) == 2 * depth   # depth + depth/camera_info
        assert not out.verify()


_SHRINK_PLAY = textwrap.dedent("""
    import os, sys
    from rclpy.publisher import Publisher
    from ccnext_ros.bag import cli as bag_cli
    source = sys.argv[1]
    publish = Publisher.publish
    def publish_then_truncate(self, msg):
        publish(self, msg)
        if os.path.getsize(source) > 2_000_000:
            os.truncate(source, os.path.getsize(source) // 3)
    Publisher.publish = publish_then_truncate
    sys.exit(bag_cli.main(["play", source, "--rate", "20"]))
""")


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_a_bag_that_shrinks_while_play_reads_it(tmp_path):
    source = tmp_path / "copy.mcap"
    source.write_bytes((SAMPLE_RAW / "synthetic_stereo.mcap").read_bytes())
    result = subprocess.run([sys.executable, "-c", _SHRINK_PLAY, str(source)], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 1, (result.returncode, result.stderr)     # old mmap reader: -7 (SIGBUS)
    _no_traceback(result.stderr)
    errors = [line for line in result.stderr.splitlines() if line.startswith(("error:", "warning:"))]
    assert len(errors) == 1 and "shrank while it was read" in errors[0], result.stderr


# -- a full disk -----------------------------------------------------------------------------------

_FULL_DISK = textwrap.dedent("""
    import errno, sys
    from ccnext_core.bags import mcap_writer
    from ccnext_ros.bag import cli as bag_cli
    data = mcap_writer.McapWriter._data
    def full_disk(self, chunk):
        if self._offset > 0:    # the magic and header fit; the first chunk does not
            raise OSError(errno.ENOSPC, "No space left on device")
        data(self, chunk)
    mcap_writer.McapWriter._data = full_disk
    sys.exit(bag_cli.main(sys.argv[1:]))
""")


def _check_full_disk(result: subprocess.CompletedProcess, out: Path) -> None:
    _no_traceback(result.stderr)
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.returncode == 1, result.stderr
    assert len(errors) == 1 and "No space left on device" in errors[0], result.stderr
    assert str(out / "out.mcap") in errors[0]          # the path is named


@pytest.mark.timeout(120)
def test_process_on_a_full_disk_names_the_path(tmp_path):
    out = tmp_path / "out"
    args = ["process", str(SAMPLE_COMPRESSED), "-o", str(out), "--quiet", "--outputs", "depth"]
    result = subprocess.run([sys.executable, "-c", _FULL_DISK, *args], capture_output=True, text=True,
                            timeout=120)
    _check_full_disk(result, out)


_PUBLISHER = textwrap.dedent("""
    import rclpy, time
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node("io_fault_talker")
    pub = node.create_publisher(String, "/io_fault_chatter", 10)
    while rclpy.ok():
        pub.publish(String(data="x" * 1000))
        rclpy.spin_once(node, timeout_sec=0.02)
""")


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_record_on_a_full_disk_names_the_path(tmp_path):
    out = tmp_path / "out"
    talker = subprocess.Popen([sys.executable, "-c", _PUBLISHER], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        args = ["record", "-o", str(out), "/io_fault_chatter", "--duration", "20", "--chunk-interval", "0.2"]
        result = subprocess.run([sys.executable, "-c", _FULL_DISK, *args],
                                capture_output=True, text=True, timeout=60)
    finally:
        talker.send_signal(signal.SIGINT)
        talker.wait(10)
    _check_full_disk(result, out)


# -- qos_overrides mistakes at start ---------------------------------------------------------------

QOS_CASES = {
    "a typo in the topic": ("qos_overrides./left/image_rectt.subscription.depth:=3",
                            r"subscribes no topic /left/image_rectt \(did you mean /left/image_rect\?"),
    "depth -1": ("qos_overrides./left/image_rect.subscription.depth:=-1",
                 r"qos_overrides./left/image_rect.subscription: depth = -1 must be an integer >= 1"),
    "an unknown history": ("qos_overrides./right/camera_info.subscription.history:=keep_some",
                           r"history = 'keep_some' is not one of keep_last"),
    "a publisher entry": ("qos_overrides./depth.publisher.depth:=3", r"the node subscribes no topic /depth"),
    "a policy the node does not take": ("qos_overrides./left/image_rect.subscription.durability:=volatile",
                                        r"takes history, depth, reliability overrides, not durability"),
}


def _node(*params: str, timeout: float = 60) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args", "-p", "backend:=sgbm"]
    for param in params:
        args += ["-p", param]
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout)


@pytest.mark.ros
@pytest.mark.timeout(90)
@pytest.mark.parametrize("case", sorted(QOS_CASES))
def test_qos_override_mistakes_refuse_the_start(case):
    param, problem = QOS_CASES[case]
    result = _node(param)
    output = result.stdout + result.stderr
    _no_traceback(output)
    errors = [line for line in output.splitlines() if line.startswith("error:")]
    assert result.returncode == 1, output
    assert len(errors) == 1 and re.search(problem, errors[0]), output


@pytest.mark.ros
@pytest.mark.timeout(90)
def test_good_qos_overrides_start_quietly_and_reliability_is_listed(tmp_path):
    """Launch values are not announced as live changes; reliability is a declared parameter."""
    script = textwrap.dedent("""
        import rclpy, sys
        from rclpy.parameter import Parameter
        from ccnext_ros.depth_node import DepthNode
        rclpy.init()
        node = DepthNode(parameter_overrides=[
            Parameter("backend", value="sgbm"),
            Parameter("qos_overrides./left/image_rect.subscription.depth", value=3),
            Parameter("qos_overrides./right/image_rect.subscription.reliability", value="reliable")])
        names = node.list_parameters(["qos_overrides"], 10).names
        print("declared:", " ".join(sorted(names)))
        left = node.get_parameter("qos_overrides./left/image_rect.subscription.reliability")
        print("left reliability:", left.value)
        print("right reliability:", node.input_reliability["/right/image_rect"])
        print("left auto:", node._inputs["left"].auto is not None)
        node.destroy_node()
        rclpy.shutdown()
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    output = result.stdout + result.stderr
    _no_traceback(output)
    assert result.returncode == 0, output
    assert "parameters set" not in output
    declared = next(line for line in output.splitlines() if line.startswith("declared:")).split()[1:]
    for topic in ("/left/image_rect", "/right/image_rect", "/left/camera_info", "/right/camera_info"):
        for policy in ("depth", "history", "reliability"):
            assert f"qos_overrides.{topic}.subscription.{policy}" in declared
    assert "left reliability: auto" in output       # auto kept: it follows the publishers
    assert "left auto: True" in output
    assert "right reliability: reliable" in output

