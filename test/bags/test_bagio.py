"""ccnext_core.bags.io: reading rosbag2 dirs / bare mcap / sqlite3, writing, damage and topic errors."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin

from ccnext_core.bags.io import (
    TYPESTORE,
    BagReader,
    BagWriter,
    camera_info_from_msg,
    camera_info_msg,
    deserialize,
    detect_stereo_topics,
    image_from_msg,
    image_msg,
    iter_stereo_frames,
    read_images,
)
from ccnext_core.errors import BagError
from ccnext_core.scenes.sample import SceneConfig, camera_infos
from ccnext_core.stereo.geometry import StereoCamera

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
BARE = REPO / "bags" / "synthetic_kitti_bare.mcap"


def _truncated_copy(tmp_path: Path, fraction: float) -> Path:
    bag = tmp_path / "truncated"
    shutil.copytree(SAMPLE, bag)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * fraction)])
    return bag


def test_sample_bag_topics_and_stereo_rig():
    with BagReader(SAMPLE) as reader:
        counts = {t.topic: t.count for t in reader.topics}
        assert counts == dict.fromkeys(["/stereo/left/camera_info", "/stereo/left/depth_gt",
                                        "/stereo/left/image_rect", "/stereo/right/camera_info",
                                        "/stereo/right/image_rect"], 20)
        rig = detect_stereo_topics(reader)
        assert (rig.left_image, rig.right_info, rig.depth) == (
            "/stereo/left/image_rect", "/stereo/right/camera_info", "/stereo/left/depth_gt")
        stamps = [m.log_time_ns for m in reader.messages()]
        assert stamps == sorted(stamps) and len(stamps) == 100


def test_iter_stereo_frames_decodes_images_calibration_and_ground_truth():
    frames = list(iter_stereo_frames(SAMPLE))
    assert len(frames) == 20
    left, right, left_info, right_info, stamp, depth = frames[4]
    assert left.shape == right.shape == (192, 640, 3) and left.dtype == np.uint8
    assert depth.shape == (192, 640) and depth.dtype == np.float32 and 2.0 < np.nanmin(depth)
    assert StereoCamera.from_camera_infos(left_info, right_info).baseline == pytest.approx(0.54)
    assert stamp == frames[0].stamp_ns + 400_000_000


def test_bare_mcap_needs_approximate_sync_and_has_kitti_left_offset():
    assert list(iter_stereo_frames(BARE)) == []  # per-camera stamps never match exactly
    frames = list(iter_stereo_frames(BARE, approximate=True, slop_s=0.01))
    assert len(frames) == 8 and frames[0].depth is None
    camera = StereoCamera.from_camera_infos(frames[0].left_info, frames[0].right_info)
    assert frames[0].left_info.p[0, 3] != 0 and camera.baseline == pytest.approx(0.54)


def test_write_then_read_round_trip(tmp_path):
    left_info, _ = camera_infos(SceneConfig(width=8, height=4))
    image = np.arange(4 * 8 * 3, dtype=np.uint8).reshape(4, 8, 3)
    with BagWriter(tmp_path / "out") as bag:
        bag.write_msg("/cam/image", 5, image_msg(image, "rgb8", 123_456_789_000, "cam"))
        bag.write_msg("/cam/camera_info", 6, camera_info_msg(left_info, 123_456_789_000))
    assert (tmp_path / "out" / "metadata.yaml").exists()
    with BagReader(tmp_path / "out") as reader:
        messages = list(reader.messages())
        assert [(m.topic, m.log_time_ns) for m in messages] == [("/cam/image", 5), ("/cam/camera_info", 6)]
        assert np.array_equal(image_from_msg(deserialize(messages[0])), image)
        assert camera_info_from_msg(deserialize(messages[1])) == left_info
    with pytest.raises(BagError, match="exists already"):
        BagWriter(tmp_path / "out")


def test_sqlite3_bag_is_read(tmp_path):
    path = tmp_path / "sql"
    image = np.full((2, 3), 7, dtype=np.uint8)
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3)
    writer.open()
    connection = writer.add_connection("/img", "sensor_msgs/msg/Image", typestore=TYPESTORE)
    msg = image_msg(image, "mono8", 1, "f")
    writer.write(connection, 42, TYPESTORE.serialize_cdr(msg, msg.__msgtype__))
    writer.close()
    images = read_images(path, "/img")
    assert list(images) == [1] and np.array_equal(images[1], image)


def test_truncated_bag_yields_every_complete_chunk_and_reports_the_cut(tmp_path):
    bag = _truncated_copy(tmp_path, 0.6)
    with BagReader(bag) as reader:
        read = list(reader.messages())
        assert reader.damage is not None and "truncated" in reader.damage
        assert str(next(bag.glob("*.mcap"))) in reader.damage
    assert len(read) % 5 == 0 and 50 <= len(read) < 100  # whole frames: one chunk per frame
    assert [m.log_time_ns for m in read] == sorted(m.log_time_ns for m in read)


def test_truncated_bare_mcap_without_metadata(tmp_path):
    bare = tmp_path / "cut.mcap"
    data = BARE.read_bytes()
    bare.write_bytes(data[: len(data) // 2])
    with BagReader(bare) as reader:
        assert sum(t.count for t in reader.topics) > 0
        assert 0 < len(list(reader.messages())) < 32
        assert reader.damage_found and all(d.path == bare for d in reader.damage_found)


@pytest.mark.parametrize("content", [b"", b"not a bag at all" * 10])
def test_corrupt_or_empty_file_is_a_bag_error(tmp_path, content):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(BagError, match="bad.mcap"):
        BagReader(path)


def test_missing_bag_and_missing_topic_errors(tmp_path):
    with pytest.raises(BagError, match="no such bag"):
        BagReader(tmp_path / "nope")
    with pytest.raises(BagError, match=r"/nope/image not in the bag; image topics: .*/stereo/left/image_rect"
                                       r".*camera_info topics: .*/stereo/left/camera_info"):
        list(iter_stereo_frames(SAMPLE, "/nope/image", "/stereo/right/image_rect", "/stereo/left/camera_info",
                                "/stereo/right/camera_info"))


def test_no_stereo_rig_lists_topics(tmp_path):
    with BagWriter(tmp_path / "mono") as bag:
        bag.write_msg("/cam/image", 1, image_msg(np.zeros((2, 2), np.uint8), "mono8", 1, "cam"))
    with pytest.raises(BagError, match="no stereo pair found.*image topics: /cam/image"):
        detect_stereo_topics(tmp_path / "mono")


def test_interrupted_recording_without_metadata_is_read(tmp_path):
    bag = _truncated_copy(tmp_path, 0.5)
    (bag / "metadata.yaml").unlink()
    with BagReader(bag) as reader:
        assert reader.damage is not None
        assert {t.topic for t in reader.topics} >= {"/stereo/left/image_rect", "/stereo/left/camera_info"}
        assert 40 <= len(list(reader.messages())) < 100


def test_corrupt_chunk_of_a_crc_checked_mcap_is_skipped_and_reading_goes_on(tmp_path):
    bare = tmp_path / "flipped.mcap"
    data = bytearray(BARE.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    bare.write_bytes(bytes(data))
    with BagReader(bare) as reader:
        read = list(reader.messages())
        assert [d.path for d in reader.damage_found] == [bare]
        damage = reader.damage_found[0]
    assert damage.start <= middle < damage.end and damage.messages_lost
    assert 16 < len(read) < 32
    expected = r"flipped.mcap: skipped chunk"
    with BagReader(bare, strict=True) as reader, pytest.raises(BagError, match=expected):
        list(reader.messages())


def test_sample_bags_verify_clean():
    for bag in (SAMPLE, BARE):
        with BagReader(bag) as reader:
            assert reader.verify() == []
