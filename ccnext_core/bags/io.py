"""Reading and writing ROS 2 bags without a ROS runtime, damage-tolerant and CRC-checked.

Accepted inputs: a rosbag2 directory (metadata.yaml + MCAP or sqlite3 storage), a bare ``.mcap``
file without metadata.yaml (kitti2mcap, Foxglove, mcap-ros2-support) or a ``.db3`` file. MCAP files
are read by ``ccnext_core.bags.mcap_reader`` (every chunk's CRC checked before a message of it is handed
out; a damaged or truncated chunk is skipped and reading goes on with the next intact one),
sqlite3 files by ``ccnext_core.bags.sqlite``. What was skipped is listed in
``BagReader.damage_found`` (``Damage``: file, byte range, log-time range, reason); ``strict``
readers raise ``BagError`` at the first damage instead. ``reindex_bag`` (``ccnext_core.bags.reindex``)
rebuilds the summary and metadata.yaml of a bag whose writer died.

Messages travel as raw CDR bytes (``RawMessage``); ``deserialize`` turns them into rosbags message
objects, whose fields match rclpy's (``image_from_msg``, ``camera_info_from_msg`` work on both).
Output bags are rosbag2 MCAP directories (metadata.yaml version 8, as ROS 2 Jazzy writes) with
zstd chunk compression and CRCs (``ccnext_core.bags.mcap_writer``), readable by ``ros2 bag``.
"""

from __future__ import annotations

import bisect
import contextlib
import heapq
import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from rosbags.serde.errors import SerdeError
from rosbags.typesys import Stores, get_typestore

from ccnext_core.errors import BagError
from ccnext_core.paths import check_file_or_directory, check_not_symlink
from ccnext_core.stereo.geometry import CameraInfoData
from ccnext_core.stereo.image_encoding import (
    decode_image,
    encode_compressed,
    encode_image,
    image_message_to_rgb8,
)
from ccnext_core.stereo.sync import StereoSynchronizer

from .damage import Damage
from .mcap_reader import McapFile
from .mcap_writer import McapWriter
from .metadata import FileRecord, TopicRecord, listed_files, metadata_yaml, write_metadata
from .reindex import reindex_bag as reindex_bag  # re-exported
from .sqlite import SqliteFile

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)  # what a stereo rig's image topics may carry


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: name, message type (``pkg/msg/Type``), message count."""

    topic: str
    msgtype: str
    count: int


@dataclass(frozen=True)
class RawMessage:
    """One serialized message; ``log_time_ns`` is the bag's receive time, not the header stamp."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclass(frozen=True)
class StereoTopics:
    """Topic names of one stereo rig in a bag; ``depth`` is an optional ground-truth depth image."""

    left_image: str
    right_image: str
    left_info: str
    right_info: str
    depth: str | None = None


class BagStereoFrame(NamedTuple):
    """One synchronised stereo pair read from a bag.

    left, right: (H, W, 3) uint8 RGB. left_info, right_info: the latest CameraInfo of each side.
    stamp_ns: header stamp of the left image. depth: (H, W) float32 metres (NaN invalid) from the
    ground-truth topic (32FC1 metres or 16UC1 millimetres) when there is one, else None.
    """

    left: np.ndarray
    right: np.ndarray
    left_info: CameraInfoData
    right_info: CameraInfoData
    stamp_ns: int
    depth: np.ndarray | None


# ---------------------------------------------------------------------------------------------
# Reader

