"""Reading and writing ROS 2 bags without a ROS runtime (``rosbags`` file-format library).

Accepted inputs: a rosbag2 directory (metadata.yaml + MCAP or sqlite3 storage), a bare ``.mcap``
file without metadata.yaml (kitti2mcap, Foxglove, mcap-ros2-support) or a ``.db3`` file. Healthy
files go through ``rosbags.rosbag2.Reader`` (indexed, log-time order). When it cannot open an MCAP
file (truncated: no footer/index, foreign profile), a sequential record scanner takes over: it
yields every message before the damage and then raises ``BagError`` naming the file, the byte
offset and what is wrong, so callers can keep what was read.

Messages travel as raw CDR bytes (``RawMessage``); ``deserialize`` turns them into rosbags message
objects, whose fields match rclpy's (``image_from_msg``, ``camera_info_from_msg`` work on both).
Output bags are rosbag2 MCAP directories (metadata.yaml version 8, as ROS 2 Jazzy writes) with
zstd chunk compression, readable by ``ros2 bag``.
"""

from __future__ import annotations

import bisect
import sqlite3
import struct
import sys
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import lz4.frame
import numpy as np
from rosbags.rosbag2 import Reader, ReaderError, Writer, WriterError
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

from .errors import BagError
from .geometry import CameraInfoData
from .image_encoding import decode_image, encode_compressed, encode_image, image_message_to_rgb8
from .sync import StereoSynchronizer

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE, COMPRESSED_IMAGE)  # what a stereo rig's image topics may carry
_MCAP_MAGIC = b"\x89MCAP0\r\n"
# Everything the reading libraries raise for unreadable content (never programming errors).
_READ_ERRORS = (ReaderError, OSError, EOFError, ValueError, RuntimeError, KeyError, struct.error,
                sqlite3.Error, zstd.ZstdError)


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
# Sequential MCAP scanner (recovery path)

class _Damage(Exception):
    """Where and why a sequential scan had to stop."""

    def __init__(self, path: Path, offset: int, reason: str) -> None:
        super().__init__(f"{path}: {reason} at byte {offset}")
        self.path, self.offset, self.reason = path, offset, reason


def _read_exact(f: BinaryIO, size: int, path: Path, what: str) -> bytes:
    start = f.tell()
    data = f.read(size)
    if len(data) != size:
        raise _Damage(path, start, f"file ends inside {what} (truncated)")
    return data


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4:pos + 4 + n].decode("utf-8"), pos + 4 + n


def _decompress(data: bytes, compression: str) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        return zstd.decompress(data)
    if compression == "lz4":
        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


