"""A damage-tolerant reader of one MCAP file: verifies every chunk, skips what is broken.

Opening reads the summary (schemas, channels, chunk indexes, statistics) when the footer and the
summary CRC are intact; otherwise it scans the data section record by record, and after a record
whose length cannot be right it resynchronises on the next plausible chunk record (opcode 0x06
whose header fields agree with its length). A chunk is decompressed and its CRC checked before
any of its messages is handed out; a chunk that fails (CRC mismatch, decompression error, bad
record length, truncated) is reported as a ``Damage`` and skipped, and reading goes on with the
next one. Chunks written with CRC 0 (rosbags, older versions of this project) are read unchecked.

Every length field is bounded by the file size before it is used. The file is read with
``os.pread`` (no memory map: a mapped file that shrinks under the reader, e.g. a bag being
rewritten or truncated, kills the process with SIGBUS); a read that comes back shorter than the
size the file had when opened raises ``FileShrankError``, a ``BagError``. Nothing larger than one
chunk is ever held in memory, and no chunk larger than ``MAX_CHUNK_BYTES`` uncompressed (two of the
largest messages a tool accepts): a chunk announcing more is damage without being decompressed, and
decompression (zstd, lz4) stops one byte past the announced size, so a bomb lying about its size
costs no more than what it announced. The file is opened ``O_NONBLOCK`` and checked to be a regular
file, so a FIFO in a bag folder is an error, never a blocked open.
"""

from __future__ import annotations

import heapq
import os
import stat
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame

from ccnext_core.errors import BagError
from ccnext_core.paths import check_regular_file, kind_of
from ccnext_core.stereo.image_encoding import DEFAULT_MAX_PIXELS

from . import mcap_records as rec
from .damage import RECOVERED, SKIPPED, UNCHECKED, Damage
from .mcap_records import ChannelRecord, ChunkHeader, Cursor, MessageRecord, RecordError, SchemaRecord
from .zstd_compat import zstd

_MAX_UNCOMPRESSED = 1 << 34          # no chunk of a real bag is near this; a larger size is a flipped bit
# The largest message a tool accepts: an image of the node's max_image_pixels at 4 bytes a pixel (rgba8,
# 32FC1: the widest supported encoding), plus 1 MiB for its header, row padding and a camera_info.
MAX_MESSAGE_BYTES = DEFAULT_MAX_PIXELS * 4 + (1 << 20)
# Writers close a chunk once it passes their chunk size (ours 1 MiB, rosbag2's presets a few MiB), so a
# chunk holds at most one message more than that: two of the largest messages is generous. A chunk
# whose declared or real uncompressed size is over this is damage, never decoded (a decompression bomb
# or a flipped size field would otherwise take gigabytes).
MAX_CHUNK_BYTES = 2 * MAX_MESSAGE_BYTES
_CHUNK_HEADER_MAX = 9 + 8 + 8 + 8 + 4 + 4 + 8 + 8
_DECOMPRESS_ERRORS = (zstd.ZstdError, RuntimeError, ValueError, EOFError, MemoryError)


class FileShrankError(BagError):
    """The file became shorter while it was read (truncated or rewritten by another process)."""


