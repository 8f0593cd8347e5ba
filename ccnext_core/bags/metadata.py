"""rosbag2 ``metadata.yaml`` (version 8, as ROS 2 Jazzy writes it) for the bags this project writes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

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
    """Replace ``bag_dir/metadata.yaml`` atomically (a reader never sees half a file)."""
    tmp = bag_dir / "metadata.yaml.tmp"
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(bag_dir / "metadata.yaml")


def listed_files(bag_dir: Path) -> list[str] | None:
    """``relative_file_paths`` of the bag's metadata.yaml; None when it is missing or unreadable."""
    try:
        info = yaml.safe_load((bag_dir / "metadata.yaml").read_text(encoding="utf-8"))
        names = info["rosbag2_bagfile_information"]["relative_file_paths"]
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return None
    return names
