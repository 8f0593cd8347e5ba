"""Hole filling along rows: the farther side wins, run length and searched-area limits, confidence cap."""

import numpy as np
import pytest

from ccnext_core.holes import FILLED_CONFIDENCE_MAX, fill_holes, filled_confidence

NAN = np.nan


def _row(*values):
    return np.array([values], dtype=np.float32)


@pytest.mark.parametrize("near_left", [True, False])
def test_a_hole_takes_the_farther_sides_disparity(near_left):
    near, far = 20.0, 5.0
    sides = (near, far) if near_left else (far, near)
    row = _row(sides[0], sides[0], NAN, NAN, NAN, sides[1], sides[1])
    out = fill_holes(row, max_px=3)
    assert np.array_equal(out.disparity[0, 2:5], [far] * 3)          # never the nearer (larger) one
    assert out.filled[0].tolist() == [False, False, True, True, True, False, False]
    source = 5 if near_left else 1                                   # the far side's adjacent column
    assert out.source_column[0, 2:5].tolist() == [source] * 3
    assert np.allclose(out.jump[0, 2:5], near - far) and np.isnan(out.jump[0, 0])


def test_only_runs_up_to_max_px_with_both_sides_are_filled():
    row = _row(NAN, 4.0, NAN, NAN, 4.0, NAN, NAN, NAN, 6.0, NAN)
    out = fill_holes(row, max_px=2)
    assert out.filled[0].tolist() == [False, False, True, True, False, False, False, False, False, False]
    assert np.isnan(out.disparity[0, [0, 5, 6, 7, 9]]).all()          # open ends and the 3-px run stay
    assert fill_holes(row, max_px=3).filled[0, 5:8].all()
    off = fill_holes(row, max_px=0)
    assert not off.filled.any() and np.array_equal(off.disparity, row, equal_nan=True)


def test_unsearched_margin_is_neither_filled_nor_a_side():
    row = _row(3.0, NAN, NAN, 3.0, NAN, 3.0)
    out = fill_holes(row, max_px=4, first_column=2)
    # column 0 lies in the margin: the run 1-2 has no side there; column 4 is filled from 3 and 5.
    assert out.filled[0].tolist() == [False, False, False, False, True, False]
    assert out.disparity[0, 0] == 3.0 and np.isnan(out.disparity[0, 1:3]).all()


def test_rows_are_independent_and_the_input_is_not_changed():
    disparity = np.array([[2.0, NAN, 2.0], [NAN, NAN, NAN]], dtype=np.float32)
    before = disparity.copy()
    out = fill_holes(disparity, max_px=5)
    assert out.filled.tolist() == [[False, True, False], [False, False, False]]
    assert np.array_equal(disparity, before, equal_nan=True)


def test_filled_confidence_is_capped_and_follows_the_source():
    out = fill_holes(_row(9.0, NAN, 3.0, NAN, 2.0), max_px=1)
    assert out.source_column[0].tolist() == [-1, 2, -1, 4, -1]
    confidence = filled_confidence(np.array([[1.0, 0.0, 0.9, 0.0, 0.2]], np.float32), out)
    assert confidence[0, 1] == pytest.approx(FILLED_CONFIDENCE_MAX)   # source 0.9, capped at 0.5
    assert confidence[0, 3] == pytest.approx(0.2)                     # source 0.2 stays 0.2
    assert confidence[0, [0, 2, 4]].tolist() == pytest.approx([1.0, 0.9, 0.2])   # matched ones unchanged