def _storage_files(path: Path) -> list[Path]:
    """The storage files of a bag: the file itself, or a directory's files (metadata.yaml order)."""
    if path.is_file():
        return [path]
    listed = listed_files(path)
    if listed is not None and all((path / name).is_file() for name in listed):
        # each file once: a metadata.yaml naming one 10000 times would multiply its messages (and open
        # descriptors) 10000-fold
        return [path / name for name in dict.fromkeys(listed)]
    found = [f for f in path.iterdir() if f.suffix in (".mcap", ".db3")]
    return sorted(found, key=lambda f: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", f.name)])


class BagReader:
    """Read-only, damage-tolerant view of one bag; use as a context manager or call ``close``.

    Raises ``BagError`` (naming the path) when the bag is missing or cannot be opened at all.
    Damage (a chunk failing its CRC, a truncated file, a corrupt sqlite page) is skipped: reading
    goes on with the next intact piece and each skipped piece is appended to ``damage_found``
    (a ``Damage``) when it is met, at opening (scan of a file without usable summary) or while
    ``messages`` iterates. No message of a damaged piece is ever yielded. ``strict``: raise
    ``BagError`` at the first damage instead.
    """

    def __init__(self, path: str | Path, strict: bool = False) -> None:
        self.path = Path(path)
        self.strict = strict
        self.damage_found: list[Damage] = []
        self._files: list[McapFile | SqliteFile] = []
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag (expected a rosbag2 directory or a .mcap/.db3 file)")
        # a FIFO, socket or device named as the bag: one error at once, never a blocked read
        check_file_or_directory(self.path, "bag", BagError)
        if self.path.is_file() and self.path.suffix not in (".mcap", ".db3"):
            raise BagError(f"{self.path}: not a bag (expected a .mcap or .db3 file or a rosbag2 directory)")
        files = _storage_files(self.path)
        if not files:
            raise BagError(f"{self.path}: not a bag (no metadata.yaml and no .mcap/.db3 file in it)")
        try:
            for file in files:
                if file.suffix == ".mcap":
                    self._files.append(McapFile(file, self._report))
                elif file.suffix == ".db3":
                    self._files.append(SqliteFile(file, self._report))
                else:
                    raise BagError(f"{file}: unsupported storage file (expected .mcap or .db3; "
                                   "file-compressed bags are not supported)")
        except OSError as err:
            self.close()
            raise BagError(f"{self.path}: cannot read bag: {err}") from err
        except BagError:
            self.close()
            raise
        self._topics = self._topic_table()

    def _report(self, damage: Damage) -> None:
        if self.strict:
            raise BagError(f"{damage.path}: {damage.describe()} (strict: stopping at the first damage)")
        self.damage_found.append(damage)

    def _topic_table(self) -> dict[str, list[tuple[int, int, str, int]]]:
        """topic -> [(file number, channel/topic id, msgtype, count)]."""
        table: dict[str, list[tuple[int, int, str, int]]] = {}
        for number, file in enumerate(self._files):
            if isinstance(file, McapFile):
                for cid, channel in file.channels.items():
                    schema = file.schemas.get(channel.schema_id)
                    table.setdefault(channel.topic, []).append(
                        (number, cid, schema.name if schema else "", (file.counts or {}).get(cid, 0)))
            else:
                for tid, (name, msgtype) in file.topics.items():
                    table.setdefault(name, []).append((number, tid, msgtype, file.counts.get(tid, 0)))
        return table

    @property
    def damage(self) -> str | None:
        """One line summing up ``damage_found`` (None while nothing was found)."""
        if not self.damage_found:
            return None
        text = "; ".join(f"{d.path}: {d.describe()}" for d in self.damage_found[:3])
        more = len(self.damage_found) - 3
        return text + (f"; and {more} more" if more > 0 else "")

    @property
    def lost_messages(self) -> bool:
        """Whether a piece with messages in it was skipped (recovered damage does not count)."""
        return any(d.messages_lost for d in self.damage_found)

    def verify(self) -> list[Damage]:
        """Check every chunk of every file (CRCs, decompression, record lengths) without deserializing.

        Returns everything found so far (``damage_found``, now complete) plus one "unchecked" entry
        per chunk written without a CRC (rosbags, older versions of this project), which is read
        but cannot be verified.
        """
        unchecked = []
        for file in self._files:
            if isinstance(file, McapFile):
                unchecked.extend(file.verify())
            else:
                file.verify()
        return list(self.damage_found) + unchecked

    @property
    def topics(self) -> list[TopicInfo]:
        """Topics sorted by name (counts as the bag's index states them)."""
        return [TopicInfo(name, next((t for _, _, t, _ in rows if t), ""), sum(r[3] for r in rows))
                for name, rows in sorted(self._topics.items())]

    @property
    def start_ns(self) -> int:
        """Log time of the first message, ns (0 for an empty bag)."""
        return min((f.start_ns for f in self._files if f.start_ns is not None), default=0)

    @property
    def end_ns(self) -> int:
        """Log time of the last message, ns."""
        return max((f.end_ns for f in self._files if f.end_ns is not None), default=0)

    @property
    def message_count(self) -> int:
        return sum(info.count for info in self.topics)

    def topic_type(self, topic: str) -> str | None:
        """Message type of ``topic``, None if the bag does not have it."""
        return next((info.msgtype for info in self.topics if info.topic == topic), None)

    def require_topics(self, topics: Iterable[str]) -> None:
        """Raise ``BagError`` listing the bag's image and camera_info topics if one is missing."""
        missing = [t for t in topics if self.topic_type(t) is None]
        if missing:
            raise BagError(f"{self.path}: topic {', '.join(missing)} not in the bag; "
                           f"{self.describe_camera_topics()}")

    def describe_camera_topics(self) -> str:
        images = [t.topic for t in self.topics if t.msgtype in IMAGE_TYPES]
        infos = [t.topic for t in self.topics if t.msgtype == CAMERA_INFO]
        return (f"image topics: {', '.join(images) or 'none'}; "
                f"camera_info topics: {', '.join(infos) or 'none'}")

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None,
                 ) -> Iterator[RawMessage]:
        """Verified messages in log-time order, optionally only of ``topics`` and only those logged at
        or after ``start_ns`` (MCAP chunks wholly before it are not read).

        Damaged pieces are skipped and appended to ``damage_found``; with ``strict`` the first
        one raises ``BagError`` instead.
        """
        wanted = None if topics is None else set(topics)
        streams = []
        for number, file in enumerate(self._files):
            ids = {cid: (name, msgtype) for name, rows in self._topics.items()
                   for n, cid, msgtype, _ in rows if n == number and (wanted is None or name in wanted)}
            if ids:
                streams.append(self._file_messages(number, file, ids, start_ns))
        for _, message in heapq.merge(*streams, key=lambda item: item[0]):
            yield message

    @staticmethod
    def _file_messages(number: int, file: McapFile | SqliteFile, ids: dict[int, tuple[str, str]],
                       start_ns: int | None = None) -> Iterator[tuple[tuple, RawMessage]]:
        if isinstance(file, McapFile):
            for key, record in file.messages(set(ids), start_ns):
                topic, msgtype = ids[record.channel_id]
                yield (key[0], number, key), RawMessage(topic, msgtype, record.log_time, record.data)
        else:
            for key, tid, timestamp, data in file.messages(set(ids), start_ns):
                topic, msgtype = ids[tid]
                yield (key[0], number, key), RawMessage(topic, msgtype, timestamp, data)

    def close(self) -> None:
        for file in self._files:
            file.close()
        self._files = []

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_bag(path: str | Path) -> BagReader:
    """Open a rosbag2 directory, bare .mcap or .db3 file; raises ``BagError``."""
    return BagReader(path)


