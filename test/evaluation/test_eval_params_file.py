"""ccnext-eval --params-file: the depth_node params file's sgbm settings and network size apply."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from ccnext_core.bags.params_file import read_params_file
from ccnext_core.evaluation.evaluate import _network_size, _parser, _sgbm_config, main

KITTI_PARAMS = Path(__file__).resolve().parents[2] / "config" / "kitti.yaml"
SHIFT = 24   # px, the scene's true disparity


@pytest.fixture
def pair(tmp_path):
    rng = np.random.default_rng(3)
    left = cv2.GaussianBlur(rng.integers(0, 256, (48, 240, 3), dtype=np.uint8), (3, 3), 0.7)
    right = np.ascontiguousarray(np.roll(left, -SHIFT, axis=1))
    cv2.imwrite(str(tmp_path / "l.png"), left)
    cv2.imwrite(str(tmp_path / "r.png"), right)
    np.save(tmp_path / "gt.npy", np.full((48, 240), float(SHIFT), np.float32))
    return ["--backend", "sgbm", "--left", str(tmp_path / "l.png"), "--right", str(tmp_path / "r.png"),
            "--gt", str(tmp_path / "gt.npy"), "--no-pictures", "--fx", "100", "--baseline", "0.5"]


def _summary(capsys, argv):
    assert main(argv) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_params_file_sgbm_settings_equal_the_same_options(tmp_path, capsys, pair):
    params = read_params_file(KITTI_PARAMS, "depth_node")
    assert (params["disparity_range"], params["correlation_window_size"]) != (64, 15)  # not the defaults
    from_file = _summary(capsys, [*pair, "--out", str(tmp_path / "a"), "--params-file", str(KITTI_PARAMS)])
    explicit = _summary(capsys, [*pair, "--out", str(tmp_path / "b"), "--sgbm-disparity-range",
                                 str(params["disparity_range"]), "--sgbm-window",
                                 str(params["correlation_window_size"])])
    defaults = _summary(capsys, [*pair, "--out", str(tmp_path / "c")])
    assert from_file["median"] == explicit["median"]
    assert from_file["median"] != defaults["median"]


def test_params_file_values_and_overrides():
    args = _parser().parse_args(["--backend", "sgbm", "--params-file", str(KITTI_PARAMS),
                                 "--sgbm-window", "7"])
    params = read_params_file(KITTI_PARAMS, "depth_node")
    sgbm = _sgbm_config(args, params)
    assert sgbm.correlation_window_size == 7                          # the option wins
    assert sgbm.disparity_range == params["disparity_range"]
    assert _network_size(args, params) == (params["input_width"], params["input_height"])
    assert _network_size(_parser().parse_args(["--size", "320x96"]), params) == (320, 96)
    assert _network_size(_parser().parse_args([]), {}) == (640, 192)


@pytest.mark.parametrize(("text", "message"), [
    ("depth_node:\n  ros__parameters:\n    disparity_range: 40\n", "multiple of 16"),
    ("other_node:\n  ros__parameters:\n    disparity_range: 64\n", "no 'depth_node:' or '/**:' section"),
    ("depth_node: [\n", "not valid YAML"),
])
def test_bad_params_file_is_one_error_line(tmp_path, capsys, pair, text, message):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    assert main([*pair, "--out", str(tmp_path / "o"), "--params-file", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0]
