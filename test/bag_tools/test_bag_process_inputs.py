"""`ccnext-bag process` with the inputs converters really write: camera_info after its image, no
usable pair at all, raw image topics (info), unknown parameter names."""

from pathlib import Path

import pytest

from ccnext_core.bags.io import BagReader, BagWriter, deserialize, read_images, serialize
from ccnext_ros.bag.cli import main

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
BARE = REPO / "bags" / "synthetic_kitti_bare.mcap"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
INFO_DELAY_NS = 40_000_000   # camera_info written 40 ms after its image (frames are 100 ms apart)


def _rewrite(source: Path, out: Path, change_info=None, info_delay_ns: int = INFO_DELAY_NS) -> None:
    """Copy a bag, writing every camera_info `info_delay_ns` after its log time (and `change_info`d)."""
    with BagReader(source) as reader, BagWriter(out) as writer:
        for t in reader.topics:
            writer.add_topic(t.topic, t.msgtype)
        for raw in reader.messages():
            log_time, data = raw.log_time_ns, raw.data
            if raw.msgtype == "sensor_msgs/msg/CameraInfo":
                log_time += info_delay_ns
                if change_info is not None:
                    msg = deserialize(raw)
                    change_info(msg)
                    data = serialize(msg)
            writer.write(raw.topic, log_time, data)


def _file_order(bag: Path) -> list[str]:
    with BagReader(bag) as reader:
        return [raw.topic for raw in reader.messages()]


@pytest.mark.parametrize("delay_ns", [INFO_DELAY_NS, 10 * 1_000_000_000])  # just after / all at the end
def test_camera_info_after_its_image_loses_no_pair(tmp_path, capsys, delay_ns):
    bag = tmp_path / "late_infos"
    _rewrite(SAMPLE, bag, info_delay_ns=delay_ns)
    order = _file_order(bag)
    assert order.index("/stereo/left/camera_info") > order.index("/stereo/right/image_rect")  # really late
    if delay_ns > INFO_DELAY_NS:
        assert order.index("/stereo/left/camera_info") > len(order) - 41
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--params-file", str(PARAMS), "--outputs", "depth",
                 "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "pairs processed: 20 (from 40 images)" in captured.out
    assert "no camera_info" not in captured.err and "warning" not in captured.err
    depth = read_images(out, "/stereo/depth")
    assert sorted(depth) == sorted(read_images(SAMPLE, "/stereo/left/depth_gt"))


def test_kitti_layout_with_late_camera_info_and_approximate_sync(tmp_path, capsys):
    bag = tmp_path / "late_kitti"
    _rewrite(BARE, bag, info_delay_ns=5_000_000)
    assert main(["process", str(bag), "-o", str(tmp_path / "out"), "--params-file", str(PARAMS),
                 "--approximate-sync", "--outputs", "depth", "--quiet"]) == 0
    assert "pairs processed: 8 (from 16 images)" in capsys.readouterr().out


def test_no_pair_processed_is_an_error(tmp_path, capsys):
    def wrong_size(msg):
        msg.width = 100

    bag = tmp_path / "bad_infos"
    _rewrite(SAMPLE, bag, wrong_size, info_delay_ns=0)
    code = main(["process", str(bag), "-o", str(tmp_path / "out"), "--params-file", str(PARAMS),
                 "--outputs", "depth", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("error: no stereo pair was processed from 40 images")
    assert "camera_info is 100x" in "\n".join(err)  # the cause, in the warnings above it


def test_unknown_parameter_suggests_the_closest_name(tmp_path, capsys):
    code = main(["process", str(SAMPLE), "-o", str(tmp_path / "out"), "--param", "sync_sloop=0.1", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    # a user mistake: exit 2 (bags/README.md, exit codes)
    assert code == 2 and err == ["error: unknown parameter: 'sync_sloop' (did you mean 'sync_slop'?)"]


@pytest.mark.parametrize(("bag", "noted"), [(BARE, True), (SAMPLE, False)])
def test_info_says_image_raw_must_be_rectified(capsys, bag, noted):
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert ("needs rectified images" in out and "rectify:=true" in out) is noted