class _McapScanner:
    """Reads MCAP files record by record, without the summary section or indexes."""

    def __init__(self, files: list[Path]) -> None:
        self.files = files
        self.schemas: dict[tuple[Path, int], str] = {}
        self.channels: dict[tuple[Path, int], tuple[str, str]] = {}
        self.counts: dict[str, int] = {}
        self.types: dict[str, str] = {}
        self.start_ns = 0
        self.end_ns = 0
        self.damage: _Damage | None = None
        times = []
        try:
            for _, msg in self._scan(with_data=False):
                self.counts[msg.topic] = self.counts.get(msg.topic, 0) + 1
                times.append(msg.log_time_ns)
        except _Damage as damage:
            self.damage = damage
        if times:
            self.start_ns, self.end_ns = min(times), max(times)

    def messages(self, topics: set[str] | None) -> Iterator[RawMessage]:
        count = 0
        try:
            for _, msg in self._scan(with_data=True):
                if topics is None or msg.topic in topics:
                    count += 1
                    yield msg
        except _Damage as damage:
            raise BagError(f"{damage}; read {count} messages before it") from damage

    def _records(self, buf: bytes, path: Path, base: int) -> Iterator[tuple[int, int, bytes]]:
        pos = 0
        while pos < len(buf):
            if pos + 9 > len(buf):
                raise _Damage(path, base + pos, "chunk ends inside a record header")
            op, size = struct.unpack_from("<BQ", buf, pos)
            if pos + 9 + size > len(buf):
                raise _Damage(path, base + pos, "record overruns its chunk")
            yield op, base + pos, buf[pos + 9:pos + 9 + size]
            pos += 9 + size

    def _handle(self, op: int, body: bytes, path: Path, with_data: bool,
                ) -> Iterator[tuple[int, RawMessage]]:
        if op == 0x03:  # Schema
            (sid,) = struct.unpack_from("<H", body, 0)
            name, _ = _string(body, 2)
            self.schemas[(path, sid)] = name
        elif op == 0x04:  # Channel
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = _string(body, 4)
            msgtype = self.schemas.get((path, sid), "")
            self.channels[(path, cid)] = (topic, msgtype)
            self.types[topic] = msgtype
        elif op == 0x05:  # Message
            cid, _, log_time, _ = struct.unpack_from("<HIQQ", body, 0)
            topic, msgtype = self.channels.get((path, cid), ("", ""))
            if topic:
                yield log_time, RawMessage(topic, msgtype, log_time, body[22:] if with_data else b"")

    def _scan(self, with_data: bool) -> Iterator[tuple[int, RawMessage]]:
        for path in self.files:
            with path.open("rb") as f:
                if f.read(8) != _MCAP_MAGIC:
                    raise _Damage(path, 0, "not an MCAP file (bad magic)")
                while True:
                    offset = f.tell()
                    head = f.read(9)
                    if not head:
                        raise _Damage(path, offset, "file ends without a footer (truncated)")
                    if len(head) != 9:
                        raise _Damage(path, offset, "file ends inside a record header (truncated)")
                    op, size = struct.unpack("<BQ", head)
                    if op in (0x0F, 0x02):  # DataEnd / Footer: the data section is complete
                        break
                    body = _read_exact(f, size, path, f"record 0x{op:02x}")
                    if op != 0x06:
                        yield from self._handle(op, body, path, with_data)
                        continue
                    _, _, usize, crc = struct.unpack_from("<QQQI", body, 0)
                    compression, pos = _string(body, 28)
                    (csize,) = struct.unpack_from("<Q", body, pos)
                    try:
                        records = _decompress(body[pos + 8:pos + 8 + csize], compression)
                    except (ValueError, RuntimeError, zstd.ZstdError) as err:
                        raise _Damage(path, offset, f"corrupt chunk ({err})") from err
                    if len(records) != usize or (crc and (_crc32(records) != crc)):
                        raise _Damage(path, offset, "corrupt chunk (size or CRC mismatch)")
                    in_chunk = []
                    for sub_op, _, sub_body in self._records(records, path, offset):
                        in_chunk.extend(self._handle(sub_op, sub_body, path, with_data))
                    in_chunk.sort(key=lambda item: item[0])
                    yield from in_chunk


def _crc32(data: bytes) -> int:
    return zlib.crc32(data) & 0xFFFFFFFF


# ---------------------------------------------------------------------------------------------
# Reader

