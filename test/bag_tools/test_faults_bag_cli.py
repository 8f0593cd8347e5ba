"""Fault catalogue of `ccnext-bag info/play/record/reindex/convert` (issue 23, CLI level).

Which issue item each test covers:
- item 5 (never destroy the only copy): test_reindex_cli_nothing_recoverable_is_one_error_and_no_change,
  test_reindex_interrupted_by_sigint_keeps_the_original (SIGINT half-way: the old code finished
  and replaced the file anyway)
- item 6 (never touch anything outside the output): test_convert_and_record_refuse_a_symlinked_output,
  test_reindex_cli_refuses_a_symlinked_bag
- item 3 (no blocking read of a user path): test_fifo_given_as_an_input_is_one_error_at_once
  (info, reindex, play, convert pairs --calib, convert pairs folder image, convert kitti timestamps)
- bounded chunk decompression, peak RSS of a whole tool run:
  test_decompression_bombs_stay_bounded_in_memory (the 33 KB zstd file with an honest 1 GiB chunk,
  the 4.3 MB lz4 chunk bomb announcing 1 GiB or lying about it, one announcing exactly the limit)
- images whose headers announce more than a depth node takes, in every format convert reads (png, jpeg,
  PNM, BMP, TIFF: only png/jpeg were checked, hostile pass of issue 26), and formats whose size cannot be
  read: test_convert_refuses_images_announcing_a_huge_size_without_decoding,
  test_convert_refuses_an_image_format_whose_size_it_cannot_read; TIFFs whose decoder allocates more than
  the header reader said (ImageWidth given twice, libtiff using the first: 8.1 GB from 389 KB; a 64x48
  image in one 8192x8192 tile: 600 MB), hostile pass of issue 29:
  test_convert_refuses_a_tiff_whose_decoder_allocates_more_than_its_size_says
- `process -o OUT` when OUT exists (hostile pass of issue 29): the name escaped in one line (a newline
  in it cut the line to `error: out`), test_output_exists_line_escapes_the_name_and_stays_one_line; no
  reindex hint for a FIFO named x.mcap, test_output_exists_hint_is_not_given_for_a_fifo_named_like_a_bag_file
- clear, text from a file escaped: test_info_escapes_topic_names_and_types_from_the_file,
  test_error_line_escapes_topic_names_from_the_file
- clear, every error about a file names the file: asserted in each test above, and
  test_play_of_a_topic_ros_cannot_publish_is_one_error_line (a type this ROS lacks or a topic name ROS
  refuses, both read from the bag: tracebacks before)
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from bag_bombs import GIB, write_bomb
from small_bags import read_all, write_mcap_bag

from ccnext_core.bags.mcap_reader import MAX_CHUNK_BYTES, McapFile
from ccnext_core.bags.mcap_writer import McapWriter
from ccnext_core.cli import printable
from ccnext_ros.bag.cli import main

REPO = Path(__file__).resolve().parents[2]
# Peak RSS of `ccnext-bag info` on a bomb: measured ~90 MB after the fix (2.1 GB before); the limit's
# own 130 MiB (a chunk announcing exactly MAX_CHUNK_BYTES) comes on top of that in the worst case.
RSS_BOUND_MB = 700


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error: "), err
    return err[-1]


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def _died(tmp_path: Path, frames: int = 4) -> Path:
    bag = write_mcap_bag(tmp_path / "died", frames=frames)
    (bag / "metadata.yaml").unlink()
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-200])        # summary and footer gone
    return bag


# -- item 5 ----------------------------------------------------------------------------------------------

def test_reindex_cli_nothing_recoverable_is_one_error_and_no_change(tmp_path, capsys):
    bag = _died(tmp_path)
    mcap = next(bag.glob("*.mcap"))
    file = McapFile(mcap, lambda damage: None)
    chunks = list(file.chunks)
    file.close()
    data = bytearray(mcap.read_bytes())
    for chunk in chunks:
        data[chunk.offset + chunk.length - 10] ^= 0xFF
    mcap.write_bytes(bytes(data))
    assert main(["reindex", str(bag)]) == 1
    line = _error_line(capsys)
    assert "nothing recoverable" in line and str(bag) in line and mcap.name in line
    assert mcap.read_bytes() == bytes(data) and sorted(p.name for p in bag.iterdir()) == [mcap.name]


_BIG_FRAMES = 100      # 100 chunks of 1 MiB of noise: the reindex takes a while


def _big_died_bag(path: Path) -> Path:
    path.mkdir()
    out = McapWriter(path / "big.mcap", compression="zstd", chunk_size=1 << 20)
    schema = out.add_schema("std_msgs/msg/String", "ros2msg", b"string data")
    channel = out.add_channel("/noise", schema, "cdr", {})
    rng = np.random.default_rng(3)
    for i in range(_BIG_FRAMES):
        out.write_message(channel, 1000 + i, rng.bytes(1 << 20))
    out.flush()
    out.abandon()                                        # killed: no summary, no footer
    return path


def test_reindex_interrupted_by_sigint_keeps_the_original(tmp_path):
    bag = _big_died_bag(tmp_path / "big")
    mcap = bag / "big.mcap"
    before = mcap.read_bytes()
    tmp = bag / "big.mcap.reindex-tmp"
    child = subprocess.Popen([sys.executable, "-m", "ccnext_ros.bag.cli", "reindex", str(bag)], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not tmp.exists() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.002)
        assert tmp.exists(), "the copy never appeared beside the original"
        child.send_signal(signal.SIGINT)
        _, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == 130, err
    assert "interrupted by SIGINT" in err
    assert mcap.read_bytes() == before and sorted(p.name for p in bag.iterdir()) == ["big.mcap"]


# -- item 6 ----------------------------------------------------------------------------------------------

def _pairs_folder(tmp_path: Path) -> tuple[Path, Path]:
    folder = tmp_path / "pairs"
    folder.mkdir()
    rng = np.random.default_rng(1)
    for side in ("left", "right"):
        cv2.imwrite(str(folder / f"000_{side}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 50.0\ncx: 31.5\ncy: 23.5\nbaseline: 0.12\n")
    return folder, calib


def test_convert_and_record_refuse_a_symlinked_output(tmp_path, capsys):
    folder, calib = _pairs_folder(tmp_path)
    target = tmp_path / "elsewhere" / "bag"
    link = tmp_path / "out"
    link.symlink_to(target)
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(link)]) == 1
    line = _error_line(capsys)
    assert str(link) in line and "symbolic link" in line and not target.exists()
    # record creates its output with the same BagWriter before it subscribes to anything
    from ccnext_core.bags.io import BagWriter
    from ccnext_core.errors import BagError

    with pytest.raises(BagError, match="symbolic link"):
        BagWriter(link)


def test_reindex_cli_refuses_a_symlinked_bag(tmp_path, capsys):
    bag = _died(tmp_path)
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    link = tmp_path / "link"
    link.symlink_to(bag)
    assert main(["reindex", str(link)]) == 1
    line = _error_line(capsys)
    assert str(link) in line and "symbolic link" in line
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before


# -- item 3 ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["info", "reindex", "play", "calib", "image", "timestamps"])
def test_fifo_given_as_an_input_is_one_error_at_once(tmp_path, case):
    fifo = tmp_path / "input.fifo"
    if case in ("info", "reindex", "play"):
        fifo = tmp_path / "bag.mcap"
        args = [case, str(fifo)]
    elif case in ("calib", "image"):
        folder, calib = _pairs_folder(tmp_path)
        if case == "calib":
            calib.unlink()
            fifo = calib
        else:
            (folder / "000_right.png").unlink()
            fifo = folder / "000_right.png"
        args = ["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(tmp_path / "out")]
    else:
        drive = tmp_path / "kitti" / "2011_09_26" / "2011_09_26_drive_0001_sync"
        for index in (2, 3):
            (drive / f"image_{index:02d}" / "data").mkdir(parents=True)
            cv2.imwrite(str(drive / f"image_{index:02d}" / "data" / "0000000000.png"),
                        np.zeros((8, 16, 3), np.uint8))
        (tmp_path / "kitti" / "2011_09_26" / "calib_cam_to_cam.txt").write_text("")
        fifo = drive / "image_02" / "timestamps.txt"
        args = ["convert", "kitti", "--kitti-dir", str(tmp_path / "kitti"), "--date", "2011_09_26",
                "--drive", "1", "-o", str(tmp_path / "out")]
    os.mkfifo(fifo)
    try:
        result = _run(*args, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail(f"ccnext-bag {' '.join(args[:2])} blocked on the FIFO {fifo}")
    lines = result.stderr.strip().splitlines()
    assert result.returncode in (1, 2) and lines and lines[-1].startswith("error: "), result.stderr
    assert f"{fifo} is a FIFO" in lines[-1] and "Traceback" not in result.stderr


# -- bounded decompression ---------------------------------------------------------------------------------

_RSS = textwrap.dedent("""
    import resource, subprocess, sys
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", *sys.argv[1:]], capture_output=True,
                            text=True)
    print(result.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss // 1024)
    sys.stdout.write(result.stdout)
    sys.stderr.write(result.stderr)
""")


@pytest.fixture(scope="module")
def bombs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bombs")
    return {name: write_bomb(folder / f"{name}.mcap", compression, real, declared)
            for name, compression, real, declared in (
                ("zstd_honest_1gib", "zstd", GIB, None), ("lz4_announcing_1gib", "lz4", GIB, None),
                ("lz4_lying", "lz4", GIB, 1000), ("lz4_at_the_limit", "lz4", GIB, MAX_CHUNK_BYTES))}


@pytest.mark.parametrize("name", ["zstd_honest_1gib", "lz4_announcing_1gib", "lz4_lying", "lz4_at_the_limit"])
def test_decompression_bombs_stay_bounded_in_memory(bombs, name):
    bomb = bombs[name]
    assert bomb.stat().st_size < 5_000_000
    result = subprocess.run([sys.executable, "-c", _RSS, "info", str(bomb)], cwd=REPO, capture_output=True,
                            text=True, timeout=300)
    code, rss_mb = (int(v) for v in result.stdout.splitlines()[0].split())
    print(f"{name}: ccnext-bag info peak RSS {rss_mb} MB, load {os.getloadavg()[0]:.1f}")
    assert code == 1, result.stderr
    damaged = [line for line in result.stdout.splitlines() if line.startswith("damaged:")]
    assert len(damaged) == 1 and bomb.name in damaged[0], result.stdout
    assert result.stderr.strip().splitlines()[-1].startswith(f"error: {bomb}: skipped 1 damaged piece")
    assert rss_mb < RSS_BOUND_MB                     # 2.1 GB before the fix
    messages, damage = read_all(bomb)                # the intact chunks around the bomb are read
    assert len(messages) == 4 and len(damage) == 1


# -- clear -----------------------------------------------------------------------------------------------

_EVIL_TOPIC = "/cam\x1b]0;owned\x07/left\x1b[2J"
_EVIL_TYPE = "std_msgs/msg/\x1b[31mString"


def _evil_bag(path: Path, msgtype: str = _EVIL_TYPE) -> Path:
    out = McapWriter(path, compression="zstd")
    schema = out.add_schema(msgtype, "ros2msg", b"string data")
    channel = out.add_channel(_EVIL_TOPIC, schema, "cdr", {})
    out.write_message(channel, 1000, b"\x00\x01\x00\x00\x02\x00\x00\x00a\x00")
    out.close()
    return path


def test_info_escapes_topic_names_and_types_from_the_file(tmp_path, capsys):
    bag = _evil_bag(tmp_path / "evil.mcap")
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out
    assert "/cam\\x1b]0;owned\\x07/left\\x1b[2J" in out and "\\x1b[31mString" in out


def test_error_line_escapes_topic_names_from_the_file(tmp_path, capsys):
    bag = _evil_bag(tmp_path / "evil.mcap")
    assert main(["play", str(bag), "--topics", "/nope"]) == 2
    line = _error_line(capsys)
    assert str(bag) in line and "/nope" in line and "\\x1b]0;owned" in line and "\x1b" not in line


@pytest.mark.parametrize("bad", ["type", "topic"])
def test_play_of_a_topic_ros_cannot_publish_is_one_error_line(tmp_path, bad):
    bag = _evil_bag(tmp_path / "evil.mcap", _EVIL_TYPE if bad == "type" else "std_msgs/msg/String")
    result = _run("play", str(bag), timeout=120)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[-1].startswith(f"error: {bag}: topic /cam\\x1b]0;owned") and "\x1b" not in result.stderr
    assert ("message type" if bad == "type" else "not a valid ROS 2 topic name") in lines[-1]


@pytest.mark.parametrize("rate", ["1e-300", "1e300"])
def test_play_refuses_a_speed_factor_that_never_ends_or_means_nothing(rate, capsys):
    """--rate 1e-300 spaced the messages 1e299 s apart: a play that never ended (hostile pass, issue 23)."""
    assert main(["play", str(REPO / "bags" / "synthetic_stereo"), "--rate", rate]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --rate must be between") and err.count("\n") == 1


def _announcing(kind: str, width: int, height: int) -> bytes:
    """A small file of `kind` whose header announces width x height (the data is far too short)."""
    if kind == "ppm":
        return f"P6\n# a comment\n{width} {height}\n255\n".encode() + bytes(64)
    if kind == "bmp":
        ok, data = cv2.imencode(".bmp", np.zeros((4, 4, 3), np.uint8))
        data = bytearray(data.tobytes())
        data[18:22], data[22:26] = width.to_bytes(4, "little"), (-height).to_bytes(4, "little", signed=True)
        return bytes(data)
    # tiff, little-endian, deflate: ImageWidth, ImageLength (LONG), BitsPerSample, Compression 8
    entries = [(256, 4, width), (257, 4, height), (258, 3, 8), (259, 3, 8), (262, 3, 1), (273, 4, 200),
               (277, 3, 1), (278, 4, height), (279, 4, 16)]
    ifd = len(entries).to_bytes(2, "little") + b"".join(
        tag.to_bytes(2, "little") + kind_.to_bytes(2, "little") + (1).to_bytes(4, "little")
        + value.to_bytes(4, "little") for tag, kind_, value in entries) + bytes(4)
    return b"II*\x00" + (8).to_bytes(4, "little") + ifd + bytes(64)


@pytest.mark.parametrize("kind", ["ppm", "bmp", "tif"])
def test_convert_refuses_images_announcing_a_huge_size_without_decoding(tmp_path, capsys, kind):
    """Hostile pass of issue 26: only png/jpeg headers were checked, so a 150-byte TIFF, BMP or PPM
    announcing 20000x20000 went to cv2.imdecode, which allocates what the header says (1.2 GB a view)."""
    folder, calib = _pairs_folder(tmp_path)
    for side in ("left", "right"):
        (folder / f"000_{side}.png").unlink()
        (folder / f"000_{side}.{kind}").write_bytes(_announcing(kind, 20000, 20000))
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(tmp_path / "out")]) == 1
    line = _error_line(capsys)
    assert f"000_left.{kind}" in line and "20000x20000" in line and "refused without decoding" in line, line
    assert not (tmp_path / "out").exists()


def test_convert_refuses_an_image_format_whose_size_it_cannot_read(tmp_path, capsys):
    folder, calib = _pairs_folder(tmp_path)
    ok, webp = cv2.imencode(".webp", np.zeros((48, 64, 3), np.uint8))
    for side in ("left", "right"):
        (folder / f"000_{side}.png").write_bytes(webp.tobytes())   # named .png, a WebP inside
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(tmp_path / "out")]) == 1
    line = _error_line(capsys)
    assert "000_left.png" in line and "WebP" in line and "refused without decoding" in line, line


def _tiff(entries: list[tuple[int, int, int]], strip: bytes) -> bytes:
    """A little-endian classic TIFF of one directory of (tag, type, value) entries, count 1 each, then
    `strip` (StripOffsets / TileOffsets point at it)."""
    offset = 8 + 2 + 12 * len(entries) + 4
    ifd = len(entries).to_bytes(2, "little") + b"".join(
        tag.to_bytes(2, "little") + kind.to_bytes(2, "little") + (1).to_bytes(4, "little")
        + (offset if value is None else value).to_bytes(4, "little") for tag, kind, value in entries)
    return b"II*\x00" + (8).to_bytes(4, "little") + ifd + bytes(4) + strip


# A 389 KB TIFF giving ImageWidth / ImageLength twice, 20000 first: libtiff uses the first, the reader
# took the last (64x48), and the CLI decoded 20000x20000 at 8.1 GB peak RSS.
_TWICE = [(256, 4, 20000), (256, 4, 64), (257, 4, 20000), (257, 4, 48), (258, 3, 8), (259, 3, 8),
          (262, 3, 1), (273, 4, None), (277, 3, 1), (278, 4, 20000), (279, 4, 1000)]
# A 522 KB TIFF of a 64x48 image in one 8192x8192 tile of 4 16-bit samples: OpenCV allocates and
# decodes the whole tile, 600 MB peak RSS for 3072 pixels.
_BIG_TILE = [(256, 4, 64), (257, 4, 48), (258, 3, 16), (259, 3, 8), (262, 3, 2), (277, 3, 4),
             (322, 4, 8192), (323, 4, 8192), (324, 4, None), (325, 4, 1000), (338, 3, 2)]


@pytest.mark.parametrize("entries, said", [(_TWICE, "ImageWidth twice"),
                                           (_BIG_TILE, "tiles of 8192x8192 are larger than its 64x48")])
def test_convert_refuses_a_tiff_whose_decoder_allocates_more_than_its_size_says(tmp_path, capsys, entries,
                                                                                said):
    """Hostile pass of issue 29: the TIFF header reader took the last of two ImageWidth entries (libtiff
    the first) and ignored tiles, which OpenCV allocates whole."""
    folder, calib = _pairs_folder(tmp_path)
    for side in ("left", "right"):
        (folder / f"000_{side}.png").unlink()
        (folder / f"000_{side}.tif").write_bytes(_tiff(entries, bytes(1000)))
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(tmp_path / "out")]) == 1
    line = _error_line(capsys)
    assert "000_left.tif" in line and said in line and "refused" in line, line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["out\nerror: fake", "out\x1b[31m", "out\u2028x"])
def test_output_exists_line_escapes_the_name_and_stays_one_line(tmp_path, capsys, name):
    """Hostile pass of issue 29: the 'output exists' line quoted -o unescaped, and the error line is
    cut at the first line break, so `-o $'out\\nerror: fake'` printed `error: out` and nothing else."""
    out = tmp_path / name
    out.mkdir()
    (out / "x_0.mcap").write_bytes(b"")   # a killed run's bag: the hint quotes the name a second time
    code = main(["process", str(REPO / "bags" / "synthetic_stereo"), "-o", str(out), "--backend", "sgbm",
                 "--quiet"])
    err = capsys.readouterr().err
    shown = printable(str(out))
    assert code == 2 and err.count("\n") == 1 and err.startswith(f"error: {shown}: output exists"), err
    assert f"`ccnext-bag reindex {shown}` recovers" in err, err


def test_output_exists_hint_is_not_given_for_a_fifo_named_like_a_bag_file(tmp_path, capsys):
    """Hostile pass of issue 29: a FIFO x.mcap in the folder got the 'ccnext-bag reindex' hint, and
    reindex then refuses the FIFO: the hint only names folders holding a regular .mcap file."""
    out = tmp_path / "out"
    out.mkdir()
    os.mkfifo(out / "x.mcap")
    assert main(["process", str(REPO / "bags" / "synthetic_stereo"), "-o", str(out), "--backend", "sgbm",
                 "--quiet"]) == 2
    assert _error_line(capsys) == f"error: {out}: output exists already, not overwriting"
