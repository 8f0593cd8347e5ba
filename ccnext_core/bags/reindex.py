"""``reindex_bag``: make a bag whose writer died readable by every tool again (as ``ros2 bag reindex``).

A recording killed mid-way (SIGKILL, power loss) leaves an MCAP file without DataEnd, summary and
footer, and no metadata.yaml; rosbags and mcap's seeking reader refuse it. Reindexing scans each
MCAP file (``mcap_reader.McapFile``), copies every chunk that passes its checks, byte for byte,
into ``NAME.reindex-tmp`` beside it with fresh message indexes, summary (chunk indexes, statistics)
and footer (``mcap_writer.McapWriter``), and writes metadata.yaml for the directory. Damaged chunks
are left out (and counted in the returned line). A file whose summary is intact is left as it is;
sqlite3 files only get their metadata.yaml entry.

Never destroying the only copy: the new file replaces the original (fsync, ``os.replace``) only
after it was read back by the same tolerant reader and holds, topic by topic, at least the messages
the original's readable part holds. A file with nothing recoverable is left byte-identical; a
failure or an interruption (the tmp file is removed) leaves the original untouched. Everything
written, renamed or deleted is inside the bag: a symlinked bag folder, storage file, metadata.yaml
or tmp file is refused (``BagError`` naming it) before anything is touched.
"""

from __future__ import annotations

import os
from pathlib import Path

from ccnext_core.errors import BagError
from ccnext_core.paths import check_file_or_directory, check_not_symlink

from .damage import Damage
from .mcap_reader import ChunkDamage, McapFile
from .mcap_writer import McapWriter
from .metadata import FileRecord, TopicRecord, metadata_yaml, sync_directory, write_metadata
from .sqlite import SqliteFile

TMP_SUFFIX = ".reindex-tmp"


def reindex_bag(path: str | Path) -> str:
    """Rebuild the MCAP summary/footer and metadata.yaml of the bag at ``path``; returns one line.

    ``path``: a rosbag2 directory (its .mcap / .db3 files; metadata.yaml is rewritten) or a bare
    .mcap file. Raises ``BagError`` (naming the path) when no message can be recovered from any
    file (nothing is changed then), for a symlink where it would write, for a FIFO, socket or
    device, and when a rewritten file would hold less than its original (that original is kept).
    """
    path = Path(path)
    check_not_symlink(path, "bag", BagError)
    check_file_or_directory(path, "bag", BagError)
    if path.is_dir():
        files = sorted(f for f in path.iterdir() if f.suffix in (".mcap", ".db3"))
    elif path.suffix == ".mcap":
        files = [path]
    else:
        raise BagError(f"{path}: not a bag to reindex (expected a rosbag2 directory or a .mcap file)")
    if not files:
        raise BagError(f"{path}: nothing to reindex (no .mcap or .db3 file in it)")
    # refuse every link first, so that a refusal leaves the whole bag as it was
    owned = [f for file in files for f in (file, file.with_name(file.name + TMP_SUFFIX))]
    if path.is_dir():
        owned += [path / "metadata.yaml", path / "metadata.yaml.tmp"]
    for item in owned:
        check_not_symlink(item, "bag file", BagError)
    records: list[FileRecord] = []
    topics: dict[str, TopicRecord] = {}
    rewritten = dropped = 0
    unrecoverable: list[str] = []
    for file in files:
        if file.suffix == ".mcap":
            result = _reindex_mcap(file)
            if result is None:
                unrecoverable.append(file.name)
                continue
            record, file_topics, was_rewritten, lost = result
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
    if not records:
        raise BagError(f"{path}: nothing recoverable (no intact message in "
                       f"{', '.join(unrecoverable)}); left unchanged")
    if path.is_dir():
        storage = "mcap" if all(f.suffix == ".mcap" for f in files) else "sqlite3"
        try:
            write_metadata(path, metadata_yaml(storage, records, [topics[name] for name in topics]))
        except OSError as err:
            raise BagError(f"{path / 'metadata.yaml'}: cannot write it: {err.strerror or err} (the "
                           "storage files are complete; reindex again once there is room)") from err
    kept = (f"; {', '.join(unrecoverable)}: nothing recoverable, left as it is"
            + (" and not listed in metadata.yaml" if path.is_dir() else "")) if unrecoverable else ""
    return (f"{path}: {total} messages on {len(topics)} topics in {len(records)} file(s); "
            f"{rewritten} MCAP file(s) re-indexed, {dropped} damaged chunk(s) dropped"
            + ("; metadata.yaml written" if path.is_dir() else "") + kept)


