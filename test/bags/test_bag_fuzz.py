"""Seeded fuzz: single-byte flips and truncations of a small bag never give a traceback or a lie.

For MCAP (CRC-checked chunks, one per frame): every damage is reported where it is, every message
of an intact chunk comes out bit-identical to the undamaged run, none of a damaged chunk does, and
a run without reported damage equals the undamaged run. For sqlite3 (no checksums: a flipped byte
inside a payload cannot be seen) only the structure is checked: BagError or messages of the bag,
reported damage whenever a message is missing.
"""

import random
from pathlib import Path

import numpy as np
import pytest
from small_bags import read_all, write_mcap_bag, write_sqlite_bag

from ccnext_core.bags.io import BagReader, iter_stereo_frames, read_images
from ccnext_core.bags.mcap_reader import McapFile
from ccnext_core.errors import BagError
from ccnext_core.scenes.sample import SceneConfig

SEED = 11
FLIPS = 160
CUTS = 40


@pytest.fixture(scope="module")
def mcap_sample(tmp_path_factory):
    bag = write_mcap_bag(tmp_path_factory.mktemp("fuzz") / "bag", frames=8)
    mcap = next(bag.glob("*.mcap"))
    file = McapFile(mcap, lambda damage: None)
    chunks = [(c.offset, c.offset + c.length, c.start_ns, c.end_ns) for c in file.chunks]
    file.close()
    clean, damage = read_all(bag)
    assert damage == [] and len(clean) == 32 and len(chunks) == 8
    return bag, mcap.read_bytes(), clean, chunks


def _damaged_copy(tmp_path: Path, name: str, data: bytes) -> Path:
    bag = tmp_path / name
    bag.mkdir()
    (bag / f"{name}.mcap").write_bytes(data)
    return bag


def _check(messages, damage, clean, chunks, lost_chunks):
    """Intact chunks complete and bit-identical, damaged ones absent, damage reported iff found."""
    in_chunk = {m: next(i for i, (_, _, t0, t1) in enumerate(chunks) if t0 <= m[1] <= t1) for m in clean}
    assert len(set(messages)) == len(messages)
    assert set(messages) <= set(clean)  # bit-identical: (topic, log time, data) of the undamaged run
    skipped = {i for i, (start, end, _, _) in enumerate(chunks)
               if any(d.messages_lost and d.start <= start < d.end for d in damage)}
    expected = [m for m in clean if in_chunk[m] not in skipped | lost_chunks]
    assert messages == expected
    if not damage:
        assert messages == clean
    assert not any(in_chunk[m] in skipped for m in messages)


def test_single_byte_flips_of_an_mcap_bag(tmp_path, mcap_sample):
    _, data, clean, chunks = mcap_sample
    rng = random.Random(SEED)
    offsets = sorted(rng.sample(range(len(data)), FLIPS))
    reported = 0
    for n, offset in enumerate(offsets):
        damaged = bytearray(data)
        damaged[offset] ^= 1 << rng.randrange(8)
        bag = _damaged_copy(tmp_path, f"flip{n}", bytes(damaged))
        messages, damage = read_all(bag)
        hit = {i for i, (start, end, _, _) in enumerate(chunks) if start <= offset < end}
        # a flip may land in a chunk header field no check covers (its time range): then nothing is lost
        _check(messages, damage, clean, chunks, set())
        assert all(d.start <= offset < d.end for d in damage), (offset, damage)
        if damage:
            reported += 1
        assert len(messages) >= len(clean) - 4 * len(hit)
    assert reported > FLIPS // 2  # most bytes are chunk payload, which the CRCs cover


