"""CRCs in what we write, recovery past damage, strict mode, crash-safe recording and reindex."""

import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import StoragePlugin
from small_bags import TOPICS, frame_messages, read_all, write_mcap_bag, write_sqlite_bag

from ccnext_core.bags.io import TYPESTORE, BagReader, BagWriter, reindex_bag
from ccnext_core.bags.mcap_reader import McapFile
from ccnext_core.errors import BagError

mcap_reader = pytest.importorskip("mcap.reader")


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _chunks(mcap: Path):
    file = McapFile(mcap, lambda damage: None)
    try:
        return sorted(file.chunks, key=lambda c: c.offset)
    finally:
        file.close()


def _flip(path: Path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x10
    path.write_bytes(bytes(data))


def test_written_bags_carry_chunk_and_data_crcs_that_mcap_validates(tmp_path):
    bag = write_mcap_bag(tmp_path / "bag", frames=4)
    with _mcap(bag).open("rb") as f:
        reader = mcap_reader.make_reader(f, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == 16
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) == 4
    with BagReader(bag) as ours:
        assert ours.verify() == []
    data = _mcap(bag).read_bytes()
    for chunk in _chunks(_mcap(bag)):
        crc = struct.unpack_from("<I", data, chunk.offset + 9 + 24)[0]
        assert crc != 0
    with Reader(bag) as rosbags_reader:
        assert sum(1 for _ in rosbags_reader.messages()) == 16


def test_flipped_byte_in_a_chunk_skips_that_chunk_only(tmp_path):
    bag = write_mcap_bag(tmp_path / "bag", frames=6)
    clean, _ = read_all(bag)
    chunk = _chunks(_mcap(bag))[2]
    _flip(_mcap(bag), chunk.offset + chunk.length - 20)  # inside the compressed records
    messages, damage = read_all(bag)
    assert len(damage) == 1 and damage[0].messages_lost
    assert (damage[0].start, damage[0].end) == (chunk.offset, chunk.offset + chunk.length)
    assert damage[0].first_ns == chunk.start_ns and damage[0].last_ns == chunk.end_ns
    assert damage[0].reason in ("CRC mismatch",) or damage[0].reason.startswith("decompression error")
    end = chunk.offset + chunk.length
    assert damage[0].describe().startswith(f"skipped chunk at bytes {chunk.offset}-{end} "
                                           f"(messages {chunk.start_ns}..{chunk.end_ns}): ")
    lost = [m for m in clean if chunk.start_ns <= m[1] <= chunk.end_ns]
    assert len(lost) == 4 and messages == [m for m in clean if m not in lost]
    with pytest.raises(BagError, match=r"skipped chunk at bytes .*strict"):
        read_all(bag, strict=True)


def test_damaged_summary_is_read_around_by_scanning(tmp_path):
    bag = write_mcap_bag(tmp_path / "bag", frames=3)
    clean, _ = read_all(bag)
    size = _mcap(bag).stat().st_size
    _flip(_mcap(bag), size - 60)  # in the summary (statistics / summary offsets)
    messages, damage = read_all(bag)
    assert messages == clean
    assert [(d.what, d.status) for d in damage] == [("summary", "recovered")]


@pytest.mark.parametrize("byte", [0x13, 0x3F, 0x7F])
def test_huge_length_in_the_summary_is_no_memory_error(tmp_path, byte):
    bag = write_mcap_bag(tmp_path / "bag", frames=3)
    data = bytearray(_mcap(bag).read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 37 + 9)[0]
    data[summary_start + 8] = byte  # top byte of the first summary record's length
    _mcap(bag).write_bytes(bytes(data))
    messages, damage = read_all(bag)
    assert len(messages) == 12 and damage[0].what == "summary"


def test_mcap_holding_only_its_magic_is_one_bag_error(tmp_path):
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(BagError, match=r"magic.mcap: not a bag .*only its magic"):
        BagReader(path)


def test_truncated_recording_keeps_every_complete_chunk(tmp_path):
    bag = write_mcap_bag(tmp_path / "bag", frames=5)
    clean, _ = read_all(bag)
    chunks = _chunks(_mcap(bag))
    data = _mcap(bag).read_bytes()
    _mcap(bag).write_bytes(data[:chunks[3].offset + 30])  # cut inside the fourth chunk
    messages, damage = read_all(bag)
    assert messages == clean[:12]
    assert [d.reason.split(" (")[0] for d in damage] == ["truncated"]


def test_rosbags_written_chunks_without_crc_are_read_and_listed_unchecked(tmp_path):
    path = tmp_path / "old"
    writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    topic, log_time, data, msgtype = frame_messages(1)[2]
    writer.write(writer.add_connection(topic, msgtype, typestore=TYPESTORE), log_time, data)
    writer.close()
    with BagReader(path) as reader:
        assert [m.data for m in reader.messages()] == [data]
        assert reader.damage_found == []
        checked = reader.verify()
    assert [(d.status, d.what) for d in checked] == [("unchecked", "chunk")]
    assert "unchecked chunk at bytes" in checked[0].describe()


def test_corrupt_sqlite_bag_is_a_bag_error_or_partial_never_a_traceback(tmp_path):
    bag = write_sqlite_bag(tmp_path / "sql", frames=6)
    clean, _ = read_all(bag)
    db3 = next(bag.glob("*.db3"))
    data = db3.read_bytes()
    db3.write_bytes(data[:len(data) // 2])
    try:
        messages, damage = read_all(bag)
    except BagError as err:
        assert "sql" in str(err)
    else:
        assert damage and set(messages) < set(clean)
    db3.write_bytes(b"SQLite format 3\x00" + bytes(range(256)) * 8)
    with pytest.raises(BagError, match=r"sql.*sqlite3"):
        BagReader(bag)


def test_sqlite_bag_reads_like_the_mcap_one(tmp_path):
    mcap, _ = read_all(write_mcap_bag(tmp_path / "m", frames=3))
    sql, damage = read_all(write_sqlite_bag(tmp_path / "s", frames=3))
    assert sql == mcap and damage == []


_RECORDER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[2])
    from small_bags import frame_messages
    from ccnext_core.bags.io import BagWriter
    writer = BagWriter(sys.argv[1], chunk_interval_s=0.5)
    messages = frame_messages(6)
    for n, (topic, log_time, data, msgtype) in enumerate(messages):
        writer.write(topic, log_time, data, msgtype)
        if n < len(messages) - 1:
            writer.flush()
            print(n + 1, flush=True)
    time.sleep(60)  # the last message stays in the open chunk: SIGKILL loses it
""")


def test_sigkilled_recording_is_reindexed_for_rosbags_and_mcap(tmp_path):
    bag = tmp_path / "killed"
    test_dir = str(Path(__file__).resolve().parents[1])
    child = subprocess.Popen([sys.executable, "-c", _RECORDER, str(bag), test_dir],
                             stdout=subprocess.PIPE, text=True)
    try:
        flushed = 0
        for line in child.stdout:
            flushed = int(line)
            if flushed == 23:
                break
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    assert flushed == 23 and not (bag / "metadata.yaml").exists()
    with pytest.raises(Exception):  # noqa: B017 - whatever rosbags raises for a footer-less file
        Reader(bag).open()
    line = reindex_bag(bag)
    assert "23 messages on 4 topics" in line and "0 damaged" in line
    expected = frame_messages(6)[:23]
    with Reader(bag) as reader:
        got = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    assert got == [(topic, t, data) for topic, t, data, _ in expected]
    with _mcap(bag).open("rb") as f:
        seeking = mcap_reader.make_reader(f, validate_crcs=True)
        assert seeking.get_summary() is not None
        assert sum(1 for _ in seeking.iter_messages()) == 23
    with BagReader(bag) as reader:
        assert {t.topic: t.count for t in reader.topics} == {t: 6 if t != TOPICS[-1] else 5 for t in TOPICS}
        assert reader.verify() == []


def test_chunk_interval_flushes_while_recording(tmp_path):
    messages = frame_messages(3)
    writer = BagWriter(tmp_path / "rec", chunk_interval_s=1e-6)
    for topic, log_time, data, msgtype in messages[:5]:
        # Each message more than the interval after the last flush, which is what flushes it: written
        # back to back, a fast CPU wrote the fifth within the microsecond (it failed 2 of 3 full runs on
        # a quiet AMD EPYC).
        time.sleep(0.002)
        writer.write(topic, log_time, data, msgtype)
    crashed = tmp_path / "crashed"
    shutil.copytree(tmp_path / "rec", crashed)  # what a SIGKILL now would leave
    writer.close()
    reindex_bag(crashed)
    got, damage = read_all(crashed)
    assert got == [(t, lt, d) for t, lt, d, _ in messages[:5]] and damage == []


def test_reindex_drops_damaged_chunks_and_reports_them(tmp_path):
    bag = write_mcap_bag(tmp_path / "bag", frames=4)
    chunk = _chunks(_mcap(bag))[1]
    data = bytearray(_mcap(bag).read_bytes())
    data[chunk.offset + chunk.length - 10] ^= 0xFF
    _mcap(bag).write_bytes(bytes(data[:len(data) - 100]))  # and no footer
    line = reindex_bag(bag)
    assert "12 messages on 4 topics" in line and "1 damaged chunk(s) dropped" in line
    messages, damage = read_all(bag)
    assert len(messages) == 12 and damage == []
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    with pytest.raises(BagError):
        reindex_bag(empty)


def test_sqlite_bag_is_reindexed_and_verified(tmp_path):
    bag = write_sqlite_bag(tmp_path / "sql", frames=3)
    (bag / "metadata.yaml").unlink()
    assert "12 messages on 4 topics in 1 file(s)" in reindex_bag(bag)
    with Reader(bag) as reader:
        assert reader.message_count == 12 and len(reader.topics) == 4
    with BagReader(bag) as ours:
        assert ours.verify() == []
