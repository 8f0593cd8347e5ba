"""The MCAP record layer: encoding and bounded decoding of the records the bag tools use.

Spec: https://mcap.dev/spec. Every record is ``opcode (u8) | length (u64) | body``; integers are
little-endian, strings ``u32 length | utf-8``, maps ``u32 byte length | key value ...``. Decoders
never trust a length field: each is checked against the bytes actually there and a violation is
a ``RecordError`` (so a flipped bit can never make a reader allocate gigabytes or walk off a buffer).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_STATISTICS = 0x06, 0x07, 0x08, 0x0B
OP_SUMMARY_OFFSET, OP_DATA_END = 0x0E, 0x0F
KNOWN_OPCODES = frozenset(range(0x01, 0x10))
RECORD_HEAD = 9                       # opcode + u64 length
FOOTER_SIZE = RECORD_HEAD + 20 + len(MAGIC)   # footer record (8 + 8 + 4 body) + closing magic
CHUNK_COMPRESSIONS = ("", "zstd", "lz4")


class RecordError(ValueError):
    """A record's bytes do not decode (bad length, truncated field, bad string)."""


def crc32(data: bytes | memoryview, value: int = 0) -> int:
    """CRC-32 as MCAP uses it (zlib's, unsigned)."""
    return zlib.crc32(data, value) & 0xFFFFFFFF


# ---------------------------------------------------------------------------------------------
# Encoding

def record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def string(text: str) -> bytes:
    data = text.encode("utf-8")
    return struct.pack("<I", len(data)) + data


def string_map(items: dict[str, str]) -> bytes:
    body = b"".join(string(k) + string(v) for k, v in items.items())
    return struct.pack("<I", len(body)) + body


def header(profile: str, library: str) -> bytes:
    return record(OP_HEADER, string(profile) + string(library))


def schema(schema_id: int, name: str, encoding: str, data: bytes) -> bytes:
    return record(OP_SCHEMA, struct.pack("<H", schema_id) + string(name) + string(encoding)
                  + struct.pack("<I", len(data)) + data)


def channel(channel_id: int, schema_id: int, topic: str, message_encoding: str,
            metadata: dict[str, str]) -> bytes:
    return record(OP_CHANNEL, struct.pack("<HH", channel_id, schema_id) + string(topic)
                  + string(message_encoding) + string_map(metadata))


def message(channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> bytes:
    return record(OP_MESSAGE, struct.pack("<HIQQ", channel_id, sequence, log_time, publish_time) + data)


def chunk(start_ns: int, end_ns: int, records: bytes, compression: str, compressed: bytes) -> bytes:
    return record(OP_CHUNK, struct.pack("<QQQI", start_ns, end_ns, len(records), crc32(records))
                  + string(compression) + struct.pack("<Q", len(compressed)) + compressed)


def message_index(channel_id: int, entries: list[tuple[int, int]]) -> bytes:
    """entries: (log_time, offset of the message record inside the uncompressed chunk records)."""
    body = b"".join(struct.pack("<QQ", t, o) for t, o in entries)
    return record(OP_MESSAGE_INDEX, struct.pack("<HI", channel_id, len(body)) + body)


@dataclass(frozen=True)
class ChunkIndex:
    """Where one chunk lies (offsets in bytes from the file start) and what it holds."""

    start_ns: int
    end_ns: int
    offset: int                     # of the chunk record's opcode byte
    length: int                     # of the whole chunk record
    message_index_offsets: dict[int, int]  # channel id -> offset of its MessageIndex record
    message_index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


def chunk_index(index: ChunkIndex) -> bytes:
    offsets = b"".join(struct.pack("<HQ", cid, off) for cid, off in index.message_index_offsets.items())
    return record(OP_CHUNK_INDEX, struct.pack("<QQQQI", index.start_ns, index.end_ns, index.offset,
                                              index.length, len(offsets)) + offsets
                  + struct.pack("<Q", index.message_index_length) + string(index.compression)
                  + struct.pack("<QQ", index.compressed_size, index.uncompressed_size))


@dataclass(frozen=True)
class Statistics:
    """Summary statistics; times are log times in ns, counts per channel id."""

    message_count: int
    schema_count: int
    channel_count: int
    chunk_count: int
    start_ns: int
    end_ns: int
    channel_message_counts: dict[int, int]


def statistics(stats: Statistics) -> bytes:
    counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in sorted(stats.channel_message_counts.items()))
    return record(OP_STATISTICS, struct.pack("<QHIIIIQQI", stats.message_count, stats.schema_count,
                                             stats.channel_count, 0, 0, stats.chunk_count,
                                             stats.start_ns, stats.end_ns, len(counts)) + counts)


def summary_offset(group_op: int, start: int, length: int) -> bytes:
    return record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", group_op, start, length))


def data_end(data_crc: int) -> bytes:
    return record(OP_DATA_END, struct.pack("<I", data_crc))


def footer_body(summary_start: int, summary_offset_start: int) -> bytes:
    """The footer record up to (excluding) its CRC field, which covers the summary and these bytes."""
    return struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, summary_offset_start)


# ---------------------------------------------------------------------------------------------
# Decoding