def deserialize(message: RawMessage) -> Any:
    """rosbags message object of a raw CDR message (fields as in rclpy)."""
    try:
        return TYPESTORE.deserialize_cdr(message.data, message.msgtype)
    except (KeyError, ValueError, IndexError, struct.error, AssertionError, SerdeError) as err:
        raise BagError(f"cannot decode a {message.msgtype or 'untyped'} message on "
                       f"{message.topic}: {err}") from err


def serialize(msg: Any) -> bytes:
    """Raw CDR bytes of a rosbags message object."""
    return bytes(TYPESTORE.serialize_cdr(msg, msg.__msgtype__))


# ---------------------------------------------------------------------------------------------
# Message <-> numpy

def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) -> int ns."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _header(stamp_ns: int, frame_id: str) -> Any:
    time = TYPESTORE.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                                         nanosec=stamp_ns % 1_000_000_000)
    return TYPESTORE.types["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)


def image_from_msg(msg: Any) -> np.ndarray:
    """sensor_msgs/Image (rosbags or rclpy) -> (H, W) or (H, W, C) array in its own encoding."""
    return decode_image(msg.height, msg.width, msg.encoding, msg.step, bytes(msg.data),
                        bool(msg.is_bigendian))


def rgb_from_msg(msg: Any) -> np.ndarray:
    """sensor_msgs/Image or CompressedImage (rosbags or rclpy) -> (H, W, 3) uint8 RGB."""
    return image_message_to_rgb8(msg)


def image_msg(array: np.ndarray, encoding: str, stamp_ns: int, frame_id: str) -> Any:
    """(H, W[, C]) array -> rosbags sensor_msgs/Image in ``encoding`` (see image_encoding)."""
    step, data = encode_image(array, encoding)
    return TYPESTORE.types[IMAGE](
        header=_header(stamp_ns, frame_id), height=int(array.shape[0]), width=int(array.shape[1]),
        encoding=encoding, is_bigendian=0, step=step, data=np.frombuffer(data, dtype=np.uint8))


def compressed_image_msg(rgb: np.ndarray, codec: str, stamp_ns: int, frame_id: str, quality: int = 95) -> Any:
    """(H, W, 3) uint8 RGB -> rosbags sensor_msgs/CompressedImage (``codec`` "jpeg" or "png"), with the
    ``format`` image_transport's compressed plugin writes (``rgb8; png compressed bgr8``)."""
    fmt, data = encode_compressed(rgb, codec, quality)
    return TYPESTORE.types[COMPRESSED_IMAGE](header=_header(stamp_ns, frame_id), format=fmt,
                                             data=np.frombuffer(data, dtype=np.uint8))


def camera_info_from_msg(msg: Any) -> CameraInfoData:
    """sensor_msgs/CameraInfo (rosbags or rclpy) -> CameraInfoData; raises CalibrationError."""
    return CameraInfoData(width=int(msg.width), height=int(msg.height), k=np.asarray(msg.k, float),
                          p=np.asarray(msg.p, float), r=np.asarray(msg.r, float),
                          d=tuple(float(x) for x in msg.d), distortion_model=msg.distortion_model,
                          frame_id=msg.header.frame_id)


def camera_info_msg(info: CameraInfoData, stamp_ns: int, frame_id: str | None = None) -> Any:
    """CameraInfoData -> rosbags sensor_msgs/CameraInfo (binning 0, empty ROI)."""
    roi = TYPESTORE.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                               do_rectify=False)
    return TYPESTORE.types[CAMERA_INFO](
        header=_header(stamp_ns, info.frame_id if frame_id is None else frame_id),
        height=info.height, width=info.width, distortion_model=info.distortion_model,
        d=np.asarray(info.d, dtype=np.float64), k=np.asarray(info.k, float).ravel().copy(),
        r=np.asarray(info.r, float).ravel().copy(), p=np.asarray(info.p, float).ravel().copy(),
        binning_x=0, binning_y=0, roi=roi)


