"""An MCAP file writer with CRCs everywhere and time-bounded chunks (crash-safe recording).

Layout, as ROS 2 Jazzy's mcap storage writes it: magic, Header (profile ``ros2``), then the data
section: Schema and Channel records (outside the chunks, so a damaged chunk never takes a channel
definition with it), Chunks each followed by their MessageIndex records, DataEnd with the CRC of
the whole data section; then the summary (schemas, channels, chunk indexes, statistics, summary
offsets) and the Footer with the summary CRC. Every chunk carries the CRC of its uncompressed records.

A chunk is written and flushed to the OS when it exceeds ``chunk_size`` bytes, when ``flush`` is
called, or with the first message that arrives ``chunk_interval_ns`` or more after the last flush;
so a writer killed (SIGKILL) loses at most the messages of the last interval, and
``bagrepair.reindex_bag`` restores the summary.
"""

from __future__ import annotations

import os
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import lz4.frame

from . import mcap_records as rec
from .mcap_records import ChunkIndex, Statistics
from .zstd_compat import zstd

LIBRARY = "ccnext_ros mcap_writer"


@dataclass
class _OpenChunk:
    records: bytearray
    start_ns: int
    end_ns: int
    index: dict[int, list[tuple[int, int]]]


class McapWriter:
    """Writes one MCAP file (refuses to overwrite). ``compression``: "zstd", "lz4" or ""."""

    def __init__(self, path: str | Path, compression: str = "zstd", chunk_size: int = 1 << 20,
                 chunk_interval_ns: int | None = None, profile: str = "ros2") -> None:
        if compression not in rec.CHUNK_COMPRESSIONS:
            raise ValueError(f"unknown chunk compression {compression!r}")
        self.path = Path(path)
        self.compression, self.chunk_size, self.chunk_interval_ns = compression, chunk_size, chunk_interval_ns
        self._f: BinaryIO = self.path.open("xb")
        self._offset = 0
        self._data_crc = 0
        self.schemas: list[bytes] = []
        self.channels: list[bytes] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.counts: dict[int, int] = defaultdict(int)
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._chunk: _OpenChunk | None = None
        self._flushed_at = time.monotonic()
        self._data(rec.MAGIC + rec.header(profile, LIBRARY))

    # -- data section --------------------------------------------------------------------------

    def _data(self, data: bytes) -> None:
        self._f.write(data)
        self._data_crc = rec.crc32(data, self._data_crc)
        self._offset += len(data)

    def add_schema(self, name: str, encoding: str, data: bytes, schema_id: int | None = None) -> int:
        """Write a Schema record; returns its id (default: 1, 2, ...; a copied file keeps its own)."""
        schema_id = len(self.schemas) + 1 if schema_id is None else schema_id
        self.schemas.append(rec.schema(schema_id, name, encoding, data))
        self._data(self.schemas[-1])
        return schema_id

    def add_channel(self, topic: str, schema_id: int, message_encoding: str = "cdr",
                    metadata: dict[str, str] | None = None, channel_id: int | None = None) -> int:
        """Write a Channel record; returns its id (default: 1, 2, ...; a copied file keeps its own)."""
        channel_id = len(self.channels) + 1 if channel_id is None else channel_id
        self.channels.append(rec.channel(channel_id, schema_id, topic, message_encoding, metadata or {}))
        self._data(self.channels[-1])
        self.counts[channel_id] += 0
        return channel_id

    def write_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int | None = None,
                      sequence: int = 0) -> None:
        now = time.monotonic()
        chunk = self._chunk
        if chunk is None:
            chunk = self._chunk = _OpenChunk(bytearray(), log_time, log_time, defaultdict(list))
        chunk.index[channel_id].append((log_time, len(chunk.records)))
        chunk.records += rec.message(channel_id, sequence, log_time,
                                     log_time if publish_time is None else publish_time, data)
        chunk.start_ns, chunk.end_ns = min(chunk.start_ns, log_time), max(chunk.end_ns, log_time)
        interval = self.chunk_interval_ns
        overdue = interval is not None and (now - self._flushed_at) * 1e9 >= interval
        if len(chunk.records) >= self.chunk_size or overdue:
            self.flush()

    def flush(self) -> None:
        """Write the open chunk (if any) with its message indexes and hand it to the OS."""
        chunk, self._chunk = self._chunk, None
        if chunk is not None:
            records = bytes(chunk.records)
            if self.compression == "zstd":
                compressed = zstd.compress(records)
            elif self.compression == "lz4":
                compressed = lz4.frame.compress(records)
            else:
                compressed = records
            self.write_chunk(rec.chunk(chunk.start_ns, chunk.end_ns, records, self.compression, compressed),
                             chunk.start_ns, chunk.end_ns, dict(chunk.index), self.compression,
                             len(compressed), len(records))
        self._f.flush()
        self._flushed_at = time.monotonic()

    def write_chunk(self, chunk_record: bytes, start_ns: int, end_ns: int,
                    index: dict[int, list[tuple[int, int]]], compression: str, compressed_size: int,
                    uncompressed_size: int) -> None:
        """Append a complete chunk record (also a verified one copied from another file) and its indexes."""
        chunk_offset = self._offset
        self._data(chunk_record)
        for channel_id, entries in index.items():
            self.counts[channel_id] += len(entries)
        if index:
            self.start_ns = start_ns if self.start_ns is None else min(self.start_ns, start_ns)
            self.end_ns = end_ns if self.end_ns is None else max(self.end_ns, end_ns)
        offsets = {}
        indexes_start = self._offset
        for channel_id, entries in sorted(index.items()):
            offsets[channel_id] = self._offset
            self._data(rec.message_index(channel_id, entries))
        self.chunk_indexes.append(ChunkIndex(start_ns, end_ns, chunk_offset, len(chunk_record), offsets,
                                             self._offset - indexes_start, compression, compressed_size,
                                             uncompressed_size))

    # -- summary ---------------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self, sync: bool = False) -> None:
        """Write the open chunk, DataEnd, the summary and the footer; close the file.

        ``sync``: fsync it before closing (a file that is about to replace another one).
        """
        if self._f.closed:
            return
        self.flush()
        self._data(rec.data_end(self._data_crc))
        summary_start = self._offset
        groups: list[tuple[int, bytes]] = [
            (rec.OP_SCHEMA, b"".join(self.schemas)), (rec.OP_CHANNEL, b"".join(self.channels)),
            (rec.OP_CHUNK_INDEX, b"".join(rec.chunk_index(c) for c in self.chunk_indexes)),
            (rec.OP_STATISTICS, rec.statistics(Statistics(
                sum(self.counts.values()), len(self.schemas), len(self.channels), len(self.chunk_indexes),
                self.start_ns or 0, self.end_ns or 0, dict(self.counts))))]
        summary = bytearray()
        offsets = bytearray()
        for op, group in groups:
            if group:
                offsets += rec.summary_offset(op, summary_start + len(summary), len(group))
                summary += group
        summary_offset_start = summary_start + len(summary)
        tail = bytes(summary + offsets) + rec.footer_body(summary_start, summary_offset_start)
        self._f.write(tail + rec.crc32(tail).to_bytes(4, "little") + rec.MAGIC)
        if sync:
            self._f.flush()
            os.fsync(self._f.fileno())
        self._f.close()

    def abandon(self) -> None:
        """Close the file as it is (no summary): what a crash leaves, for tests and reindex."""
        self._f.close()


def seal_data_crc(path: str | Path) -> None:
    """Fill in the DataEnd CRC of a finished MCAP file whose writer left it 0 (mcap-ros2-support).

    DataEnd sits just before the summary and is not covered by the summary CRC, so patching its
    four bytes leaves the rest of the file valid.
    """
    with Path(path).open("r+b") as f:
        data = f.read()
        summary_start = int.from_bytes(data[-rec.FOOTER_SIZE + rec.RECORD_HEAD:][:8], "little")
        data_end = summary_start - rec.RECORD_HEAD - 4
        if summary_start == 0 or data[data_end] != rec.OP_DATA_END:
            raise ValueError(f"{path}: no DataEnd record before the summary")
        f.seek(data_end + rec.RECORD_HEAD)
        f.write(rec.crc32(data[:data_end]).to_bytes(4, "little"))
