"""``reindex_bag``: make a bag whose writer died readable by every tool again (as ``ros2 bag reindex``).

A recording killed mid-way (SIGKILL, power loss) leaves an MCAP file without DataEnd, summary and
footer, and no metadata.yaml; rosbags and mcap's seeking reader refuse it. Reindexing scans each
MCAP file (``mcap_reader.McapFile``), copies every chunk that passes its checks, byte for byte,
into a new file with fresh message indexes, summary (chunk indexes, statistics) and footer
(``mcap_writer.McapWriter``), replaces the original with it, and writes metadata.yaml for the
directory. Damaged chunks are left out (and counted in the returned line). A file whose summary is
intact is left as it is; sqlite3 files only get their metadata.yaml entry.
"""

from __future__ import annotations

import os
from pathlib import Path

from ccnext_core.errors import BagError

from .damage import Damage
from .mcap_reader import ChunkDamage, McapFile
from .mcap_writer import McapWriter
from .metadata import FileRecord, TopicRecord, metadata_yaml, write_metadata
from .sqlite import SqliteFile


def reindex_bag(path: str | Path) -> str:
    """Rebuild the MCAP summary/footer and metadata.yaml of the bag at ``path``; returns one line.

    ``path``: a rosbag2 directory (its .mcap / .db3 files; metadata.yaml is rewritten) or a bare
    .mcap file. Raises ``BagError`` when no message can be recovered from any file.
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(f for f in path.iterdir() if f.suffix in (".mcap", ".db3"))
    elif path.is_file() and path.suffix == ".mcap":
        files = [path]
    else:
        raise BagError(f"{path}: not a bag to reindex (expected a rosbag2 directory or a .mcap file)")
    if not files:
        raise BagError(f"{path}: nothing to reindex (no .mcap or .db3 file in it)")
    records: list[FileRecord] = []
    topics: dict[str, TopicRecord] = {}
    rewritten = dropped = 0
    for file in files:
        if file.suffix == ".mcap":
            record, file_topics, was_rewritten, lost = _reindex_mcap(file)
            rewritten += was_rewritten
            dropped += lost
        else:
            record, file_topics = _sqlite_entry(file)
        records.append(record)
        for topic in file_topics:
            known = topics.get(topic.name)
            count = topic.count + (known.count if known else 0)
            topics[topic.name] = TopicRecord(topic.name, topic.msgtype, count, topic.type_hash,
                                             topic.serialization_format, topic.qos)
    total = sum(r.count for r in records)
    if total == 0 and dropped:
        raise BagError(f"{path}: nothing recoverable ({dropped} damaged chunk(s), no intact message)")
    if path.is_dir():
        storage = "mcap" if all(f.suffix == ".mcap" for f in files) else "sqlite3"
        write_metadata(path, metadata_yaml(storage, records, list(topics.values())))
    return (f"{path}: {total} messages on {len(topics)} topics in {len(files)} file(s); "
            f"{rewritten} MCAP file(s) re-indexed, {dropped} damaged chunk(s) dropped"
            + ("; metadata.yaml written" if path.is_dir() else ""))


def _reindex_mcap(file: Path) -> tuple[FileRecord, list[TopicRecord], bool, int]:
    damage: list[Damage] = []
    source = McapFile(file, damage.append)
    try:
        if source.summary_ok and not damage:
            counts = source.counts or {}
            return (FileRecord(file.name, sum(counts.values()), source.start_ns or 0, source.end_ns or 0),
                    _topics(source, counts), False, 0)
        tmp = file.with_name(file.name + ".reindex")
        tmp.unlink(missing_ok=True)
        out = McapWriter(tmp)
        for schema in source.schemas.values():
            out.add_schema(schema.name, schema.encoding, schema.data, schema_id=schema.schema_id)
        for channel in source.channels.values():
            out.add_channel(channel.topic, channel.schema_id, channel.message_encoding, channel.metadata,
                            channel_id=channel.channel_id)
        dropped = sum(1 for d in damage if d.messages_lost)
        for chunk in sorted(source.chunks, key=lambda c: c.offset):
            try:
                source.load(chunk)
            except ChunkDamage:
                continue                # reported (and counted) when the file was opened
            header = chunk.header
            out.write_chunk(source.chunk_record(chunk), header.start_ns, header.end_ns, chunk.index,
                            header.compression, header.compressed_size, header.uncompressed_size)
        for message in source.loose_messages():
            out.write_message(message.channel_id, message.log_time, message.data, message.publish_time)
        out.close()
        counts = dict(out.counts)
        record = FileRecord(file.name, sum(counts.values()), out.start_ns or 0, out.end_ns or 0)
        topics = _topics(source, counts)
    finally:
        source.close()
    os.replace(tmp, file)
    return record, topics, True, dropped


def _topics(source: McapFile, counts: dict[int, int]) -> list[TopicRecord]:
    topics = []
    for cid, channel in sorted(source.channels.items()):
        schema = source.schemas.get(channel.schema_id)
        topics.append(TopicRecord(channel.topic, schema.name if schema else "", counts.get(cid, 0),
                                  channel.metadata.get("topic_type_hash", ""), channel.message_encoding,
                                  channel.metadata.get("offered_qos_profiles", "")))
    return topics


def _sqlite_entry(file: Path) -> tuple[FileRecord, list[TopicRecord]]:
    source = SqliteFile(file, lambda damage: None)
    try:
        record = FileRecord(file.name, len(source.rows), source.start_ns or 0, source.end_ns or 0)
        topics = [TopicRecord(name, msgtype, source.counts.get(tid, 0))
                  for tid, (name, msgtype) in sorted(source.topics.items())]
    finally:
        source.close()
    return record, topics
