"""MCAP files with decompression bombs, written without ever holding the uncompressed bytes.

One intact chunk of small stereo-like messages before and after the bomb, so a test can check that
the readable rest survives. The bomb chunk holds one message record of ``real`` bytes of zeros
compressed with zstd or lz4 (streaming, 16 MiB at a time); its header announces ``declared`` bytes.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import lz4.frame

from ccnext_core.bags import mcap_records as rec
from ccnext_core.bags.mcap_writer import McapWriter
from ccnext_core.bags.zstd_compat import zstd

GIB = 1 << 30
_BLOCK = 16 << 20
TOPIC = "/bomb/data"


def _compressed_zeros(compression: str, head: bytes, zeros: int) -> tuple[bytes, int]:
    """(``head`` + ``zeros`` zero bytes compressed, CRC-32 of the uncompressed bytes)."""
    crc = zlib.crc32(head)
    if compression == "zstd":
        compressor = zstd.ZstdCompressor()
        parts = [compressor.compress(head)]
    else:
        compressor = lz4.frame.LZ4FrameCompressor()
        parts = [compressor.begin(), compressor.compress(head)]
    block = bytes(_BLOCK)
    left = zeros
    while left:
        piece = block if left >= _BLOCK else bytes(left)
        crc = zlib.crc32(piece, crc)
        parts.append(compressor.compress(piece))
        left -= len(piece)
    parts.append(compressor.flush())
    return b"".join(parts), crc & 0xFFFFFFFF


def write_bomb(path: Path, compression: str, real: int, declared: int | None = None) -> Path:
    """A bare .mcap at ``path``: intact chunk, bomb chunk (``real`` uncompressed bytes, header says
    ``declared``, default ``real``), intact chunk; summary and footer intact."""
    out = McapWriter(path, compression="zstd")
    schema = out.add_schema("std_msgs/msg/String", "ros2msg", b"string data")
    channel = out.add_channel(TOPIC, schema, "cdr", {})
    for t in (1, 2):
        out.write_message(channel, t * 1000, b"\x00\x01\x00\x00" + b"small")
    out.flush()
    data_len = real - rec.RECORD_HEAD - 22
    head = struct.pack("<BQHIQQ", rec.OP_MESSAGE, 22 + data_len, channel, 0, 5000, 5000)
    compressed, crc = _compressed_zeros(compression, head, data_len)
    usize = real if declared is None else declared
    body = (struct.pack("<QQQI", 5000, 5000, usize, crc) + rec.string(compression)
            + struct.pack("<Q", len(compressed)) + compressed)
    out.write_chunk(struct.pack("<BQ", rec.OP_CHUNK, len(body)) + body, 5000, 5000, {channel: [(5000, 0)]},
                    compression, len(compressed), usize)
    for t in (8, 9):
        out.write_message(channel, t * 1000, b"\x00\x01\x00\x00" + b"small")
    out.close()
    return path
