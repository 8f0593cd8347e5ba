"""Stereo pairing by stamp: exact and approximate policies, queue bounds, ordering."""

import pytest

from ccnext_core.stereo.sync import StereoPair, StereoSynchronizer

MS = 1_000_000  # ns


def test_exact_pairs_equal_stamps_in_either_arrival_order():
    sync = StereoSynchronizer()
    assert sync.add("left", 100 * MS, "L1") is None
    pair = sync.add("right", 100 * MS, "R1")
    assert pair == StereoPair(left="L1", right="R1", left_stamp=100 * MS, right_stamp=100 * MS)
    # right first this time
    assert sync.add("right", 200 * MS, "R2") is None
    assert sync.add("left", 200 * MS, "L2") == StereoPair("L2", "R2", 200 * MS, 200 * MS)
    assert (sync.pairs, sync.dropped, sync.rejected_out_of_order, sync.pending) == (2, 0, 0, (0, 0))


def test_exact_ignores_near_misses():
    sync = StereoSynchronizer(approximate=False)
    assert sync.add("left", 100 * MS, "L") is None
    assert sync.add("right", 100 * MS + 1, "R") is None
    assert sync.pending == (1, 1)


def test_exact_interleaved_out_of_order_arrival():
    """Left 1, 2, 3 arrive before right 2, then right 1 (older than the emitted pair) and right 3."""
    sync = StereoSynchronizer()
    for t in (1, 2, 3):
        assert sync.add("left", t * MS, f"L{t}") is None
    pair = sync.add("right", 2 * MS, "R2")
    assert (pair.left, pair.right) == ("L2", "R2")
    assert sync.dropped == 1  # L1 can no longer be emitted in order
    assert sync.add("right", 1 * MS, "R1") is None
    assert sync.rejected_out_of_order == 1
    assert sync.add("right", 3 * MS, "R3").left == "L3"


def test_approximate_within_and_outside_slop():
    sync = StereoSynchronizer(approximate=True, slop_s=0.010)
    assert sync.add("left", 1000 * MS, "L") is None
    assert sync.add("right", 1011 * MS, "far") is None  # 11 ms > 10 ms slop
    pair = sync.add("right", 1000 * MS - 10 * MS, "near")  # exactly at the slop: accepted
    assert pair is not None and (pair.left, pair.right) == ("L", "near")
    assert (pair.left_stamp, pair.right_stamp) == (1000 * MS, 990 * MS)
    assert sync.pending == (0, 1)  # "far" (1011 ms) is newer than 990 ms, so it may still pair
    assert sync.add("left", 1015 * MS, "L2").right == "far"


def test_approximate_picks_the_closest_candidate():
    sync = StereoSynchronizer(approximate=True, slop_s=0.020)
    for t, name in ((85, "R85"), (118, "R118"), (95, "R95")):
        assert sync.add("right", t * MS, name) is None
    pair = sync.add("left", 100 * MS, "L100")
    assert pair.right == "R95"
    assert sync.dropped == 1  # R85 is older than the emitted right stamp
    assert sync.pending == (0, 1)
    assert sync.add("left", 120 * MS, "L120").right == "R118"


def test_approximate_tie_takes_the_older():
    sync = StereoSynchronizer(approximate=True, slop_s=0.010)
    sync.add("right", 95 * MS, "older")
    sync.add("right", 105 * MS, "newer")
    assert sync.add("left", 100 * MS, "L").right == "older"


def test_kitti_like_per_camera_offsets():
    """Cameras triggered together at 10 Hz, each stamp jittered by a few ms, arrivals interleaved."""
    sync = StereoSynchronizer(approximate=True, slop_s=0.02)
    offsets_left = [0, 3, -2, 4, 1, -3, 2, 0, 5, -4]
    offsets_right = [4, -3, 1, 0, -5, 2, 3, -1, 0, 4]
    pairs = []
    for i in range(10):
        base = 1_317_000_000 * 10**9 + i * 100 * MS
        order = (("left", offsets_left[i]), ("right", offsets_right[i]))
        for side, off in (order if i % 2 else order[::-1]):
            pair = sync.add(side, base + off * MS, (side, i))
            if pair is not None:
                pairs.append(pair)
    assert [(p.left, p.right) for p in pairs] == [(("left", i), ("right", i)) for i in range(10)]
    assert max(abs(p.left_stamp - p.right_stamp) for p in pairs) <= 9 * MS
    assert (sync.dropped, sync.rejected_out_of_order) == (0, 0)


def test_queue_overflow_drops_the_oldest():
    sync = StereoSynchronizer(queue_size=3)
    for t in range(1, 6):  # five lefts, never a right: two overflow
        sync.add("left", t * MS, t)
    assert sync.pending == (3, 0) and sync.dropped == 2
    assert sync.add("right", 1 * MS, "R1") is None  # L1 was dropped
    pair = sync.add("right", 3 * MS, "R3")
    assert pair.left == 3
    # queued after the pair: right R1 is older than the pair on its side -> dropped; L4, L5 remain
    assert sync.pending == (2, 0) and sync.dropped == 3


def test_non_monotonic_stamps_are_rejected():
    sync = StereoSynchronizer(approximate=True)
    sync.add("left", 500 * MS, "L")
    assert sync.add("right", 505 * MS, "R") is not None
    assert sync.add("left", 500 * MS, "dup") is None
    assert sync.add("left", 400 * MS, "old") is None
    assert sync.add("right", 505 * MS, "dupR") is None
    assert sync.rejected_out_of_order == 3
    assert sync.pending == (0, 0)
    # newer than the emitted left stamp but older than the emitted right one: still pairable
    assert sync.add("left", 503 * MS, "L2") is None
    assert sync.add("right", 510 * MS, "R2").left == "L2"


def test_repeated_stamp_replaces_the_queued_item():
    sync = StereoSynchronizer()
    sync.add("left", 7, "first")
    sync.add("left", 7, "second")
    assert sync.pending == (1, 0) and sync.dropped == 1
    assert sync.add("right", 7, "R").left == "second"


def test_reset_forgets_history():
    sync = StereoSynchronizer()
    sync.add("left", 10 * MS, "L")
    sync.add("right", 10 * MS, "R")
    sync.add("left", 20 * MS, "queued")
    assert sync.add("left", 5 * MS, "jumped back") is None and sync.rejected_out_of_order == 1
    sync.reset()
    assert sync.pending == (0, 0) and sync.dropped == 1 and sync.pairs == 1
    sync.add("left", 5 * MS, "L5")
    assert sync.add("right", 5 * MS, "R5").left == "L5"


def test_bad_arguments():
    with pytest.raises(ValueError, match="queue_size"):
        StereoSynchronizer(queue_size=0)
    with pytest.raises(ValueError, match="slop_s"):
        StereoSynchronizer(slop_s=-0.1)
    sync = StereoSynchronizer()
    with pytest.raises(ValueError, match="side"):
        sync.add("centre", 1, None)
    with pytest.raises(TypeError, match="nanoseconds"):
        sync.add("left", 1.5, None)
