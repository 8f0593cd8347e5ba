"""End to end: `ccnext-bag play` -> depth_node (sgbm) -> `ccnext-bag record`, separate processes.

DDS stays on this machine (conftest.py's environment is inherited by every subprocess).
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ccnext_core.bags.io import BagReader, read_images
from ccnext_core.evaluation.metrics import depth_metrics
from ccnext_ros.bag.process import process_bag
from ccnext_ros.params import load_params_file
from ccnext_ros.processor import OutputSelection

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
INPUTS = ["/stereo/left/image_rect", "/stereo/right/image_rect", "/stereo/left/camera_info",
          "/stereo/right/camera_info"]


def _start(tmp_path: Path, name: str, *args: str) -> subprocess.Popen:
    log = (tmp_path / f"{name}.log").open("w")
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                            env=_env())


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1")


def _stop(process: subprocess.Popen, timeout: float = 20.0) -> int:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            return process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


def _node_and_recorder(tmp_path: Path, out: Path, *node_args: str):
    node = _start(tmp_path, "node", "-m", "ccnext_ros.depth_node", "--ros-args", "-r", "__ns:=/stereo",
                  "--params-file", str(PARAMS), *node_args)
    recorder = _start(tmp_path, "record", "-m", "ccnext_ros.bag.cli", "record", "-o", str(out),
                      "/stereo/depth")
    return node, recorder


def _wait_for_graph(ros_context, node: subprocess.Popen, timeout: float = 60.0,
                    input_topic: str = INPUTS[0]) -> None:
    """Until depth_node subscribes its inputs and the recorder subscribes /stereo/depth."""
    import rclpy

    probe = rclpy.create_node("replay_probe", context=ros_context)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert node.poll() is None, "depth_node exited early"
            if probe.count_subscribers(input_topic) and probe.count_subscribers("/stereo/depth"):
                # Seeing the recorder's subscription in the graph does not mean depth_node's
                # publisher has matched it yet (the node computes nothing without subscribers).
                time.sleep(1.0)
                return
            time.sleep(0.2)
        raise AssertionError("depth_node / recorder did not come up")
    finally:
        probe.destroy_node()


def _play_into_node(tmp_path: Path, node: subprocess.Popen, bag: Path, topics: list[str],
                    messages: int) -> None:
    # quarter speed (8 s for the 2 s bag): the node must keep up with every pair for the accuracy
    # check on 2 shared cores (at half speed a loaded CI machine dropped 5 of 20 as "newer arrived")
    play = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "play", str(bag), "--rate", "0.25",
                           "--topics", *topics, "--wait-for-subscribers", "10", "--delay", "1"],
                          cwd=REPO, capture_output=True, text=True, timeout=120, env=_env())
    (tmp_path / "play.log").write_text(play.stderr)
    assert play.returncode == 0, play.stderr
    assert f"published {messages} messages" in play.stderr
    time.sleep(2.0)  # the last pair's depth
    assert node.poll() is None


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _stereo_metrics(depths: dict, truth: dict) -> dict:
    gt_all, pred_all = [], []
    for stamp, pred in depths.items():
        gt = truth[stamp]
        both = np.isfinite(gt) & np.isfinite(pred) & (pred > 0)
        gt_all.append(gt[both])
        pred_all.append(pred[both])
    return depth_metrics(np.concatenate(gt_all), np.concatenate(pred_all))


def test_play_node_record_matches_ground_truth_and_offline_process(tmp_path, ros_context):
    recorded = tmp_path / "recorded"
    # Reliable image subscriptions: with the default best-effort ones, Fast DDS's 512 KB default
    # shared-memory segment drops some of these 368 KB images when several are in flight.
    node, recorder = _node_and_recorder(tmp_path, recorded, "-p", "image_qos_reliability:=reliable")
    try:
        _wait_for_graph(ros_context, node)
        _play_into_node(tmp_path, node, SAMPLE, INPUTS, 80)
    finally:
        assert _stop(recorder) == 130, (tmp_path / "record.log").read_text()
        _stop(node)

    # an interrupted record leaves a complete bag
    with BagReader(recorded) as reader:
        assert reader.damage is None
    live = read_images(recorded, "/stereo/depth")
    truth = read_images(SAMPLE, "/stereo/left/depth_gt")
    missing = sorted((s - min(truth)) // 100_000_000 for s in set(truth) - set(live))
    assert len(live) >= 0.9 * len(truth), (missing, (tmp_path / "node.log").read_text()[-3000:])
    metrics = _stereo_metrics(live, truth)
    print(f"live depth for {len(live)}/{len(truth)} pairs: AbsRel {metrics['abs_rel']:.4f}, "
          f"delta<1.25 {metrics['a1']:.4f}")
    assert metrics["abs_rel"] <= 0.05 and metrics["a1"] >= 0.95, metrics

    offline = tmp_path / "offline"
    summary = process_bag(SAMPLE, offline, load_params_file(PARAMS),
                          outputs=OutputSelection(True, False, False), progress=False)
    assert summary.pairs == len(truth)
    processed = read_images(offline, "/stereo/depth")
    for stamp, depth in live.items():
        assert np.allclose(depth, processed[stamp], rtol=0, atol=1e-6, equal_nan=True)


RATE = 10   # fast playback: the bag's 10 pairs/s played 10x


def test_fast_playback_drops_pairs_and_memory_stays_flat(tmp_path, ros_context):
    recorded = tmp_path / "recorded"
    node, recorder = _node_and_recorder(tmp_path, recorded, "-p", "status_period_s:=1.0")
    play = None
    try:
        _wait_for_graph(ros_context, node)
        # 10x the bag's 10 Hz: more pairs than the node computes (it kept up with 5x once it no longer
        # waited for late camera_infos, issue 24), so newest-pair-only must drop
        play = _start(tmp_path, "play", "-m", "ccnext_ros.bag.cli", "play", str(SAMPLE), "--rate", str(RATE),
                      "--loop", "--topics", *INPUTS)
        samples = []
        start = time.monotonic()
        while time.monotonic() - start < 9.0:
            samples.append((time.monotonic() - start, _rss_mb(node.pid)))
            time.sleep(0.25)
        assert node.poll() is None, "depth_node died under fast playback"
        assert _stop(play) == 130
        time.sleep(1.5)  # one more status line
    finally:
        if play is not None:
            _stop(play)
        assert _stop(recorder) == 130
        _stop(node)

    early = np.median([rss for t, rss in samples if 2.0 <= t < 4.0])
    late = max(rss for t, rss in samples if t >= 6.0)
    print(f"node RSS {early:.0f} MB at 2-4 s, at most {late:.0f} MB after 6 s")
    assert late - early < 40.0, samples
    log = (tmp_path / "node.log").read_text()
    dropped = [int(n) for n in re.findall(r"dropped (\d+) pairs", log)]
    assert dropped and max(dropped) > 0, log[-2000:]
    with BagReader(recorded) as reader:
        assert reader.damage is None
        count = {t.topic: t.count for t in reader.topics}["/stereo/depth"]
    offered = 9.0 * RATE * 10  # seconds x rate x 10 pairs/s in the bag
    print(f"rate {RATE}: {count} depth images recorded for {offered:.0f} pairs offered; node reported up to "
          f"{max(dropped)} dropped pairs")
    assert 5 <= count < 0.9 * offered


def test_play_remap_and_clock_are_recorded_bit_for_bit(tmp_path, ros_context):
    recorded = tmp_path / "copy"
    recorder = _start(tmp_path, "record", "-m", "ccnext_ros.bag.cli", "record", "-o", str(recorded),
                      "/copy/left", "/clock")
    try:
        play = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "play", str(SAMPLE), "--rate", "4",
                               "--topics", "/stereo/left/camera_info", "--remap",
                               "/stereo/left/camera_info:=/copy/left", "--clock",
                               "--wait-for-subscribers", "30", "--delay", "1"],
                              cwd=REPO, capture_output=True, text=True, timeout=120, env=_env())
        assert play.returncode == 0, play.stderr
        time.sleep(1.0)
    finally:
        assert _stop(recorder) == 130, (tmp_path / "record.log").read_text()
    with BagReader(SAMPLE) as reader:
        original = [m.data for m in reader.messages(["/stereo/left/camera_info"])]
        start, end = reader.start_ns, reader.end_ns
    with BagReader(recorded) as reader:
        copied = [m.data for m in reader.messages(["/copy/left"])]
        clock = [m.data for m in reader.messages(["/clock"])] if reader.topic_type("/clock") else []
    # reliable publisher -> reliable recorder: nothing lost, bytes unchanged up to the 0-3 bytes of
    # final CDR alignment padding that DDS adds (rosbags serializes without them)
    logs = (play.stderr, (tmp_path / "record.log").read_text())
    assert len(copied) == len(original), logs
    assert all(c[:len(o)] == o and 0 <= len(c) - len(o) < 4 for c, o in zip(copied, original, strict=True))
    assert clock, ("no /clock recorded", logs)
    from ccnext_core.bags.io import RawMessage, deserialize

    times = [deserialize(RawMessage("/clock", "rosgraph_msgs/msg/Clock", 0, c)).clock for c in clock]
    assert all(start <= t.sec * 1_000_000_000 + t.nanosec <= end for t in times)


def test_play_errors_are_one_line(tmp_path):
    for args, text in ((["--topics", "/nope"], "/nope not in the bag"),
                       (["--remap", "nonsense"], "remap must look like FROM:=TO")):
        result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "play", str(SAMPLE), *args],
                                cwd=REPO, capture_output=True, text=True, timeout=60)
        assert result.returncode == 2
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0]


def test_record_duration_without_publishers_leaves_an_empty_valid_bag(tmp_path):
    out = tmp_path / "empty"
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "record", "-o", str(out), "/nobody",
                             "--duration", "1.5"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "recorded 0 messages" in result.stderr
    with BagReader(out) as reader:
        assert reader.topics == [] and reader.damage is None
    again = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "record", "-o", str(out), "/nobody"],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2
    assert again.stderr.strip() == f"error: {out}: output exists already, not overwriting"


COMPRESSED = REPO / "bags" / "synthetic_stereo_compressed"


def test_compressed_images_pass_through_play_and_record_a_relative_topic(tmp_path):
    """play publishes CompressedImage as CompressedImage; record resolves a relative name against /."""
    recorded = tmp_path / "copy"
    topic = "/stereo/left/image_rect/compressed"
    recorder = _start(tmp_path, "record", "-m", "ccnext_ros.bag.cli", "record", "-o", str(recorded),
                      topic.lstrip("/"))
    try:
        play = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "play", str(COMPRESSED), "--rate",
                               "2", "--topics", topic, "--wait-for-subscribers", "30", "--delay", "1"],
                              cwd=REPO, capture_output=True, text=True, timeout=120, env=_env())
        assert play.returncode == 0, play.stderr
        assert "published 6 messages" in play.stderr
        time.sleep(1.0)
    finally:
        assert _stop(recorder) == 130, (tmp_path / "record.log").read_text()
    log = (tmp_path / "record.log").read_text()
    assert f"note: relative topic {topic.lstrip('/')} resolves to {topic}" in log
    with BagReader(COMPRESSED) as reader:
        original = [m.data for m in reader.messages([topic])]
    with BagReader(recorded) as reader:
        assert reader.topic_type(topic) == "sensor_msgs/msg/CompressedImage"
        copied = [m.data for m in reader.messages([topic])]
    assert len(copied) == len(original) == 6, log
    assert all(c[:len(o)] == o and 0 <= len(c) - len(o) < 4 for c, o in zip(copied, original, strict=True))


@pytest.mark.parametrize("stream_ended", [False, True])
def test_killed_recorder_loses_at_most_a_chunk_interval_and_reindex_restores_the_bag(tmp_path, stream_ended):
    """SIGKILL while messages arrive (10/s), or a second after the last one (nothing may be lost)."""
    from rosbags.rosbag2 import Reader

    recorded = tmp_path / "killed"
    topic = "/stereo/left/camera_info"
    recorder = _start(tmp_path, "record", "-m", "ccnext_ros.bag.cli", "record", "-o", str(recorded), topic,
                      "--chunk-interval", "0.5")
    play = _start(tmp_path, "play", "-m", "ccnext_ros.bag.cli", "play", str(SAMPLE), "--topics", topic,
                  "--wait-for-subscribers", "30", *([] if stream_ended else ["--loop"]))
    try:
        deadline = time.monotonic() + 60
        while "recording " + topic not in (tmp_path / "record.log").read_text():
            assert time.monotonic() < deadline and recorder.poll() is None, "recorder did not start"
            time.sleep(0.1)
        if stream_ended:
            assert play.wait(60) == 0
            time.sleep(1.0)  # two chunk intervals without a message
        else:
            time.sleep(3.0)
        recorder.kill()
        killed_ns = time.time_ns()
        recorder.wait()
    finally:
        _stop(play)
        _stop(recorder)
    assert not (recorded / "metadata.yaml").exists()  # the writer died before closing
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "reindex", str(recorded)],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    with Reader(recorded) as reader:  # rosbags' indexed reader opens it again
        times = [timestamp for _, timestamp, _ in reader.messages()]
    print(f"killed recorder: {len(times)} messages recovered, the last received "
          f"{(killed_ns - max(times)) / 1e9:.3f} s before the kill")
    if stream_ended:
        assert len(times) == 20  # reliable player -> reliable recorder: the whole bag, all on disk
    else:
        assert len(times) >= 10
        # everything received up to one chunk interval (+ a message gap and scheduling slack) was on disk
        assert (killed_ns - max(times)) / 1e9 < 0.5 + 0.1 + 0.4, (killed_ns - max(times)) / 1e9


def test_compressed_bag_play_node_record_matches_offline_process(tmp_path, ros_context):
    """play publishes CompressedImage, depth_node reads it with image_transport compressed."""
    recorded = tmp_path / "recorded"
    images = ["/stereo/left/image_rect/compressed", "/stereo/right/image_rect/compressed"]
    node, recorder = _node_and_recorder(tmp_path, recorded, "-p", "image_qos_reliability:=reliable",
                                        "-p", "image_transport:=compressed")
    try:
        _wait_for_graph(ros_context, node, input_topic=images[0])
        _play_into_node(tmp_path, node, COMPRESSED, images + INPUTS[2:], 24)
    finally:
        assert _stop(recorder) == 130, (tmp_path / "record.log").read_text()
        _stop(node)
    live = read_images(recorded, "/stereo/depth")
    assert len(live) >= 5, (tmp_path / "node.log").read_text()[-3000:]
    offline = tmp_path / "offline"
    summary = process_bag(COMPRESSED, offline, load_params_file(PARAMS),
                          outputs=OutputSelection(True, False, False), progress=False)
    assert summary.pairs == 6
    processed = read_images(offline, "/stereo/depth")
    for stamp, depth in live.items():
        assert np.allclose(depth, processed[stamp], rtol=0, atol=1e-6, equal_nan=True)


@pytest.mark.parametrize("strict", [False, True])
def test_play_skips_a_damaged_chunk_with_a_warning(tmp_path, strict):
    bag = tmp_path / "flipped"
    shutil.copytree(SAMPLE, bag)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the chunk of one frame
    mcap.write_bytes(bytes(data))
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "play", str(bag), "--rate", "10",
                             "--topics", "/stereo/left/camera_info", *(["--strict"] if strict else [])],
                            cwd=REPO, capture_output=True, text=True, timeout=60, env=_env())
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error: "), result.stderr
    if strict:
        assert "strict: stopping at the first damage" in lines[-1]
    else:
        assert sum(line.startswith("warning: skipped chunk at bytes") for line in lines) == 1, lines
        assert "published 19 messages" in result.stderr  # every message of the 19 intact frames
        assert lines[-1].startswith(f"error: {bag}: skipped 1 damaged piece")