def _topic_counts(source: McapFile) -> dict[str, int]:
    """Messages per topic that the tolerant reader hands out (damaged chunks not counted)."""
    by_channel: dict[int, int] = {}
    for _, message in source.messages(None):
        by_channel[message.channel_id] = by_channel.get(message.channel_id, 0) + 1
    counts: dict[str, int] = {}
    for cid, n in by_channel.items():
        topic = source.channels[cid].topic
        counts[topic] = counts.get(topic, 0) + n
    return counts


def _reindex_mcap(file: Path) -> tuple[FileRecord, list[TopicRecord], bool, int] | None:
    """(metadata record, topics, rewritten, damaged chunks dropped); None when nothing is recoverable
    (damaged chunks and no intact message: the file is left as it is). A file killed before its first
    chunk (channels, no message, no damage) is rewritten: the copy holds all it held."""
    damage: list[Damage] = []
    before = _identity(file)
    source = McapFile(file, damage.append)
    tmp = file.with_name(file.name + TMP_SUFFIX)
    out = None
    try:
        if source.summary_ok and not damage:
            counts = source.counts or {}
            return (FileRecord(file.name, sum(counts.values()), source.start_ns or 0, source.end_ns or 0),
                    _topics(source, counts), False, 0)
        held = _topic_counts(source)
        if not held and any(d.messages_lost for d in damage):
            return None                 # only damaged chunks: an empty copy would destroy them
        tmp.unlink(missing_ok=True)     # a stale copy of an interrupted run (a link was refused before)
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
        out.close(sync=True)
        counts = dict(out.counts)
        record = FileRecord(file.name, sum(counts.values()), out.start_ns or 0, out.end_ns or 0)
        topics = _topics(source, counts)
        _check_holds(file, tmp, held)
        if _identity(file) != before:
            # still being written (a recorder that is alive): what it appends after the scan would go
            # to the replaced file and be lost
            raise BagError(f"{file}: the file changed while it was reindexed (is it still being "
                           "recorded?); it is left unchanged: reindex it once its writer has ended")
        os.replace(tmp, file)
        sync_directory(file.parent)
    except OSError as err:              # disk full, I/O error: os.write's error names no file
        _discard(out, tmp)
        raise BagError(f"{tmp}: cannot write the reindexed copy: {err.strerror or err}; "
                       f"{file} is left unchanged") from err
    except BaseException:
        # a failure or an interruption (SIGINT) before the replace: the original stays, the copy goes
        _discard(out, tmp)
        raise
    finally:
        source.close()
    return record, topics, True, dropped


def _identity(file: Path) -> tuple[int, int, int, int]:
    info = os.stat(file)
    return info.st_dev, info.st_ino, info.st_size, info.st_mtime_ns


def _discard(out: McapWriter | None, tmp: Path) -> None:
    """Close and remove an unfinished copy (the original was not replaced)."""
    if out is not None and not out.closed:
        try:
            out.abandon()
        except OSError:
            pass    # its buffered rest cannot be written either; the file is removed all the same
    try:
        tmp.unlink(missing_ok=True)
    except OSError:
        pass    # a read-only folder (EROFS even for an absent file): the error that led here is said


def _check_holds(file: Path, tmp: Path, held: dict[str, int]) -> None:
    """Raise BagError unless ``tmp``, read back, is undamaged and holds per topic at least ``held``."""
    damage: list[Damage] = []
    copy = McapFile(tmp, damage.append)
    try:
        got = _topic_counts(copy)
    finally:
        copy.close()
    short = {topic: (n, got.get(topic, 0)) for topic, n in held.items() if got.get(topic, 0) < n}
    if short or damage:
        what = "; ".join(f"{topic}: {n} readable, {m} in the copy" for topic, (n, m) in sorted(short.items()))
        raise BagError(f"{file}: the reindexed copy would hold less than the original "
                       f"({what or damage[0].describe()}); the original is left unchanged")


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