class FileBytes:
    """Read-only byte ranges of a file by ``os.pread``, indexed like ``bytes``.

    ``view[i]`` is an int, ``view[a:b]`` bytes clipped to the size the file had when opened (as a
    memory map would be); a read that the file can no longer satisfy raises ``FileShrankError``.
    """

    _FIND_BLOCK = 1 << 20

    def __init__(self, path: Path) -> None:
        self.path = path
        # O_NONBLOCK: opening a FIFO must not wait for a writer; fstat then refuses anything but a file
        self._fd = -1
        try:
            self._fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        except OSError as err:
            check_regular_file(path, "bag file", BagError)   # names a socket or device for what it is
            raise BagError(f"bag file {path} cannot be read: {err.strerror or err}") from err
        info = os.fstat(self._fd)
        if not stat.S_ISREG(info.st_mode):
            self.close()
            raise BagError(f"bag file {path} is {kind_of(info.st_mode)}, not a regular file")
        self.size = info.st_size

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __len__(self) -> int:
        return self.size

    def read(self, start: int, stop: int) -> bytes:
        """Bytes [start, stop) clipped to the opening size; FileShrankError when the file is shorter now."""
        start, stop = max(0, start), min(stop, self.size)
        if stop <= start:
            return b""
        try:
            data = os.pread(self._fd, stop - start, start)
        except OSError as err:          # EIO of a failing disk: pread's error names no file
            raise BagError(f"{self.path}: cannot read bytes {start}-{stop}: {err.strerror or err}") from err
        if len(data) < stop - start:
            now = os.fstat(self._fd).st_size
            raise FileShrankError(f"{self.path}: the file shrank while it was read ({self.size} bytes when "
                                  f"opened, {now} now): another process truncated or rewrote it")
        return data

    def __getitem__(self, key: int | slice) -> int | bytes:
        if isinstance(key, slice):
            start, stop, step = key.indices(self.size)
            if step != 1:
                raise ValueError("FileBytes slices take no step")
            return self.read(start, stop)
        index = key + self.size if key < 0 else key
        if not 0 <= index < self.size:
            raise IndexError("FileBytes index out of range")
        return self.read(index, index + 1)[0]

    def unpack(self, fmt: str, pos: int) -> tuple:
        """``struct.unpack_from(fmt, file, pos)``; struct.error when the file ends inside it."""
        return struct.unpack(fmt, self.read(pos, pos + struct.calcsize(fmt)))

    def find(self, sub: bytes, start: int = 0) -> int:
        """Offset of the first ``sub`` at or after ``start``; -1 when none."""
        pos = max(0, start)
        while pos < self.size:
            block = self.read(pos, pos + self._FIND_BLOCK + len(sub) - 1)
            found = block.find(sub)
            if found >= 0:
                return pos + found
            pos += self._FIND_BLOCK
        return -1


