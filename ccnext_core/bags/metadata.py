"""rosbag2 ``metadata.yaml`` (version 8, as ROS 2 Jazzy writes it) for the bags this project writes."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import yaml

from ccnext_core.errors import BagError
from ccnext_core.paths import check_not_symlink, read_regular_file

METADATA_VERSION = 8


@dataclass(frozen=True)
class TopicRecord:
    """One topic of a bag as metadata.yaml lists it; ``qos`` is the serialized offered QoS ('' unknown)."""

    name: str
    msgtype: str
    count: int
    type_hash: str = ""
    serialization_format: str = "cdr"
    qos: str = ""


@dataclass(frozen=True)
class FileRecord:
    """One storage file: name relative to the bag directory, message count, log-time range (ns)."""

    name: str
    count: int
    start_ns: int
    end_ns: int


def metadata_yaml(storage: str, files: list[FileRecord], topics: list[TopicRecord]) -> str:
    """The text of metadata.yaml; ``storage``: "mcap" or "sqlite3"; times: first and last log time, ns."""
    counted = [f for f in files if f.count]
    start = min((f.start_ns for f in counted), default=0)
    end = max((f.end_ns for f in counted), default=0)
    info = {
        "version": METADATA_VERSION,
        "storage_identifier": storage,
        "relative_file_paths": [f.name for f in files],
        "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": sum(f.count for f in files),
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.msgtype,
                                "serialization_format": t.serialization_format,
                                "offered_qos_profiles": t.qos, "type_description_hash": t.type_hash},
             "message_count": t.count}
            for t in topics],
        "compression_format": "",
        "compression_mode": "",
        "files": [{"path": f.name, "starting_time": {"nanoseconds_since_epoch": f.start_ns},
                   "duration": {"nanoseconds": f.end_ns - f.start_ns}, "message_count": f.count}
                  for f in files],
        "custom_data": None,
        "ros_distro": "jazzy",
    }
    return yaml.safe_dump({"rosbag2_bagfile_information": info}, default_flow_style=False)


def write_metadata(bag_dir: Path, text: str) -> None:
    """Replace ``bag_dir/metadata.yaml`` atomically (a reader never sees half a file) and durably.

    Raises ``BagError`` naming the path when metadata.yaml or its temporary file is a symbolic link:
    writing through it would touch a file outside the bag.
    """
    target, tmp = bag_dir / "metadata.yaml", bag_dir / "metadata.yaml.tmp"
    for path in (target, tmp):
        check_not_symlink(path, "bag file", BagError)
    write_durably(tmp, text.encode("utf-8"))
    os.replace(tmp, target)
    sync_directory(bag_dir)


def write_durably(path: Path, data: bytes) -> None:
    """Write ``data`` to a new ``path`` (a stale regular file there is replaced, a link never followed)
    and fsync it, so that an ``os.replace`` after it never exposes an empty file after a crash."""
    path.unlink(missing_ok=True)    # a stale file of an interrupted run (a link was refused before)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0),
                 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_directory(folder: Path) -> None:
    """fsync a folder, so that a rename inside it survives a crash."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# metadata.yaml of a real bag is a few kB per topic; a larger one is not read (fall back to the files)
_METADATA_MAX_BYTES = 16 << 20


def listed_files(bag_dir: Path) -> list[str] | None:
    """``relative_file_paths`` of the bag's metadata.yaml; None when it is missing or unreadable
    (also when it is a FIFO, socket or device: never a blocking read)."""
    try:
        raw = read_regular_file(bag_dir / "metadata.yaml", "bag metadata", BagError, _METADATA_MAX_BYTES)
        info = yaml.safe_load(raw.decode("utf-8"))
        names = info["rosbag2_bagfile_information"]["relative_file_paths"]
    except (BagError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return None
    return names