# ---------------------------------------------------------------------------------------------
# Writer

class BagWriter:
    """Writes a rosbag2 MCAP bag directory (refuses to overwrite); use as a context manager.

    The MCAP file carries chunk CRCs and the data-section CRC (``ccnext_core.bags.mcap_writer``);
    ``compress``: zstd chunks. A chunk is closed and flushed to the OS when it holds 1 MiB, on
    ``flush``, and (``chunk_interval_s``) with the first message that many seconds after the last
    flush, so a killed recording loses at most the messages of that interval (``reindex_bag`` then
    restores the summary and metadata.yaml). ``close`` writes the MCAP summary and metadata.yaml
    (version 8, as Jazzy writes), so a bag closed after an error or an interrupt is complete up to
    the last message written.
    """

    def __init__(self, path: str | Path, compress: bool = True,
                 chunk_interval_s: float | None = None) -> None:
        self.path = Path(path)
        check_not_symlink(self.path, "output", BagError)   # a dangling link would create its target
        if self.path.exists():
            raise BagError(f"{self.path}: output exists already, not overwriting")
        if chunk_interval_s is not None and not chunk_interval_s > 0:
            raise BagError(f"{self.path}: chunk interval must be > 0 s, got {chunk_interval_s}")
        self._file_name = f"{self.path.name}.mcap"
        try:
            self.path.mkdir(parents=True)
            self._mcap = McapWriter(self.path / self._file_name, "zstd" if compress else "",
                                    chunk_interval_ns=None if chunk_interval_s is None
                                    else round(chunk_interval_s * 1e9))
        except OSError as err:
            raise BagError(f"{self.path}: cannot create bag: {err}") from err
        self._channels: dict[str, tuple[int, str]] = {}
        self._schemas: dict[str, int] = {}
        self.count = 0

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare ``topic`` (idempotent); ``msgtype`` must be known to the Jazzy typestore."""
        if topic in self._channels:
            return
        if msgtype not in TYPESTORE.types:
            raise BagError(f"{self.path}: cannot record {topic}: unknown message type {msgtype}")
        if msgtype not in self._schemas:
            msgdef, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
            encoding = "ros2idl" if msgdef.startswith("=" * 80 + "\nIDL: ") else "ros2msg"
            self._schemas[msgtype] = self._mcap.add_schema(msgtype, encoding, msgdef.encode("utf-8"))
        metadata = {"offered_qos_profiles": "", "topic_type_hash": TYPESTORE.hash_rihs01(msgtype)}
        channel_id = self._mcap.add_channel(topic, self._schemas[msgtype], "cdr", metadata)
        self._channels[topic] = (channel_id, msgtype)

    def write(self, topic: str, log_time_ns: int, data: bytes, msgtype: str | None = None) -> None:
        """Append raw CDR ``data`` on ``topic`` (declared now if ``msgtype`` is given)."""
        if msgtype is not None:
            self.add_topic(topic, msgtype)
        try:
            self._mcap.write_message(self._channels[topic][0], int(log_time_ns), bytes(data))
        except OSError as err:
            raise self._write_error(err) from err
        self.count += 1

    def _write_error(self, err: OSError) -> BagError:
        """A write that failed (full disk, I/O error), naming the file; the file is let go of."""
        try:
            self._mcap.abandon()
        except OSError:
            pass  # the buffered rest cannot be written either; the file is closed all the same
        return BagError(f"{self.path / self._file_name}: cannot write the bag: {err.strerror or err}; "
                        f"it holds what was written before (reindex it: ccnext-bag reindex {self.path})")

    def write_msg(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Serialize and append a rosbags message object."""
        self.write(topic, log_time_ns, serialize(msg), msg.__msgtype__)

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS (a crash after this loses none of it)."""
        try:
            self._mcap.flush()
        except OSError as err:
            raise self._write_error(err) from err

    def close(self) -> None:
        """Write the summary and metadata.yaml; BagError naming the file when that fails (full disk)."""
        if self._mcap.closed:
            return
        try:
            self._mcap.close()
        except OSError as err:
            raise self._write_error(err) from err
        counts = self._mcap.counts
        topics = [TopicRecord(topic, msgtype, counts[cid], TYPESTORE.hash_rihs01(msgtype))
                  for topic, (cid, msgtype) in self._channels.items()]
        start, end = self._mcap.start_ns or 0, self._mcap.end_ns or 0
        files = [FileRecord(self._file_name, self.count, start, end)]
        try:
            write_metadata(self.path, metadata_yaml("mcap", files, topics))
        except OSError as err:
            raise BagError(f"{self.path / 'metadata.yaml'}: cannot write it: {err.strerror or err}") from err

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Stereo helpers

_SIDE_WORDS = (("left", "right"), ("_02", "_03"), ("image_2", "image_3"), ("cam0", "cam1"))


def detect_stereo_topics(bag: BagReader | str | Path) -> StereoTopics:
    """Guess the stereo rig of a bag from topic names.

    Pairs two Image topics whose names differ only by left/right (or KITTI's 02/03); each needs a
    CameraInfo topic in the same namespace (``<ns>/camera_info``). Rectified images are preferred
    over raw ones, colour over mono. A ``depth`` topic (32FC1 Image named ``*depth*``) in the left
    namespace or the rig's parent namespace is reported as ground truth. Raises ``BagError`` when
    there is no such pair, listing the bag's image and camera_info topics.
    """
    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    try:
        rigs = stereo_rigs(reader)
        if not rigs:
            raise BagError(f"{reader.path}: no stereo pair found (two image topics named left/right, "
                           f"each with a camera_info beside it); {reader.describe_camera_topics()}")
        return rigs[0]
    finally:
        if reader is not bag:
            reader.close()


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def _camera_namespace(image_topic: str) -> str:
    """Namespace of the camera an image topic belongs to; image_transport puts CompressedImage on
    ``<image topic>/compressed``, so ``/cam/left/image_rect/compressed`` belongs to ``/cam/left``."""
    return _namespace(image_topic.removesuffix("/compressed"))


def _rank(topic: str) -> tuple[int, int, int]:
    name = topic.lower()
    return (0 if "rect" in name else 1, 0 if ("color" in name or "colour" in name) else 1,
            1 if name.endswith("/compressed") else 0)  # raw before (lossy) compressed


def stereo_rigs(reader: BagReader) -> list[StereoTopics]:
    """Every plausible stereo rig of the bag, best first (see ``detect_stereo_topics``); the
    image topics may be Image or CompressedImage (``<image topic>/compressed``)."""
    images = [t.topic for t in reader.topics if t.msgtype in IMAGE_TYPES]
    infos = {t.topic for t in reader.topics if t.msgtype == CAMERA_INFO}
    depth_topics = [t.topic for t in reader.topics if t.msgtype == IMAGE and "depth" in t.topic.lower()]
    rigs = []
    for left in images:
        if "depth" in left.lower():
            continue
        for lw, rw in _SIDE_WORDS:
            if lw not in left:
                continue
            right = left.replace(lw, rw)
            left_info = _camera_namespace(left) + "/camera_info"
            right_info = _camera_namespace(right) + "/camera_info"
            if right in images and left_info in infos and right_info in infos:
                ns = _camera_namespace(left)
                parent = _namespace(ns)
                depth = next((d for d in depth_topics if _namespace(d) in (ns, parent)), None)
                rigs.append(StereoTopics(left, right, left_info, right_info, depth))
                break
    return sorted(rigs, key=lambda rig: _rank(rig.left_image))


def iter_stereo_frames(bag: BagReader | str | Path, left_image: str | None = None,
                       right_image: str | None = None, left_info: str | None = None,
                       right_info: str | None = None, depth: str | None = None,
                       approximate: bool = False, slop_s: float = 0.02,
                       ) -> Iterator[BagStereoFrame]:
    """Synchronised stereo frames of a bag, in stamp order, decoded to numpy.

    Topics left as None come from ``detect_stereo_topics`` (all four or none must be given;
    ``depth`` is then taken from the detected rig too). Pairing is by header stamp: equal stamps
    (``approximate=False``) or the nearest partner within ``slop_s`` seconds. The latest CameraInfo
    of each side received up to the pair is used; a ground-truth depth image is matched to the
    left stamp (within ``slop_s`` when approximate). Pairing is ``ccnext_core.stereo.sync.StereoSynchronizer``
    (the node's); unmatched images and pairs before both CameraInfos are skipped. Raises
    ``BagError`` for missing topics, and after the last readable frame of a damaged bag.
    """
    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    try:
        given = (left_image, right_image, left_info, right_info)
        if all(t is None for t in given):
            rig = detect_stereo_topics(reader)
            depth = rig.depth if depth is None else depth
        elif any(t is None for t in given):
            raise BagError("iter_stereo_frames: give all four of left_image, right_image, left_info, "
                           "right_info, or none")
        else:
            rig = StereoTopics(left_image, right_image, left_info, right_info, depth)
        wanted = [rig.left_image, rig.right_image, rig.left_info, rig.right_info]
        reader.require_topics(wanted + ([depth] if depth else []))
        with _naming(reader):
            yield from _pair_frames(reader, rig, depth, approximate, slop_s)
    finally:
        if reader is not bag:
            reader.close()


def _pair_frames(reader: BagReader, rig: StereoTopics, depth_topic: str | None, approximate: bool,
                 slop_s: float) -> Iterator[BagStereoFrame]:
    tolerance = round(slop_s * 1e9) if approximate else 0
    infos: dict[str, CameraInfoData] = {}
    depths: list[tuple[int, RawMessage]] = []
    ready: list[tuple[int, RawMessage, RawMessage, CameraInfoData, CameraInfoData]] = []
    side_of = {rig.left_image: "left", rig.right_image: "right"}
    info_side = {rig.left_info: "left", rig.right_info: "right"}
    topics = list(side_of) + list(info_side) + ([depth_topic] if depth_topic else [])

    def emit(final: bool) -> Iterator[BagStereoFrame]:
        # A pair waits for its depth image until a later depth stamp shows none is coming.
        latest_depth = depths[-1][0] if depths else -1
        while ready and (final or depth_topic is None or latest_depth >= ready[0][0] - tolerance):
            stamp, left, right, linfo, rinfo = ready.pop(0)
            gt = None
            if depth_topic:
                match = min(depths, key=lambda d: abs(d[0] - stamp), default=None)
                if match is not None and abs(match[0] - stamp) <= tolerance:
                    depth_msg = deserialize(match[1])
                    gt = image_from_msg(depth_msg).astype(np.float32)
                    if depth_msg.encoding in ("16UC1", "mono16"):  # REP 118: millimetres
                        gt /= 1000.0
                    gt = np.where(gt > 0, gt, np.nan).astype(np.float32)
                del depths[:max(0, bisect.bisect_left([d[0] for d in depths], stamp - tolerance))]
            yield BagStereoFrame(rgb_from_msg(deserialize(left)), rgb_from_msg(deserialize(right)),
                                 linfo, rinfo, stamp, gt)

    sync = StereoSynchronizer(approximate=approximate, slop_s=slop_s, queue_size=10)
    for message in reader.messages(topics):
        if message.topic in info_side:
            infos[info_side[message.topic]] = camera_info_from_msg(deserialize(message))
            continue
        stamp = header_stamp_ns(message)
        if message.topic == depth_topic:
            depths.append((stamp, message))
            depths.sort(key=lambda d: d[0])
        else:
            pair = sync.add(side_of[message.topic], stamp, message)
            if pair is not None and len(infos) == 2:
                ready.append((pair.left_stamp, pair.left, pair.right, infos["left"], infos["right"]))
        yield from emit(final=False)
    yield from emit(final=True)


@contextlib.contextmanager
def _naming(reader: BagReader) -> Iterator[None]:
    """A BagError about one message (undecodable CDR, no header) names the bag it came from."""
    try:
        yield
    except BagError as err:
        if str(reader.path) in str(err):
            raise
        raise BagError(f"{reader.path}: {err}") from err


def header_stamp_ns(message: RawMessage) -> int:
    """Header stamp (int ns) of a message that starts with a std_msgs/Header (Image, CameraInfo, ...).

    Read straight from the CDR bytes (4-byte encapsulation, then int32 sec, uint32 nanosec), so
    images are not copied just to learn their stamp.
    """
    data = message.data
    if len(data) < 12 or data[1] not in (0, 1):
        raise BagError(f"cannot decode a {message.msgtype} message on {message.topic}: "
                       f"{len(data)} bytes is not a CDR message with a header")
    sec, nanosec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nanosec


def read_rgb_images(bag: BagReader | str | Path, topic: str) -> dict[int, np.ndarray]:
    """Every image of ``topic`` (Image or CompressedImage) as (H, W, 3) uint8 RGB, keyed by header stamp."""
    with BagReader(bag) if not isinstance(bag, BagReader) else contextlib.nullcontext(bag) as reader:
        reader.require_topics([topic])
        with _naming(reader):
            return {header_stamp_ns(m): rgb_from_msg(deserialize(m)) for m in reader.messages([topic])}


def read_images(bag: BagReader | str | Path, topic: str) -> dict[int, np.ndarray]:
    """Every image of ``topic`` decoded, keyed by header stamp (int ns); 32FC1 keeps NaN invalid.

    For small bags (tests, evaluation of a drive's depth); raises ``BagError`` like ``messages``.
    """
    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    try:
        reader.require_topics([topic])
        with _naming(reader):
            return {header_stamp_ns(m): image_from_msg(deserialize(m)).copy()
                    for m in reader.messages([topic])}
    finally:
        if reader is not bag:
            reader.close()