class ChunkDamage(Exception):
    """A chunk failed its checks; ``reason`` is the short cause ('CRC mismatch', ...)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class ChunkRef:
    """Where a chunk record lies and what the index or its header says about it."""

    offset: int
    length: int                     # of the whole record, opcode included
    start_ns: int | None
    end_ns: int | None
    channels: frozenset[int] | None = None   # channel ids it holds, when an index says so
    header: ChunkHeader | None = None  # once read
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # filled by load(with_index)


def decompress(data: bytes, compression: str, size: int, limit: int = MAX_CHUNK_BYTES) -> bytes:
    """Chunk records of ``size`` bytes; ChunkDamage when they do not come out as announced.

    Never produces more than ``min(size, limit) + 1`` bytes (bounded streaming decompressors), so a
    chunk announcing or expanding to more than ``limit`` bytes costs no more memory than the limit.
    """
    if size > limit:
        raise ChunkDamage(f"uncompressed size {size} bytes is over the limit of {limit} bytes (a message "
                          f"is at most {MAX_MESSAGE_BYTES} bytes); not decompressed")
    try:
        if compression == "zstd":
            decompressor = zstd.ZstdDecompressor()
            out = decompressor.decompress(data, max_length=size + 1)
            if not decompressor.eof:
                raise ChunkDamage("decompression error (data ends early or is longer than announced)")
        elif compression == "lz4":
            decompressor = lz4.frame.LZ4FrameDecompressor()
            out = decompressor.decompress(data, max_length=size + 1)
            if not decompressor.eof:
                raise ChunkDamage("decompression error (data ends early or is longer than announced)")
        else:
            out = data
    except _DECOMPRESS_ERRORS as err:
        raise ChunkDamage(f"decompression error ({err})") from err
    if len(out) != size:
        raise ChunkDamage(f"decompression error ({len(out)} bytes, header says {size})")
    return out


class McapFile:
    """One MCAP file opened for damage-tolerant reading; ``report`` receives each ``Damage`` once.

    Raises ``BagError`` when the file is no MCAP file at all (bad magic, only the magic bytes).
    """

    def __init__(self, path: Path, report: Callable[[Damage], None]) -> None:
        self.path, self._report = path, report
        self.schemas: dict[int, SchemaRecord] = {}
        self.channels: dict[int, ChannelRecord] = {}
        self.chunks: list[ChunkRef] = []
        self.loose: list[tuple[int, int]] = []     # (offset, length) of messages outside chunks
        self._loose_keys: list[tuple[int, int]] = []   # (log time, channel id) of each, read lazily
        self.counts: dict[int, int] | None = None  # messages per channel, when known
        self.start_ns = self.end_ns = None
        self.summary_ok = False
        self.data_end = 0               # offset of the DataEnd record (0: none found)
        self._reported: set[int] = set()       # start offsets of the damage reported
        self._reported_ends: set[int] = set()
        self._mm = FileBytes(path)
        self._size = self._mm.size
        if self._size < len(rec.MAGIC):
            self._mm.close()
            raise BagError(f"{path}: not an MCAP file ({self._size} bytes, no MCAP magic)")
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if not self._mm.closed:
            self._mm.close()

    # -- opening ---------------------------------------------------------------------------------

    def _open(self) -> None:
        mm, size = self._mm, self._size
        if size <= len(rec.MAGIC) + rec.RECORD_HEAD and mm[:8] == rec.MAGIC:
            raise BagError(f"{self.path}: not a bag (an MCAP file holding only its magic bytes, no records)")
        if size <= len(rec.MAGIC) + rec.RECORD_HEAD:
            raise BagError(f"{self.path}: not an MCAP file (bad magic bytes)")
        if mm[:8] != rec.MAGIC:
            if mm[8] != rec.OP_HEADER or mm[size - 8:] != rec.MAGIC:
                raise BagError(f"{self.path}: not an MCAP file (bad magic bytes)")
            self._damage(0, 8, "bad magic bytes (the records after them are intact)", "magic", RECOVERED)
        problem = self._read_summary()
        if problem is None:
            self.summary_ok = True
            if not self.chunks:
                # an unchunked file (rosbag2's fastwrite preset): its messages are in the data section
                # and no index points at them; without this scan they would be silently lost
                self._scan()
            if self.counts is None:
                self._count_by_loading()
            return
        if problem:
            start, reason = problem
            self._damage(start, size, f"{reason}; messages read by scanning the data section",
                         "summary", RECOVERED)
        self._scan()
        if problem == () and self.data_end and mm[size - 8:] != rec.MAGIC:
            self._damage(self.data_end, size, "truncated (summary and footer missing; the data section "
                         "is complete)", "summary", RECOVERED)
        self._count_by_loading()

    def _damage(self, start: int, end: int, reason: str, what: str = "chunk", status: str = SKIPPED,
                first_ns: int | None = None, last_ns: int | None = None) -> None:
        if status != UNCHECKED:
            self._reported.add(start)
            self._reported_ends.add(end)
        self._report(Damage(self.path, start, end, first_ns, last_ns, reason, what, status))

    def _read_summary(self) -> tuple[int, str] | tuple[()] | None:
        """None when the summary was read; () when there is none to read; else (offset, reason)."""
        mm, size = self._mm, self._size
        footer_at = size - rec.FOOTER_SIZE
        if footer_at < 8 or mm[size - 8:] != rec.MAGIC:
            return ()                   # no footer: truncated or still being written (the scan says which)
        op, length, summary_start, offsets_start, crc = mm.unpack("<BQQQI", footer_at)
        if op != rec.OP_FOOTER or length != 20:
            return footer_at, "bad footer record"
        if summary_start == 0:
            return ()                   # a valid file without summary
        offsets_ok = offsets_start == 0 or summary_start <= offsets_start <= footer_at
        if not 8 < summary_start <= footer_at or not offsets_ok:
            return footer_at, "footer points outside the file"
        summary = mm[summary_start:footer_at]
        if crc and rec.crc32(mm[footer_at:footer_at + rec.RECORD_HEAD + 16], rec.crc32(summary)) != crc:
            return summary_start, "summary CRC mismatch"
        schemas, channels, chunks, stats = {}, {}, [], None
        try:
            for sop, _, body in rec.iter_records(summary):
                if sop == rec.OP_SCHEMA:
                    s = rec.parse_schema(body)
                    schemas[s.schema_id] = s
                elif sop == rec.OP_CHANNEL:
                    c = rec.parse_channel(body)
                    channels[c.channel_id] = c
                elif sop == rec.OP_CHUNK_INDEX:
                    chunks.append(rec.parse_chunk_index(body))
                elif sop == rec.OP_STATISTICS:
                    stats = rec.parse_statistics(body)
        except (RecordError, struct.error) as err:
            return summary_start, f"bad summary record ({err})"
        data_end = summary_start - rec.RECORD_HEAD - 4
        for index in chunks:
            if not (8 < index.offset and rec.RECORD_HEAD < index.length <= data_end - index.offset):
                return summary_start, "chunk index points outside the data section"
            at_offset = mm.unpack("<BQ", index.offset)
            if not crc and at_offset != (rec.OP_CHUNK, index.length - rec.RECORD_HEAD):
                return summary_start, "chunk index does not point at a chunk"
        self.schemas, self.channels = schemas, channels
        self.chunks = sorted((ChunkRef(c.offset, c.length, c.start_ns, c.end_ns,
                                       frozenset(c.message_index_offsets) or None) for c in chunks),
                             key=lambda c: c.offset)
        if mm[data_end] == rec.OP_DATA_END:
            self.data_end = data_end
        if stats is not None:
            self.counts = dict(stats.channel_message_counts)
            if stats.message_count:
                self.start_ns, self.end_ns = stats.start_ns, stats.end_ns
        return None

    def _chunk_header(self, pos: int, length: int) -> ChunkHeader:
        end = pos + rec.RECORD_HEAD + length
        # only the header fields (opcode, length, 4 numbers, a name of <= 8 bytes, a size), not the data
        head = Cursor(self._mm.read(pos, min(end, pos + _CHUNK_HEADER_MAX)), rec.RECORD_HEAD, end - pos)
        start_ns, end_ns, usize, crc = head.unpack("QQQI")
        (n,) = head.unpack("I")
        if n > 8:
            raise RecordError("bad compression name length")
        compression = head.take(n).decode("utf-8", errors="replace")
        (csize,) = head.unpack("Q")
        if csize != head.end - head.pos or compression not in rec.CHUNK_COMPRESSIONS \
                or usize > _MAX_UNCOMPRESSED or start_ns > end_ns:
            raise RecordError("chunk header fields disagree with its length")
        return ChunkHeader(start_ns, end_ns, usize, crc, compression, head.pos, csize)

    def _plausible_chunk(self, pos: int) -> bool:
        if pos + rec.RECORD_HEAD + 40 > self._size:
            return False
        op, length = self._mm.unpack("<BQ", pos)
        if op != rec.OP_CHUNK or length > self._size - pos - rec.RECORD_HEAD:
            return False
        try:
            self._chunk_header(pos, length)
        except (RecordError, struct.error):
            return False
        return True

    def _resync(self, pos: int) -> int:
        """Offset of the next plausible chunk record at or after ``pos`` (file size when none)."""
        while True:
            pos = self._mm.find(bytes([rec.OP_CHUNK]), pos)
            if pos < 0:
                return self._size
            if self._plausible_chunk(pos):
                return pos
            pos += 1

    def _scan(self) -> None:
        """Walk the data section record by record (no usable summary)."""
        mm, size = self._mm, self._size
        pos = 8
        while pos < size:
            if pos + rec.RECORD_HEAD > size:
                self._damage(pos, size, "truncated (file ends inside a record header)", "records")
                return
            op, length = mm.unpack("<BQ", pos)
            end = pos + rec.RECORD_HEAD + length
            if op == rec.OP_FOOTER or op == rec.OP_DATA_END:
                self.data_end = pos if op == rec.OP_DATA_END else self.data_end
                return
            if op not in rec.KNOWN_OPCODES or end > size:
                target = self._resync(pos + 1)
                truncated = end > size and op in rec.KNOWN_OPCODES and target == size
                reason = "truncated (file ends inside a record)" if truncated else "bad record length"
                first = last = None
                if op == rec.OP_CHUNK and pos + rec.RECORD_HEAD + 16 <= size:
                    first, last = mm.unpack("<QQ", pos + rec.RECORD_HEAD)
                self._damage(pos, target, reason, "chunk" if op == rec.OP_CHUNK else "records",
                             first_ns=first, last_ns=last)
                pos = target
                continue
            try:
                if op == rec.OP_CHUNK:
                    header = self._chunk_header(pos, length)
                    self.chunks.append(ChunkRef(pos, end - pos, header.start_ns, header.end_ns))
                elif op == rec.OP_SCHEMA:
                    self._add_schema(rec.parse_schema(Cursor(mm.read(pos, end), rec.RECORD_HEAD)))
                elif op == rec.OP_CHANNEL:
                    self._add_channel(rec.parse_channel(Cursor(mm.read(pos, end), rec.RECORD_HEAD)))
                elif op == rec.OP_MESSAGE:
                    message = rec.parse_message(Cursor(mm.read(pos, end), rec.RECORD_HEAD))
                    self.loose.append((pos, end - pos))
                    self._loose_keys.append((message.log_time, message.channel_id))
            except (RecordError, struct.error) as err:
                target = self._resync(pos + 1)
                self._damage(pos, target, f"bad record ({err})", "chunk" if op == rec.OP_CHUNK else "records")
                pos = target
                continue
            pos = end
        if not any(d_end == size for d_end in self._reported_ends):
            self._damage(size, size, "truncated (file ends without DataEnd and footer)", "end of file",
                         RECOVERED)

    def _add_schema(self, schema: SchemaRecord) -> None:
        self.schemas.setdefault(schema.schema_id, schema)

    def _add_channel(self, channel: ChannelRecord) -> None:
        self.channels.setdefault(channel.channel_id, channel)

    def _count_by_loading(self) -> None:
        """Messages per channel and time range by reading every chunk (no statistics to trust)."""
        counts: dict[int, int] = {}
        times = []
        for _, message in self._messages(None):
            counts[message.channel_id] = counts.get(message.channel_id, 0) + 1
            times.append(message.log_time)
        self.counts = counts
        if times:
            self.start_ns, self.end_ns = min(times), max(times)

    # -- reading -----------------------------------------------------------------------------------

    def load(self, chunk: ChunkRef) -> list[MessageRecord]:
        """The messages of a chunk after every check; ChunkDamage when one fails."""
        mm, size = self._mm, self._size
        if chunk.offset + chunk.length > size:
            raise ChunkDamage("truncated")
        try:
            op, length = mm.unpack("<BQ", chunk.offset)
            if op != rec.OP_CHUNK or rec.RECORD_HEAD + length != chunk.length:
                raise ChunkDamage("bad record length (chunk index and record disagree)")
            header = self._chunk_header(chunk.offset, length)
        except (RecordError, struct.error) as err:
            raise ChunkDamage(f"bad chunk header ({err})") from err
        chunk.header, chunk.index = header, {}
        start = chunk.offset + header.data_offset
        records = decompress(mm[start:start + header.compressed_size], header.compression,
                             header.uncompressed_size)
        if header.crc and rec.crc32(records) != header.crc:
            raise ChunkDamage("CRC mismatch")
        messages = []
        try:
            for op, pos, body in rec.iter_records(records):
                if op == rec.OP_MESSAGE:
                    message = rec.parse_message(body)
                    messages.append(message)
                    chunk.index.setdefault(message.channel_id, []).append((message.log_time, pos))
                elif op == rec.OP_SCHEMA:
                    self._add_schema(rec.parse_schema(body))
                elif op == rec.OP_CHANNEL:
                    self._add_channel(rec.parse_channel(body))
        except (RecordError, struct.error) as err:
            raise ChunkDamage(f"bad record length inside the chunk ({err})") from err
        unknown = {m.channel_id for m in messages} - set(self.channels)
        if unknown:
            raise ChunkDamage(f"messages on undeclared channel {min(unknown)}")
        return messages

    def loose_messages(self) -> Iterator[MessageRecord]:
        """Messages written outside any chunk (unchunked MCAP files), in file order, one at a time."""
        for number in range(len(self.loose)):
            yield self._loose_message(number)

    def _loose_message(self, number: int) -> MessageRecord:
        offset, length = self.loose[number]
        return rec.parse_message(Cursor(self._mm.read(offset, offset + length), rec.RECORD_HEAD))

    def chunk_record(self, chunk: ChunkRef) -> bytes:
        """The raw bytes of a chunk record (for copying a verified chunk into a new file)."""
        return self._mm[chunk.offset:chunk.offset + chunk.length]

    def _skip(self, chunk: ChunkRef, damage: ChunkDamage) -> None:
        if chunk.offset not in self._reported:
            self._damage(chunk.offset, chunk.offset + chunk.length, damage.reason, "chunk",
                         first_ns=chunk.start_ns, last_ns=chunk.end_ns)

    def _messages(self, channel_ids: set[int] | None, start_ns: int | None = None,
                  ) -> Iterator[tuple[tuple[int, int, int], MessageRecord]]:
        """((log_time, chunk number, position), message) in log-time order, from ``start_ns`` on."""
        def wanted(message: MessageRecord) -> bool:
            return ((channel_ids is None or message.channel_id in channel_ids)
                    and (start_ns is None or message.log_time >= start_ns))

        # loose messages go in as keys only and are read when their turn comes: an unchunked file
        # is never held in memory whole
        heap: list = sorted(((log_time, -1, number), None)
                            for number, (log_time, cid) in enumerate(self._loose_keys)
                            if (channel_ids is None or cid in channel_ids)
                            and (start_ns is None or log_time >= start_ns))
        order = sorted(range(len(self.chunks)),
                       key=lambda i: (self.chunks[i].start_ns or 0, self.chunks[i].offset))
        for number in order:
            chunk = self.chunks[number]
            if channel_ids is not None and chunk.channels is not None and not chunk.channels & channel_ids:
                continue
            if start_ns is not None and chunk.end_ns is not None and chunk.end_ns < start_ns:
                continue  # wholly before the wanted time: not even decompressed
            while heap and chunk.start_ns is not None and heap[0][0][0] < chunk.start_ns:
                yield self._popped(heap)
            if chunk.offset in self._reported:
                continue
            try:
                messages = self.load(chunk)
            except ChunkDamage as damage:
                self._skip(chunk, damage)
                continue
            for position, message in enumerate(messages):
                if wanted(message):
                    heapq.heappush(heap, ((message.log_time, number, position), message))
        while heap:
            yield self._popped(heap)

    def _popped(self, heap: list) -> tuple[tuple[int, int, int], MessageRecord]:
        key, message = heapq.heappop(heap)
        return key, self._loose_message(key[2]) if message is None else message

    def messages(self, channel_ids: set[int] | None, start_ns: int | None = None,
                 ) -> Iterator[tuple[tuple[int, int, int], MessageRecord]]:
        """Verified messages of the given channels (all: None) in log-time order, those logged at or
        after ``start_ns`` (all: None); damage is reported."""
        return self._messages(channel_ids, start_ns)

    def verify(self) -> list[Damage]:
        """Check every chunk (CRC, decompression, record lengths) and the data-section CRC.

        New damage goes to ``report`` as usual; returns one "unchecked" entry per chunk that was
        written without a CRC (read, but not verifiable).
        """
        unchecked = []
        damaged_before = len(self._reported)
        for chunk in self.chunks:
            if chunk.offset in self._reported:
                continue
            try:
                self.load(chunk)
            except ChunkDamage as damage:
                self._skip(chunk, damage)
                continue
            if chunk.header is not None and not chunk.header.crc:
                unchecked.append(Damage(self.path, chunk.offset, chunk.offset + chunk.length, chunk.start_ns,
                                        chunk.end_ns, "written without a CRC, read unchecked", "chunk",
                                        UNCHECKED))
        if self.summary_ok and self.data_end and not unchecked and len(self._reported) == damaged_before == 0:
            (stored,) = self._mm.unpack("<I", self.data_end + rec.RECORD_HEAD)
            if stored and rec.crc32(self._mm[:self.data_end]) != stored:
                self._damage(0, self.data_end, "data section CRC mismatch outside the chunks "
                             "(every chunk verified, no message lost)", "data section", RECOVERED)
        return unchecked
