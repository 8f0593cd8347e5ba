"""Figures people can read: colour bars in metres, labels that fit, legends
(ccnext_core.evaluation.pictures, the demo's depth picture and ccnext-eval's error map)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from ccnext_core.evaluation import pictures
from ccnext_core.evaluation.evaluate import EvalSample, error_map_picture, run_evaluation
from ccnext_core.evaluation.metrics import KITTI_EIGEN
from ccnext_ros.demo import depth_figure

H, W = 96, 320


def _depth_with_margin(margin=40):
    depth = np.tile(np.linspace(60.0, 2.0, H)[:, None], (1, W)).astype(np.float32)
    depth[:, :margin] = np.nan
    depth[50:60, 200:220] = np.nan          # no match
    return depth


def test_labels_stay_inside_the_picture_and_never_overlap():
    # Crowded ticks (what gave "59.9 m / 33.0 m" on top of each other) and ends at the very edges.
    positions = [0.0, 10.0, 18.0, 150.0, 309.0, 319.0]
    labels = ["59.9 m", "50 m", "33.0 m", "10 m", "2 m", "1.9 m"]
    placed = pictures._place_labels(W, positions, labels)
    spans = [(x, x + pictures.text_width(text)) for x, text in placed]
    assert {text for _, text in placed} >= {"59.9 m", "1.9 m"}     # the ends are always labelled
    assert all(lo >= pictures.MARGIN and hi <= W - pictures.MARGIN for lo, hi in spans)
    neighbours = zip(spans, spans[1:], strict=False)
    assert all(a_hi + pictures.LABEL_GAP <= b_lo for (_, a_hi), (b_lo, _) in neighbours)
    assert len(placed) < len(labels)


def test_depth_colour_bar_is_inverse_depth_in_metres():
    bar = pictures.depth_colour_bar(W, 2.0, 60.0)
    assert bar.shape == (pictures.COLOUR_BAR_HEIGHT, W, 3)
    row = bar[pictures.TITLE_HEIGHT + pictures.BAR_HEIGHT // 2]
    # 10 m sits where 1/z is (1/10 - 1/60) / (1/2 - 1/60) along the bar, with 10 m's colour.
    t = (1 / 10 - 1 / 60) / (1 / 2 - 1 / 60)
    x = round(pictures.MARGIN + t * (W - 2 * pictures.MARGIN - 1))
    expected = pictures.colourise_inverse_depth(np.array([[10.0]]), 2.0, 60.0)[0, 0]
    assert np.abs(row[x].astype(int) - expected.astype(int)).max() <= 12
    assert np.all(row[: pictures.MARGIN] == 0) and np.all(row[-pictures.MARGIN:] == 0)
    assert pictures.nice_depth_ticks(2.0, 60.0) == [5.0, 10.0, 20.0, 50.0]


def test_demo_depth_figure_size_margin_and_invalid_are_distinct(tmp_path):
    depth = _depth_with_margin()
    left = np.full((H, W, 3), 90, np.uint8)
    figure = depth_figure(left, depth, "frame 3, backend sgbm")
    legend_lines = 1 if pictures.text_width(
        "no depth: no match, or outside min/max_depth") + pictures.text_width(
        "not searched: the matcher's left margin (40 px)") + 2 * (pictures.SWATCH + 22) + 8 <= W else 2
    expected_height = 2 * H + 2 * pictures.TITLE_HEIGHT + pictures.COLOUR_BAR_HEIGHT \
        + legend_lines * pictures.LEGEND_LINE_HEIGHT
    path = tmp_path / "depth_0003.png"
    cv2.imwrite(str(path), figure)
    assert cv2.imread(str(path)).shape == (expected_height, W, 3)
    top = 2 * pictures.TITLE_HEIGHT + H
    panel = figure[top:top + H]
    margin = {tuple(p) for p in panel[:, :40].reshape(-1, 3)}
    assert margin == set(pictures.HATCH_BGR)                          # hatched, not black
    assert tuple(panel[55, 210]) == pictures.INVALID_BGR               # no match: grey
    assert not np.any(np.all(panel[:, 40:] == 0, axis=-1))             # no black anywhere in the depth


def test_error_map_separates_no_ground_truth_no_prediction_and_crop(tmp_path):
    h, w = 120, 400
    gt = np.full((h, w), np.nan, np.float32)
    gt[60:110:2, 40:360:2] = 10.0                    # sparse, inside the Garg crop
    pred = np.full((h, w), 11.0, np.float32)
    pred[60:110, 100:140] = np.nan                   # no prediction there
    mask = np.isfinite(gt) & np.isfinite(pred)
    abs_rel = np.where(mask, np.abs(pred - gt) / gt, np.nan).astype(np.float32)
    figure = error_map_picture(np.zeros((h, w, 3), np.uint8), pred, abs_rel, gt, KITTI_EIGEN, "frame_0002")
    top = 3 * pictures.TITLE_HEIGHT + 2 * h + pictures.COLOUR_BAR_HEIGHT
    panel = figure[top:top + h]
    assert tuple(panel[80, 120]) == pictures.MISSING_BGR
    assert tuple(panel[2, 200]) in set(pictures.HATCH_BGR)             # above the crop
    assert tuple(panel[55, 200]) == pictures.NO_DATA_BGR               # inside the crop, no ground truth
    err = cv2.applyColorMap(np.array([[round(255 * 0.1 / 0.3)]], np.uint8), cv2.COLORMAP_JET)[0, 0]
    assert np.abs(panel[80, 200].astype(int) - err.astype(int)).max() <= 3
    assert figure.shape[1] == w and figure.shape[0] > 3 * h + 2 * pictures.COLOUR_BAR_HEIGHT


def test_error_map_hatches_the_unsearched_margin_as_evaluation_md_says():
    """sgbm's unsearched left margin was magenta "no prediction" in the AbsRel panel, while
    docs/EVALUATION.md (and the depth panel above it) have it hatched (issue 26)."""
    h, w = 120, 400
    gt = np.full((h, w), 10.0, np.float32)            # dense ground truth everywhere
    pred = np.full((h, w), 11.0, np.float32)
    pred[:, :64] = np.nan                            # the margin sgbm never searches
    pred[60:70, 200:220] = np.nan                    # a real hole: still "no prediction"
    abs_rel = np.where(np.isfinite(pred), np.abs(pred - gt) / gt, np.nan).astype(np.float32)
    figure = error_map_picture(np.zeros((h, w, 3), np.uint8), pred, abs_rel, gt, KITTI_EIGEN, "f")
    top = 3 * pictures.TITLE_HEIGHT + 2 * h + pictures.COLOUR_BAR_HEIGHT
    panel = figure[top:top + h]
    margin = {tuple(p) for p in panel[:, :64].reshape(-1, 3)}
    assert margin == set(pictures.HATCH_BGR), margin
    assert tuple(panel[65, 210]) == pictures.MISSING_BGR
    page = (Path(__file__).resolve().parents[2] / "docs" / "EVALUATION.md").read_text()
    assert "unsearched margin (hatched" in page


def test_eval_pictures_are_named_by_frame_index(tmp_path):
    class Constant:
        name = "constant"

        def compute(self, left, right):
            return np.full(left.shape[:2], 20.0, np.float32)

    from ccnext_core.evaluation.evaluate import Camera

    gt = np.full((40, 100), 20.0, np.float32)
    image = np.zeros((40, 100, 3), np.uint8)
    samples = [EvalSample(f"frame_{i:04d}", image, image, gt, "disparity", 1_000 + i) for i in range(2)]
    run_evaluation(iter(samples), Constant(), Camera(100.0, 0.5), KITTI_EIGEN, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["frame_0000_error.png", "frame_0001_error.png"]


@pytest.mark.parametrize("text", ["short", "a much longer title than the strip can possibly hold " * 3])
def test_title_text_fits_its_strip(text):
    assert pictures.text_width(pictures.fit_text(text, 200)) <= 200 - 2 * pictures.MARGIN
