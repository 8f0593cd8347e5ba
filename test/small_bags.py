"""Small stereo bags written in a few milliseconds, for damage and recovery tests."""

from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import StoragePlugin

from ccnext_core.bags.io import TYPESTORE, BagReader, BagWriter, camera_info_msg, image_msg, serialize
from ccnext_core.scenes.sample import SceneConfig, camera_infos

SMALL = SceneConfig(width=16, height=8, fx=20.0, fy=20.0, cx=7.5, cy=3.5)
TOPICS = ("/stereo/left/camera_info", "/stereo/right/camera_info", "/stereo/left/image_rect",
          "/stereo/right/image_rect")
STAMP0 = 1_000_000_000


def frame_messages(frames: int, config: SceneConfig = SMALL) -> list[tuple[str, int, bytes, str]]:
    """(topic, log time, CDR bytes, msgtype) of ``frames`` stereo frames of random texture."""
    rng = np.random.default_rng(7)
    left_info, right_info = camera_infos(config, frame_ids=("left", "right"))
    shape = (config.height, config.width, 3)
    out = []
    for i in range(frames):
        stamp = STAMP0 + i * 100_000_000
        left = rng.integers(0, 256, shape, dtype=np.uint8)
        right = np.roll(left, -4, axis=1)  # 4 px disparity everywhere but the wrapped border
        msgs = (camera_info_msg(left_info, stamp), camera_info_msg(right_info, stamp),
                image_msg(left, "rgb8", stamp, "left"), image_msg(right, "rgb8", stamp, "right"))
        for k, (topic, msg) in enumerate(zip(TOPICS, msgs, strict=True)):
            out.append((topic, stamp + k * 1000, serialize(msg), msg.__msgtype__))
    return out


def write_mcap_bag(path: Path, frames: int = 10, config: SceneConfig = SMALL) -> Path:
    """rosbag2 MCAP bag, one chunk per frame (the layout of the sample bags)."""
    with BagWriter(path) as bag:
        for n, (topic, log_time, data, msgtype) in enumerate(frame_messages(frames, config)):
            bag.write(topic, log_time, data, msgtype)
            if n % len(TOPICS) == len(TOPICS) - 1:
                bag.flush()
    return path


def write_sqlite_bag(path: Path, frames: int = 10) -> Path:
    """rosbag2 sqlite3 bag (rosbags' writer, as ROS 2 Humble and older record by default)."""
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3)
    writer.open()
    connections = {}
    for topic, log_time, data, msgtype in frame_messages(frames):
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        writer.write(connections[topic], log_time, data)
    writer.close()
    return path


def read_all(path: Path, strict: bool = False) -> tuple[list[tuple[str, int, bytes]], list]:
    """Every message as (topic, log time, data) and the damage found."""
    with BagReader(path, strict=strict) as reader:
        messages = [(m.topic, m.log_time_ns, m.data) for m in reader.messages()]
        return messages, list(reader.damage_found)
