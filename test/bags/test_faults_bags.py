"""Fault catalogue of the bag storage layer (issue 23, "Nothing lost, nothing hung, nothing unbounded").

Which issue item each test covers:
- item 5 (never destroy the only copy), reindex:
  test_reindex_of_nothing_recoverable_leaves_the_file_byte_identical,
  test_reindex_of_a_dir_with_nothing_recoverable_changes_nothing,
  test_reindex_keeps_the_original_when_the_copy_would_hold_less,
  test_reindex_failure_or_interrupt_keeps_the_original_and_removes_the_copy,
  test_reindex_replaces_through_a_fsynced_tmp_beside_the_original,
  test_reindex_still_rewrites_a_recording_killed_before_its_first_message,
  test_reindex_replaces_a_stale_copy_of_an_interrupted_run
- item 6 (never touch anything outside the output), reindex and BagWriter (record, convert):
  test_reindex_refuses_a_symlinked_bag_folder, test_reindex_refuses_symlinks_inside_the_bag,
  test_bag_writer_refuses_a_symlinked_output
- item 3 (no blocking read of a user path), BagReader / reindex in ccnext_core/bags/io.py:
  test_bag_path_that_is_a_fifo_or_socket_is_one_error_at_once,
  test_fifo_inside_a_bag_folder_never_blocks (subprocess with a deadline: the old code blocked)
- bounded chunk decompression (zstd and lz4):
  test_chunk_announcing_more_than_the_limit_is_damage_never_decoded,
  test_lz4_chunk_expanding_past_its_announced_size_is_damage,
  test_chunk_limit_derives_from_the_largest_message
  (peak RSS of the CLI on the bombs: test/bag_tools/test_faults_bag_cli.py)
- nothing lost / nothing unbounded (found on the way, storage layer): an unchunked MCAP file
  (rosbag2 fastwrite) with a summary read as empty: test_unchunked_mcap_with_a_summary_is_read_whole;
  its messages all held in memory at once: test_unchunked_mcap_is_read_one_message_at_a_time
- clear: text from a file escaped: test_damage_line_escapes_control_characters_from_the_file
- clear: every error about a file names the file: test_undecodable_message_error_names_the_bag (the old
  code let rosbags' SerdeError out unnamed, a traceback in the tools), and
  asserted in the FIFO, symlink and damage tests.
Guards, not failures of the old code: test_reindex_still_rewrites_a_recording_killed_before_its_first_message
and test_reindex_replaces_a_stale_copy_of_an_interrupted_run (the old behaviour kept),
test_chunk_limit_derives_from_the_largest_message (the limit's derivation).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from bag_bombs import GIB, TOPIC, write_bomb
from small_bags import read_all, write_mcap_bag

from ccnext_core.bags.damage import Damage
from ccnext_core.bags.io import BagReader, BagWriter, reindex_bag
from ccnext_core.bags.mcap_reader import MAX_CHUNK_BYTES, MAX_MESSAGE_BYTES, McapFile
from ccnext_core.bags.mcap_writer import McapWriter
from ccnext_core.errors import BagError
from ccnext_core.stereo.image_encoding import DEFAULT_MAX_PIXELS

REPO = Path(__file__).resolve().parents[2]


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _chunks(mcap: Path):
    file = McapFile(mcap, lambda damage: None)
    try:
        return sorted(file.chunks, key=lambda c: c.offset)
    finally:
        file.close()


def _died(tmp_path: Path, frames: int = 4) -> Path:
    """A bag whose writer died: metadata.yaml gone, the MCAP file cut before its summary."""
    bag = write_mcap_bag(tmp_path / "died", frames=frames)
    (bag / "metadata.yaml").unlink()
    mcap = _mcap(bag)
    last = _chunks(mcap)[-1]
    mcap.write_bytes(mcap.read_bytes()[:last.offset + last.length + 3])
    return bag


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# -- item 5: never destroy the only copy ------------------------------------------------------------

def _all_chunks_damaged(tmp_path: Path) -> Path:
    bag = _died(tmp_path)
    mcap = _mcap(bag)
    data = bytearray(mcap.read_bytes())
    for chunk in _chunks(mcap):
        data[chunk.offset + chunk.length - 10] ^= 0xFF     # inside the compressed records: CRC fails
    mcap.write_bytes(bytes(data))
    return bag


def test_reindex_of_nothing_recoverable_leaves_the_file_byte_identical(tmp_path):
    bag = _all_chunks_damaged(tmp_path)
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(_mcap(bag).read_bytes())
    before = bare.read_bytes()
    with pytest.raises(BagError, match="nothing recoverable") as err:
        reindex_bag(bare)
    assert str(bare) in str(err.value)
    assert bare.read_bytes() == before          # the old code replaced it by an empty MCAP file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bare.mcap", "died"]   # no tmp left


def test_reindex_of_a_dir_with_nothing_recoverable_changes_nothing(tmp_path):
    bag = _all_chunks_damaged(tmp_path)
    before = _snapshot(bag)
    with pytest.raises(BagError, match="nothing recoverable.*left unchanged"):
        reindex_bag(bag)
    assert _snapshot(bag) == before             # byte-identical, and no metadata.yaml written


def test_reindex_keeps_the_original_when_the_copy_would_hold_less(tmp_path, monkeypatch):
    bag = _died(tmp_path)
    before = _snapshot(bag)
    write_chunk = McapWriter.write_chunk
    calls = []

    def lossy(self, *args, **kwargs):  # a copy that silently loses its first chunk
        calls.append(1)
        if len(calls) > 1:
            write_chunk(self, *args, **kwargs)

    monkeypatch.setattr(McapWriter, "write_chunk", lossy)
    with pytest.raises(BagError, match="would hold less than the original") as err:
        reindex_bag(bag)
    assert str(_mcap(bag)) in str(err.value) and "/stereo/" in str(err.value)
    assert _snapshot(bag) == before


@pytest.mark.parametrize("failure", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_reindex_failure_or_interrupt_keeps_the_original_and_removes_the_copy(tmp_path, monkeypatch, failure):
    bag = _died(tmp_path)
    before = _snapshot(bag)
    write_chunk = McapWriter.write_chunk
    calls = []

    def failing(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:      # disk full / SIGINT half-way through the copy
            raise failure
        write_chunk(self, *args, **kwargs)

    monkeypatch.setattr(McapWriter, "write_chunk", failing)
    # a write error is a BagError naming the copy and the original kept
    with pytest.raises(KeyboardInterrupt if isinstance(failure, KeyboardInterrupt) else BagError) as err:
        reindex_bag(bag)
    if isinstance(failure, OSError):
        assert "reindex-tmp: cannot write the reindexed copy: No space left" in str(err.value)
        assert f"{_mcap(bag)} is left unchanged" in str(err.value)
    assert _snapshot(bag) == before             # the old code left its .reindex file behind


def test_reindex_replaces_through_a_fsynced_tmp_beside_the_original(tmp_path, monkeypatch):
    bag = _died(tmp_path)
    mcap = _mcap(bag)
    replaced, synced = [], []
    real_replace, real_fsync = os.replace, os.fsync

    def replace(src, dst):
        replaced.append((Path(src), Path(dst), Path(src).stat().st_size))
        real_replace(src, dst)

    def fsync(fd):
        synced.append(os.fstat(fd).st_size)
        real_fsync(fd)

    clean, _ = read_all(write_mcap_bag(tmp_path / "clean", frames=4))
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "fsync", fsync)
    line = reindex_bag(bag)
    assert "16 messages on 4 topics" in line
    src, dst, size = next(r for r in replaced if r[1] == mcap)
    assert (src, dst) == (mcap.with_name(mcap.name + ".reindex-tmp"), mcap)
    assert size in synced                       # the copy was fsynced before it replaced the original
    messages, damage = read_all(bag)
    assert messages == clean and damage == []


def test_reindex_still_rewrites_a_recording_killed_before_its_first_message(tmp_path):
    bag = tmp_path / "early"
    writer = BagWriter(bag)
    writer.add_topic("/a", "std_msgs/msg/String")
    writer.flush()
    writer._mcap.abandon()                      # killed: channels on disk, no message, no summary
    line = reindex_bag(bag)                     # not "nothing recoverable": there was no damage
    assert "0 messages on 1 topics" in line
    with BagReader(bag) as reader:
        assert [t.topic for t in reader.topics] == ["/a"] and reader.verify() == []


def test_reindex_replaces_a_stale_copy_of_an_interrupted_run(tmp_path):
    bag = _died(tmp_path)
    stale = _mcap(bag).with_name(_mcap(bag).name + ".reindex-tmp")
    stale.write_bytes(b"half a copy")
    assert "16 messages on 4 topics" in reindex_bag(bag)
    assert not stale.exists() and len(read_all(bag)[0]) == 16


# -- item 6: never touch anything outside the output ------------------------------------------------

def test_reindex_refuses_a_symlinked_bag_folder(tmp_path):
    bag = _died(tmp_path)
    before = _snapshot(bag)
    link = tmp_path / "link"
    link.symlink_to(bag)
    with pytest.raises(BagError, match="symbolic link") as err:
        reindex_bag(link)
    assert str(link) in str(err.value)
    assert _snapshot(bag) == before


@pytest.mark.parametrize("name", ["metadata.yaml", "metadata.yaml.tmp", "STORAGE", "STORAGE.reindex-tmp"])
def test_reindex_refuses_symlinks_inside_the_bag(tmp_path, name):
    bag = _died(tmp_path)
    outside = tmp_path / "outside.txt"
    outside.write_bytes(b"precious")
    mcap = _mcap(bag)
    if name == "STORAGE":
        real = tmp_path / "real.mcap"
        mcap.rename(real)
        mcap.symlink_to(real)
        outside = real
    else:
        (bag / name.replace("STORAGE", mcap.name)).symlink_to(outside)
    before_outside = outside.read_bytes()
    with pytest.raises(BagError, match="symbolic link") as err:
        reindex_bag(bag)
    assert str(bag) in str(err.value)
    assert outside.read_bytes() == before_outside   # the old code wrote metadata.yaml.tmp through the link
    assert not (bag / "metadata.yaml").exists() or (bag / "metadata.yaml").is_symlink()


def test_bag_writer_refuses_a_symlinked_output(tmp_path):
    target = tmp_path / "elsewhere" / "bag"
    link = tmp_path / "out"
    link.symlink_to(target)                     # dangling: mkdir would have to create its target
    with pytest.raises(BagError, match="symbolic link") as err:
        BagWriter(link)
    assert str(link) in str(err.value) and not target.exists()


# -- item 3: no blocking read of a user path ----------------------------------------------------------

def test_bag_path_that_is_a_fifo_or_socket_is_one_error_at_once(tmp_path):
    fifo = tmp_path / "bag.mcap"
    os.mkfifo(fifo)
    for opener in (BagReader, reindex_bag):
        with pytest.raises(BagError, match="is a FIFO") as err:
            opener(fifo)
        assert str(fifo) in str(err.value)
    sock_path = tmp_path / "bag.db3"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(sock_path))
        with pytest.raises(BagError, match="is a socket"):
            BagReader(sock_path)


_OPEN_FOLDER = textwrap.dedent("""
    import sys
    from ccnext_core.bags.io import BagReader
    from ccnext_core.errors import BagError
    try:
        with BagReader(sys.argv[1]) as reader:
            print("read", sum(1 for _ in reader.messages()))
    except BagError as err:
        print("error", err)