def test_truncations_of_an_mcap_bag(tmp_path, mcap_sample):
    _, data, clean, chunks = mcap_sample
    rng = random.Random(SEED + 1)
    first_chunk = chunks[0][0]
    cuts = sorted(rng.sample(range(first_chunk, len(data) - 1), CUTS)) + [0, 8, 20, first_chunk // 2]
    for n, cut in enumerate(cuts):
        bag = _damaged_copy(tmp_path, f"cut{n}", data[:cut])
        try:
            messages, damage = read_all(bag)
        except BagError as err:
            assert cut < first_chunk and f"cut{n}" in str(err)
            continue
        lost = {i for i, (_, end, _, _) in enumerate(chunks) if end > cut}
        _check(messages, damage, clean, chunks, lost)
        assert damage, cut  # a shorter file is always reported


def test_flips_and_cuts_of_a_sqlite_bag(tmp_path):
    bag = write_sqlite_bag(tmp_path / "sql", frames=8)
    db3 = next(bag.glob("*.db3"))
    data = db3.read_bytes()
    clean, _ = read_all(bag)
    rng = random.Random(SEED + 2)
    cases = [("flip", o) for o in rng.sample(range(len(data)), 60)]
    cases += [("cut", c) for c in rng.sample(range(len(data)), 20)]
    for kind, at in cases:
        damaged = bytearray(data[:at] if kind == "cut" else data)
        if kind == "flip":
            damaged[at] ^= 0xFF
        db3.write_bytes(bytes(damaged))
        try:
            messages, damage = read_all(bag)
        except BagError as err:
            assert str(bag) in str(err) or str(db3) in str(err)
            continue
        # a flipped timestamp, name or payload byte goes unseen (no checksums); a lost row does not
        assert len(messages) <= len(clean)
        if len(messages) < len(clean):
            assert damage, (kind, at)


def test_stereo_pairs_of_intact_chunks_survive_a_flip(tmp_path, mcap_sample):
    bag, data, _, chunks = mcap_sample
    clean_frames = {f.stamp_ns: f for f in iter_stereo_frames(bag)}
    assert len(clean_frames) == 8
    start, end, t0, _ = chunks[3]
    damaged = bytearray(data)
    damaged[(start + end) // 2] ^= 0x01
    with BagReader(_damaged_copy(tmp_path, "pairs", bytes(damaged))) as reader:
        frames = list(iter_stereo_frames(reader))
        assert len(reader.damage_found) == 1
    assert [f.stamp_ns for f in frames] == [s for s in clean_frames if not t0 <= s + 3000 <= chunks[3][3]]
    for frame in frames:
        clean = clean_frames[frame.stamp_ns]
        assert (frame.left == clean.left).all() and (frame.right == clean.right).all()
        assert frame.left_info == clean.left_info and frame.right_info == clean.right_info


def test_process_bag_writes_every_intact_pair_bit_identical(tmp_path):
    pytest.importorskip("rclpy")
    from ccnext_ros.bag.process import process_bag
    from ccnext_ros.params import build_config

    config = build_config({"backend": "sgbm", "disparity_range": 16})
    scene = SceneConfig(width=64, height=32, fx=40.0, fy=40.0, cx=31.5, cy=15.5)
    bag = write_mcap_bag(tmp_path / "bag", frames=5, config=scene)
    clean = process_bag(bag, tmp_path / "clean", config, progress=False)
    assert clean.damage is None and clean.pairs == 5
    mcap = next(bag.glob("*.mcap"))
    file = McapFile(mcap, lambda damage: None)
    chunk = sorted(file.chunks, key=lambda c: c.offset)[2]
    file.close()
    data = bytearray(mcap.read_bytes())
    data[chunk.offset + chunk.length // 2] ^= 0x04
    mcap.write_bytes(bytes(data))
    damaged = process_bag(bag, tmp_path / "out", config, progress=False)
    assert damaged.pairs == 4 and "skipped chunk at bytes" in damaged.damage
    expected = read_images(tmp_path / "clean", "/stereo/depth")
    got = read_images(tmp_path / "out", "/stereo/depth")
    assert sorted(got) == sorted(s for s in expected if not chunk.start_ns <= s <= chunk.end_ns)
    for stamp, depth in got.items():
        assert np.isfinite(depth).mean() > 0.5
        assert np.array_equal(depth, expected[stamp], equal_nan=True)
