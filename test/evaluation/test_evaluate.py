"""ccnext-eval: ground-truth readers, per-image metrics, pictures, CLI, and a real KITTI pair."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from ccnext_core.evaluation.evaluate import (
    Camera,
    EvalSample,
    EvaluationError,
    compare_labels,
    evaluate_prediction,
    main,
    read_ground_truth,
    read_pfm,
    run_evaluation,
)
from ccnext_core.evaluation.metrics import KITTI_EIGEN


def write_pfm(path, image, little_endian=True):
    """Writer for the test: rows bottom-up, negative scale = little endian."""
    h, w = image.shape
    header = f"Pf\n{w} {h}\n{-1.0 if little_endian else 1.0}\n".encode()
    data = np.ascontiguousarray(image[::-1]).astype("<f4" if little_endian else ">f4").tobytes()
    path.write_bytes(header + data)


@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_rows_are_returned_top_down(tmp_path, little_endian):
    image = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_pfm(tmp_path / "d.pfm", image, little_endian)
    np.testing.assert_array_equal(read_pfm(tmp_path / "d.pfm"), image)
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\0\0\0")
    with pytest.raises(EvaluationError, match="not a PFM"):
        read_pfm(tmp_path / "bad.pfm")


def test_ground_truth_png_npy(tmp_path):
    values = np.array([[0, 256, 512], [1280, 0, 25600]], dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "gt.png"), values)
    gt = read_ground_truth(tmp_path / "gt.png")
    np.testing.assert_array_equal(gt, [[np.nan, 1, 2], [5, np.nan, 100]])
    np.save(tmp_path / "gt.npy", np.array([[2.0, 0.0]]))
    np.testing.assert_array_equal(read_ground_truth(tmp_path / "gt.npy"), [[2.0, np.nan]])
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(EvaluationError, match="uint16"):
        read_ground_truth(tmp_path / "rgb.png")


class ConstantBackend:
    name = "constant"

    def __init__(self, disparity):
        self.disparity = disparity

    def compute(self, left, right):
        return np.full(left.shape[:2], self.disparity, np.float32)


def test_metrics_from_disparity_ground_truth_and_pictures(tmp_path):
    h, w = 40, 100
    gt = np.full((h, w), 20.0, np.float32)
    gt[:5] = np.nan
    left = np.zeros((h, w, 3), np.uint8)
    sample = EvalSample("a", left, left, gt, "disparity")
    camera = Camera(fx=100.0, baseline=0.5)                 # depth = 50 / 20 = 2.5 m
    protocol = KITTI_EIGEN
    metrics, pred_depth, abs_rel = evaluate_prediction(sample, np.full((h, w), 25.0), camera, protocol)
    assert metrics["epe"] == pytest.approx(5.0) and metrics["d1"] == 1.0
    assert metrics["abs_rel"] == pytest.approx(0.2)         # pred 2.0 m against 2.5 m
    assert np.nanmax(abs_rel) == pytest.approx(0.2)
    # Half-resolution predictions are resized and their values scaled by 2.
    metrics_half, _, _ = evaluate_prediction(sample, np.full((h // 2, w // 2), 10.0), camera, protocol)
    assert metrics_half["epe"] == pytest.approx(0.0, abs=1e-5)
    summary = run_evaluation(iter([sample, EvalSample("b", left, left, gt, "disparity")]),
                             ConstantBackend(22.0), camera, protocol, tmp_path / "out")
    assert summary["images"] == 2 and summary["median"]["epe"] == pytest.approx(2.0)
    lines = (tmp_path / "out" / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("image,epe,d1") and len(lines) == 3
    picture = cv2.imread(str(tmp_path / "out" / "a_error.png"))
    assert picture.shape[1] == w and picture.shape[0] > 3 * h     # panels + titles, colour bars, legend


def test_without_a_camera_it_says_once_why_there_is_no_error_picture(tmp_path, capsys):
    gt = np.full((40, 100), 20.0, np.float32)
    left = np.zeros((40, 100, 3), np.uint8)
    samples = iter([EvalSample(name, left, left, gt, "disparity") for name in ("a", "b")])
    summary = run_evaluation(samples, ConstantBackend(22.0), None, KITTI_EIGEN, tmp_path / "out")
    assert summary["images"] == 2 and not list((tmp_path / "out").glob("*_error.png"))
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "no error pictures" in err[0] and "--fx and --baseline" in err[0]


def test_depth_ground_truth_gives_disparity_metrics_with_a_camera():
    gt_depth = np.full((30, 60), 5.0, np.float32)
    image = np.zeros((30, 60, 3), np.uint8)
    sample = EvalSample("d", image, image, gt_depth, "depth")
    metrics, _, _ = evaluate_prediction(sample, np.full((30, 60), 10.0), Camera(100.0, 0.5), KITTI_EIGEN)
    assert metrics["epe"] == pytest.approx(0.0) and metrics["abs_rel"] == pytest.approx(0.0)


def test_cli_user_mistakes_print_one_error_line(tmp_path, capsys):
    assert main(["--backend", "sgbm", "--left", "a.png", "--right", "b.png", "--gt", "c.png"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot read a.png")
    assert main(["--backend", "sgbm"]) == 2
    assert capsys.readouterr().err.startswith("error: give")
    assert main(["--fx", "100", "--left", "a"]) == 2
    assert "--fx and --baseline" in capsys.readouterr().err


def test_cli_compare(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for name, shift in (("a", 0.0), ("b", 0.05)):
        rows = ["image,abs_rel"] + [f"i{i},{v + shift}" for i, v in enumerate(rng.random(12))]
        (tmp_path / f"{name}.csv").write_text("\n".join(rows) + "\n")
    assert main(["--compare", str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]) == 0
    assert "abs_rel" in capsys.readouterr().out


def test_sgbm_on_kitti_2015_pair(shared_dir, tmp_path, capsys):
    pytest.importorskip("ccnext_core.stereo.sgbm")
    data = shared_dir / "data" / "kitti_stereo2015_000005"
    out = tmp_path / "kitti"
    code = main(["--backend", "sgbm", "--left", str(data / "stereo_left.png"), "--right",
                 str(data / "stereo_right.png"), "--gt", str(data / "gt_disparity.png"),
                 "--fx", "721.5377", "--baseline", "0.5327", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    print(json.dumps(summary["mean"]))
    # SGBM on KITTI: most valid pixels within 3 px; depth good to ~10 % where it answers.
    assert summary["mean"]["d1"] < 0.2 and summary["mean"]["abs_rel"] < 0.2
    assert 0.3 < summary["mean"]["disparity_density"] <= 1.0
    assert (out / "stereo_left_error.png").is_file()


def test_flyingthings_pfm_ground_truth_matches_sgbm(shared_dir, tmp_path):
    pytest.importorskip("ccnext_core.stereo.sgbm")
    data = shared_dir / "data" / "flyingthings3d"
    gt = read_ground_truth(data / "0006_disp_left.pfm")
    assert gt.shape == (540, 960)
    code = main(["--backend", "sgbm", "--left", str(data / "0006_left.png"),
                 "--right", str(data / "0006_right.png"), "--gt", str(data / "0006_disp_left.pfm"),
                 "--out", str(tmp_path), "--no-pictures"])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    # An upside-down ground truth would give an EPE of tens of pixels.
    assert summary["median"]["epe"] < 10


BARE = Path(__file__).resolve().parents[2] / "bags" / "synthetic_kitti_bare.mcap"


def _bare_bag_with_depth(path):
    """bags/synthetic_kitti_bare.mcap (right camera 2 ms after the left) plus a constant 10 m
    ground-truth depth image per frame, stamped like the left camera."""
    from ccnext_core.bags.io import BagReader, BagWriter, header_stamp_ns, image_msg, serialize

    with BagReader(BARE) as reader:
        messages = [(m.log_time_ns, m.topic, m.data, m.msgtype) for m in reader.messages()]
    depth = np.full((192, 640), 10.0, np.float32)
    depths = [(log - 1, "/kitti/camera_color_left/depth_gt",
               serialize(image_msg(depth, "32FC1", log - 1, "camera_color_left")), "sensor_msgs/msg/Image")
              for log, topic, _, _ in messages if topic == "/kitti/camera_color_left/image_raw"]
    with BagWriter(path) as writer:
        for log, topic, data, msgtype in sorted(messages + depths):
            writer.write(topic, log, data, msgtype)
    with BagReader(path) as reader:
        stamps = [header_stamp_ns(m) for m in reader.messages(["/kitti/camera_color_left/depth_gt"])]
    assert len(stamps) == 8


def test_cli_bag_with_per_camera_stamps_needs_approximate_sync(tmp_path, capsys, monkeypatch):
    import ccnext_core.evaluation.evaluate as evaluate

    bag = tmp_path / "bag"
    _bare_bag_with_depth(bag)
    assert main(["--backend", "sgbm", "--bag", str(bag), "--out", str(tmp_path / "exact"),
                 "--no-pictures"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "exact stamp matching" in err and "--approximate-sync" in err
    built = []
    real = evaluate.make_backend
    monkeypatch.setattr(evaluate, "make_backend", lambda *a, **k: built.append(real(*a, **k)) or built[-1])
    assert main(["--backend", "sgbm", "--bag", str(bag), "--approximate-sync", "--sync-slop", "0.005",
                 "--sgbm-disparity-range", "32", "--sgbm-window", "5", "--out", str(tmp_path / "approx"),
                 "--no-pictures"]) == 0
    summary = json.loads((tmp_path / "approx" / "summary.json").read_text())
    assert summary["images"] == 8 and summary["backend"] == "sgbm"
    assert built[0].config.disparity_range == 32 and built[0].config.correlation_window_size == 5
    assert main(["--backend", "sgbm", "--bag", str(bag), "--approximate-sync", "--sync-slop", "0.001",
                 "--out", str(tmp_path / "tight"), "--no-pictures"]) == 2
    assert "try a larger --sync-slop" in capsys.readouterr().err


@pytest.mark.parametrize(("option", "message"), [
    (["--sgbm-disparity-range", "30"], "error: --sgbm-disparity-range must be a multiple of 16"),
    (["--sgbm-window", "4"], "error: --sgbm-window must be odd"),
])
def test_cli_rejects_bad_sgbm_settings(tmp_path, capsys, option, message):
    for name in ("l.png", "r.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((32, 64, 3), np.uint8))
    np.save(tmp_path / "gt.npy", np.ones((32, 64), np.float32))
    assert main(["--backend", "sgbm", "--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
                 "--gt", str(tmp_path / "gt.npy"), "--out", str(tmp_path / "o"), *option]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message)


def test_sgbm_options_need_the_sgbm_backend(capsys):
    assert main(["--backend", "ccnext", "--left", "a", "--right", "b", "--gt", "c",
                 "--sgbm-window", "5"]) == 2
    assert "need --backend sgbm" in capsys.readouterr().err


def test_cli_compare_labels_same_named_files_by_folder(tmp_path, capsys):
    rng = np.random.default_rng(1)
    for name, shift in (("baseline", 0.0), ("tuned", 0.05)):
        (tmp_path / "runs" / name).mkdir(parents=True)
        rows = ["image,abs_rel"] + [f"i{i},{v + shift}" for i, v in enumerate(rng.random(12))]
        (tmp_path / "runs" / name / "metrics.csv").write_text("\n".join(rows) + "\n")
    assert main(["--compare", str(tmp_path / "runs" / "baseline" / "metrics.csv"),
                 str(tmp_path / "runs" / "tuned" / "metrics.csv")]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "median baseline/metrics" in header and "median tuned/metrics" in header
    assert compare_labels(["x/a.csv", "y/b.csv"]) == ("a", "b")


def test_cli_compare_of_a_constant_metric_warns_nothing_and_keeps_the_header_aligned(tmp_path, capsys):
    """A density of 1.0 on every image (a network predicts everywhere) leaked scipy's "Input data has
    range zero" UserWarning, and a name wider than 10 characters (disparity_density) pushed its row
    out from under the header (issue 26)."""
    import warnings

    rng = np.random.default_rng(2)
    for name, shift, density in (("sgbm", 0.0, None), ("ccnext", 0.05, 1.0)):
        rows = ["image,abs_rel,disparity_density"] + [
            f"i{i},{v + shift},{density if density is not None else 0.8 + 0.01 * v}"
            for i, v in enumerate(rng.random(12))]
        (tmp_path / f"{name}.csv").write_text("\n".join(rows) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # any warning from scipy fails the test
        assert main(["--compare", str(tmp_path / "sgbm.csv"), str(tmp_path / "ccnext.csv")]) == 0
    lines = capsys.readouterr().out.splitlines()
    header, rows = lines[0], lines[1:]
    # every column's right edge (its last character) in the header is where the rows' cells end
    edges, at = [], len("metric")
    for label in (" n", "median sgbm", "median ccnext", "shapiro A", "shapiro B", "wilcoxon", "bonferroni"):
        at = header.index(label, at) + len(label)
        edges.append(at)
    for row in rows:
        cells = [m.end() for m in re.finditer(r"\S+", row.replace(" *", ""))][1:]
        assert cells == edges, f"\n{header}\n{row}"
    density = next(row for row in rows if row.startswith("disparity_density"))
    assert density.split()[5] == "n/a"   # shapiro of the constant column: not run