class BagReader:
    """Read-only view of one bag; use as a context manager or call ``close``.

    Raises ``BagError`` (naming the path) when the bag is missing or cannot be opened at all.
    ``damage`` is a description of the damage when the bag could only be scanned partially
    (``messages`` then raises ``BagError`` after the last readable message).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._reader: Reader | None = None
        self._scanner: _McapScanner | None = None
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag (expected a rosbag2 directory or a .mcap/.db3 file)")
        mcap_files = self._mcap_files()
        if self.path.is_dir() and not (self.path / "metadata.yaml").exists() and not mcap_files:
            raise BagError(f"{self.path}: not a bag (no metadata.yaml and no .mcap file in it)")
        if self.path.is_file() and self.path.suffix not in (".mcap", ".db3"):
            raise BagError(f"{self.path}: not a bag (expected a .mcap or .db3 file or a rosbag2 directory)")
        try:
            reader = Reader(self.path)
            reader.open()
            self._reader = reader
        except _READ_ERRORS as err:
            if not mcap_files:
                raise BagError(f"{self.path}: cannot read bag: {err}") from err
            self._scanner = _McapScanner(mcap_files)
            if not self._scanner.counts and self._scanner.damage is not None:
                raise BagError(f"{self.path}: cannot read bag: {self._scanner.damage.reason} "
                               f"at byte {self._scanner.damage.offset} ({err})") from err

    def _mcap_files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path] if self.path.suffix == ".mcap" else []
        if self.path.is_dir():
            return sorted(self.path.glob("*.mcap"))
        return []

    @property
    def damage(self) -> str | None:
        """Why the bag can only be read partially, or None for an intact bag."""
        if self._scanner is not None and self._scanner.damage is not None:
            return str(self._scanner.damage)
        return None

    @property
    def topics(self) -> list[TopicInfo]:
        """Topics sorted by name."""
        if self._reader is not None:
            infos = [TopicInfo(name, info.msgtype or "", info.msgcount)
                     for name, info in self._reader.topics.items()]
        else:
            assert self._scanner is not None
            infos = [TopicInfo(name, self._scanner.types.get(name, ""), count)
                     for name, count in self._scanner.counts.items()]
        return sorted(infos, key=lambda info: info.topic)

    @property
    def start_ns(self) -> int:
        """Log time of the first message, ns (0 for an empty bag)."""
        if self._reader is not None:
            return self._reader.start_time if self._reader.message_count else 0
        return self._scanner.start_ns

    @property
    def end_ns(self) -> int:
        """Log time of the last message, ns."""
        if self._reader is not None:
            return max(self._reader.end_time - 1, 0) if self._reader.message_count else 0
        return self._scanner.end_ns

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

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages in log-time order, optionally only of ``topics``.

        Raises ``BagError`` after the last readable message of a damaged bag.
        """
        wanted = None if topics is None else set(topics)
        if self._scanner is not None:
            yield from self._scanner.messages(wanted)
            return
        assert self._reader is not None
        connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        count = 0
        try:
            for connection, timestamp, data in self._reader.messages(connections=connections):
                count += 1
                yield RawMessage(connection.topic, connection.msgtype, timestamp, bytes(data))
        except _READ_ERRORS as err:
            raise BagError(f"{self.path}: corrupt data ({err}); read {count} messages before it") from err

    def close(self) -> None:
        if self._reader is not None and self._reader.is_open:
            self._reader.close()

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
    except (KeyError, ValueError, IndexError, struct.error, AssertionError) as err:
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

    ``close`` writes the MCAP summary and metadata.yaml, so a bag closed after an error or an
    interrupt is complete up to the last message written.
    """

    def __init__(self, path: str | Path, compress: bool = True) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path}: output exists already, not overwriting")
        try:
            self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
            if compress:
                self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"{self.path}: cannot create bag: {err}") from err
        self._connections: dict[str, Any] = {}
        self.count = 0

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare ``topic`` (idempotent); ``msgtype`` must be known to the Jazzy typestore."""
        if topic in self._connections:
            return
        if msgtype not in TYPESTORE.types:
            raise BagError(f"{self.path}: cannot record {topic}: unknown message type {msgtype}")
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE)

    def write(self, topic: str, log_time_ns: int, data: bytes, msgtype: str | None = None) -> None:
        """Append raw CDR ``data`` on ``topic`` (declared now if ``msgtype`` is given)."""
        if msgtype is not None:
            self.add_topic(topic, msgtype)
        self._writer.write(self._connections[topic], int(log_time_ns), data)
        self.count += 1

    def write_msg(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Serialize and append a rosbags message object."""
        self.write(topic, log_time_ns, serialize(msg), msg.__msgtype__)

    def close(self) -> None:
        if self._writer.storage is not None:
            self._writer.close()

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
    left stamp (within ``slop_s`` when approximate). Pairing is ``ccnext_core.sync.StereoSynchronizer``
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


def read_images(bag: BagReader | str | Path, topic: str) -> dict[int, np.ndarray]:
    """Every image of ``topic`` decoded, keyed by header stamp (int ns); 32FC1 keeps NaN invalid.

    For small bags (tests, evaluation of a drive's depth); raises ``BagError`` like ``messages``.
    """
    reader = bag if isinstance(bag, BagReader) else BagReader(bag)
    try:
        reader.require_topics([topic])
        return {header_stamp_ns(m): image_from_msg(deserialize(m)).copy() for m in reader.messages([topic])}
    finally:
        if reader is not bag:
            reader.close()
