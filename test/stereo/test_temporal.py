"""Temporal disparity filter: average, change gate, hold, every reset rule, and the warm-up formula."""

import math

import numpy as np
import pytest

from ccnext_core.stereo.temporal import TemporalConfig, TemporalFilter, warmup_frames

SECOND = 1_000_000_000
NAN = np.nan


def _frame(*values):
    return np.array([values], dtype=np.float32)


def _run(config, frames, stamps=None, calibrations=None):
    f = TemporalFilter(config)
    stamps = stamps or [i * SECOND // 10 for i in range(len(frames))]
    calibrations = calibrations or ["cal"] * len(frames)
    return f, [f.update(d, s, c) for d, s, c in zip(frames, stamps, calibrations, strict=True)]


def test_average_with_the_new_frame_weighted_alpha_and_big_changes_taken_at_once():
    _, out = _run(TemporalConfig(alpha=0.4, delta_px=1.0), [_frame(10.0, 10.0), _frame(10.5, 13.0)])
    assert out[0][0].tolist() == [[10.0, 10.0]]                          # the first frame passes through
    assert out[1][0][0, 0] == pytest.approx(0.4 * 10.5 + 0.6 * 10.0)    # within delta: averaged
    assert out[1][0][0, 1] == 13.0                                      # a 3 px jump: taken at once


def test_hold_keeps_the_last_value_for_n_frames_then_invalid():
    frames = [_frame(7.0)] + [_frame(NAN)] * 3 + [_frame(7.2)]
    _, out = _run(TemporalConfig(alpha=0.0, hold_frames=2), frames)
    values = [o[0][0, 0] for o in out]
    assert values[:3] == [7.0, 7.0, 7.0] and math.isnan(values[3])
    assert [bool(o[1][0, 0]) for o in out] == [False, True, True, False, False]
    assert values[4] == pytest.approx(7.2)                               # alpha 0: no averaging
    _, no_hold = _run(TemporalConfig(alpha=0.5), frames[:2])
    assert math.isnan(no_hold[1][0][0, 0])


@pytest.mark.parametrize("change, reason", [
    ({"calibrations": ["a", "b"]}, "new calibration"),
    ({"stamps": [5 * SECOND, 4 * SECOND]}, "stamp went backwards"),
    ({"stamps": [0, SECOND + 1]}, "gap between frames"),
])
def test_each_reset_rule_drops_the_state(change, reason):
    frames = [_frame(10.0), _frame(10.5)]
    f, out = _run(TemporalConfig(alpha=0.4, delta_px=1.0), frames, **change)
    assert out[1][0][0, 0] == 10.5 and f.reset_reason == reason           # passed through, not averaged


def test_size_change_resets_and_a_one_second_gap_does_not():
    f = TemporalFilter(TemporalConfig(alpha=0.4, delta_px=1.0))
    f.update(_frame(10.0), 0)
    assert f.update(_frame(11.0), SECOND)[0][0, 0] == pytest.approx(10.4)   # exactly 1 s: kept
    out, _ = f.update(np.full((2, 1), 9.0, np.float32), 2 * SECOND)
    assert out.tolist() == [[9.0], [9.0]] and f.reset_reason == "image size changed"


def test_off_config_and_warmup_formula():
    assert not TemporalConfig().enabled and warmup_frames(TemporalConfig()) == 0
    assert warmup_frames(TemporalConfig(alpha=1.0, hold_frames=3)) == 3
    expected = 2 + math.ceil(math.log(1e-3 / 0.25) / math.log(0.6))
    assert warmup_frames(TemporalConfig(alpha=0.4, delta_px=0.25, hold_frames=2)) == expected == 13
    with pytest.raises(ValueError):
        TemporalConfig(alpha=1.5)


def test_a_run_started_warmup_frames_early_equals_the_serial_run():
    config = TemporalConfig(alpha=0.4, delta_px=0.25, hold_frames=2)
    rng = np.random.default_rng(0)
    base = rng.uniform(5.0, 40.0, size=(8, 12)).astype(np.float32)
    frames = []
    for _ in range(40):
        d = base + rng.normal(0.0, 0.03, base.shape).astype(np.float32)
        d[rng.random(base.shape) < 0.1] = np.nan       # pixels dropping out now and then (hold)
        frames.append(d)
    stamps = [i * SECOND // 10 for i in range(40)]
    _, serial = _run(config, frames, stamps)
    split, warmup = 25, warmup_frames(config)
    _, part = _run(config, frames[split - warmup:], stamps[split - warmup:])
    for whole, piece in zip(serial[split:], part[warmup:], strict=True):
        assert np.array_equal(np.isnan(whole[0]), np.isnan(piece[0]))
        assert np.nanmax(np.abs(whole[0] - piece[0])) <= 1e-3
    _, short = _run(config, frames[split - 2:], stamps[split - 2:])        # too little warm-up differs
    pairs = zip(serial[split:], short[2:], strict=True)
    assert any(not np.allclose(w[0], p[0], atol=1e-3, equal_nan=True) for w, p in pairs)