class Cursor:
    """Bounded reader over one record body."""

    def __init__(self, buf: bytes | memoryview, pos: int = 0, end: int | None = None) -> None:
        self.buf, self.pos = buf, pos
        self.end = len(buf) if end is None else end

    def take(self, size: int) -> bytes:
        if size < 0 or self.pos + size > self.end:
            raise RecordError(f"field of {size} bytes overruns its record")
        data = bytes(self.buf[self.pos:self.pos + size])
        self.pos += size
        return data

    def unpack(self, fmt: str) -> tuple:
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))

    def u64(self) -> int:
        return self.unpack("Q")[0]

    def string(self) -> str:
        try:
            return self.take(self.unpack("I")[0]).decode("utf-8")
        except UnicodeDecodeError as err:
            raise RecordError(f"string is not utf-8 ({err.reason})") from err

    def sub(self) -> Cursor:
        """A cursor over the next length-prefixed (u32) field; this one moves past it."""
        (size,) = self.unpack("I")
        if size > self.end - self.pos:
            raise RecordError(f"field of {size} bytes overruns its record")
        sub = Cursor(self.buf, self.pos, self.pos + size)
        self.pos += size
        return sub

    def string_map(self) -> dict[str, str]:
        sub = self.sub()
        items = {}
        while sub.pos < sub.end:
            key = sub.string()
            items[key] = sub.string()
        return items

    def rest(self) -> bytes:
        return self.take(self.end - self.pos)


def iter_records(buf: bytes | memoryview) -> Iterator[tuple[int, int, Cursor]]:
    """(opcode, offset, body cursor) of each record in ``buf`` (a chunk's records).

    Raises RecordError for a record whose length overruns ``buf``.
    """
    pos = 0
    while pos < len(buf):
        if pos + RECORD_HEAD > len(buf):
            raise RecordError(f"record header at {pos} is cut off")
        op, size = struct.unpack_from("<BQ", buf, pos)
        if size > len(buf) - pos - RECORD_HEAD:
            raise RecordError(f"record 0x{op:02x} at {pos} claims {size} bytes, more than its chunk holds")
        yield op, pos, Cursor(buf, pos + RECORD_HEAD, pos + RECORD_HEAD + size)
        pos += RECORD_HEAD + size


@dataclass(frozen=True)
class SchemaRecord:
    """A message definition: name (``pkg/msg/Type``), encoding (``ros2msg``), text as bytes."""

    schema_id: int
    name: str
    encoding: str
    data: bytes


def parse_schema(body: Cursor) -> SchemaRecord:
    (sid,) = body.unpack("H")
    name, encoding = body.string(), body.string()
    return SchemaRecord(sid, name, encoding, body.take(body.unpack("I")[0]))


@dataclass(frozen=True)
class ChannelRecord:
    """A topic: its schema, message encoding (``cdr``) and string metadata (QoS, type hash)."""

    channel_id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


def parse_channel(body: Cursor) -> ChannelRecord:
    cid, sid = body.unpack("HH")
    return ChannelRecord(cid, sid, body.string(), body.string(), body.string_map())


@dataclass(frozen=True)
class MessageRecord:
    """One message; times in ns, ``data`` the serialized (CDR) bytes."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


def parse_message(body: Cursor) -> MessageRecord:
    cid, seq, log_time, publish_time = body.unpack("HIQQ")
    return MessageRecord(cid, seq, log_time, publish_time, body.rest())


@dataclass(frozen=True)
class ChunkHeader:
    """A chunk record's fields before its compressed records (which start at ``data_offset``)."""

    start_ns: int
    end_ns: int
    uncompressed_size: int
    crc: int
    compression: str
    data_offset: int                # from the record's opcode byte
    compressed_size: int


def parse_chunk_header(body: Cursor) -> ChunkHeader:
    """Fields of a chunk whose body cursor starts at the chunk's first field."""
    body_start = body.pos
    start_ns, end_ns, usize, crc = body.unpack("QQQI")
    compression = body.string()
    (csize,) = body.unpack("Q")
    if csize != body.end - body.pos:
        raise RecordError(f"chunk holds {body.end - body.pos} bytes of records but says {csize}")
    if compression not in CHUNK_COMPRESSIONS:
        raise RecordError(f"unknown chunk compression {compression[:20]!r}")
    return ChunkHeader(start_ns, end_ns, usize, crc, compression, body.pos - body_start + RECORD_HEAD, csize)


def parse_chunk_index(body: Cursor) -> ChunkIndex:
    start_ns, end_ns, offset, length = body.unpack("QQQQ")
    sub = body.sub()
    offsets = {}
    while sub.pos < sub.end:
        cid, off = sub.unpack("HQ")
        offsets[cid] = off
    mi_length = body.u64()
    compression = body.string()
    csize, usize = body.unpack("QQ")
    return ChunkIndex(start_ns, end_ns, offset, length, offsets, mi_length, compression, csize, usize)


def parse_statistics(body: Cursor) -> Statistics:
    count, schemas, channels, _, _, chunks, start_ns, end_ns = body.unpack("QHIIIIQQ")
    sub = body.sub()
    counts = {}
    while sub.pos < sub.end:
        cid, n = sub.unpack("HQ")
        counts[cid] = n
    return Statistics(count, schemas, channels, chunks, start_ns, end_ns, counts)