""")


@pytest.mark.parametrize("fifo_name", ["died_0.mcap", "extra.db3", "metadata.yaml"])
def test_fifo_inside_a_bag_folder_never_blocks(tmp_path, fifo_name):
    bag = write_mcap_bag(tmp_path / "died", frames=2)
    fifo = bag / fifo_name
    if fifo_name == "metadata.yaml":
        fifo.unlink()
    else:
        (bag / "metadata.yaml").unlink()        # the folder's files are then found by listing it
    os.mkfifo(fifo)
    try:
        result = subprocess.run([sys.executable, "-c", _OPEN_FOLDER, str(bag)], cwd=REPO, capture_output=True,
                                text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"opening a bag with a FIFO {fifo_name} in it blocked")
    assert result.returncode == 0, result.stderr
    if fifo_name == "metadata.yaml":
        assert result.stdout.strip() == "read 8"    # read past it, from the storage file
    else:
        assert result.stdout.startswith("error ") and f"{fifo} is a FIFO" in result.stdout


# -- bounded decompression ------------------------------------------------------------------------------

def test_chunk_limit_derives_from_the_largest_message():
    assert MAX_MESSAGE_BYTES >= DEFAULT_MAX_PIXELS * 4       # a max_image_pixels rgba8 / 32FC1 image
    assert 2 * MAX_MESSAGE_BYTES <= MAX_CHUNK_BYTES < GIB // 4


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_chunk_announcing_more_than_the_limit_is_damage_never_decoded(tmp_path, compression, monkeypatch):
    bomb = write_bomb(tmp_path / "bomb.mcap", compression, real=MAX_CHUNK_BYTES + (1 << 20))
    import ccnext_core.bags.mcap_reader as reader_module

    asked = []      # max_length of every decompression: never more than the limit (+1 to see overruns)

    def bounded(real):
        class Bounded:
            def __init__(self, *args, **kwargs):
                self._real = real(*args, **kwargs)

            def decompress(self, data, max_length=-1):
                asked.append(max_length)
                return self._real.decompress(data, max_length=max_length)

            def __getattr__(self, name):
                return getattr(self._real, name)
        return Bounded

    def unbounded(*args, **kwargs):
        raise AssertionError("an unbounded decompression was started")

    monkeypatch.setattr(reader_module.zstd, "ZstdDecompressor", bounded(reader_module.zstd.ZstdDecompressor))
    monkeypatch.setattr(reader_module.lz4.frame, "LZ4FrameDecompressor",
                        bounded(reader_module.lz4.frame.LZ4FrameDecompressor))
    monkeypatch.setattr(reader_module.lz4.frame, "decompress", unbounded)
    with BagReader(bomb) as reader:
        damage = reader.verify()
    assert len(damage) == 1 and damage[0].path == bomb and damage[0].messages_lost
    assert "over the limit" in damage[0].reason
    assert asked and all(0 <= n <= MAX_CHUNK_BYTES + 1 for n in asked)


def test_lz4_chunk_expanding_past_its_announced_size_is_damage(tmp_path):
    bomb = write_bomb(tmp_path / "bomb.mcap", "lz4", real=GIB, declared=1000)
    messages, damage = read_all(bomb)
    assert [(topic, t) for topic, t, _ in messages] == [(TOPIC, 1000), (TOPIC, 2000), (TOPIC, 8000),
                                                         (TOPIC, 9000)]
    assert len(damage) == 1 and "longer than announced" in damage[0].reason


# -- nothing lost, nothing unbounded: unchunked MCAP files -------------------------------------------

def _unchunked(path: Path, messages: int, size: int, footer: bool = True) -> Path:
    """An MCAP file without chunks (rosbag2's fastwrite preset), log times in reverse file order."""
    writer_module = pytest.importorskip("mcap.writer")
    with path.open("wb") as f:
        writer = writer_module.Writer(f, use_chunking=False)
        writer.start("ros2", "test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        channel = writer.register_channel(TOPIC, "cdr", schema)
        for i in range(messages):
            t = 1000 + messages - i
            writer.add_message(channel, log_time=t, publish_time=t, data=bytes([i % 256]) * size)
        if footer:
            writer.finish()
    return path


def test_unchunked_mcap_with_a_summary_is_read_whole(tmp_path):
    bag = _unchunked(tmp_path / "fastwrite.mcap", 5, 10)
    messages, damage = read_all(bag)              # the old reader listed 5 and handed out none
    assert [t for _, t, _ in messages] == [1001, 1002, 1003, 1004, 1005] and damage == []


def test_unchunked_mcap_is_read_one_message_at_a_time(tmp_path):
    import tracemalloc

    bag = _unchunked(tmp_path / "killed.mcap", 120, 1 << 20, footer=False)   # 120 MiB, writer died
    tracemalloc.start()
    try:
        with BagReader(bag) as reader:
            count = sum(1 for _ in reader.messages())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert count == 120
    assert peak < 40 << 20                        # the old reader held every message at once (~120 MiB)


# -- clear ---------------------------------------------------------------------------------------------

def test_undecodable_message_error_names_the_bag(tmp_path):
    from small_bags import TOPICS

    from ccnext_core.bags.io import iter_stereo_frames, read_images

    bag = tmp_path / "bad"
    with BagWriter(bag) as writer:
        for topic in TOPICS:
            msgtype = f"sensor_msgs/msg/{'CameraInfo' if topic.endswith('camera_info') else 'Image'}"
            writer.write(topic, 1000, b"\x00\x01\x00\x00" + b"\x00" * 8, msgtype)   # a header, then nothing
    for read in (lambda: list(iter_stereo_frames(bag)), lambda: read_images(bag, TOPICS[2])):
        with pytest.raises(BagError, match="cannot decode") as err:
            read()
        assert str(err.value).startswith(f"{bag}: ")


def test_damage_line_escapes_control_characters_from_the_file(tmp_path):
    line = Damage(tmp_path / "x.mcap", 0, 8, None, None, "bad table \x1b[2J\x07name").describe()
    assert "\x1b" not in line and "\x07" not in line and "\\x1b[2J" in line
