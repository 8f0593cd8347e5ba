"""Training datasets: KITTI raw + split file, DrivingStereo, folder pairs, bags; malformed inputs."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ccnext_core.errors import DatasetError
from ccnext_core.training.datasets import (
    StereoPairs,
    bag_records,
    drivingstereo_records,
    folder_records,
    kitti_raw_records,
    read_pair_calibration,
)

CALIB = """calib_time: 09-Jan-2012 13:57:47
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 1 0 0 0 1 0 0 0 1
P_rect_02: 7.2e+02 0 6.0e+02 4.4e+01 0 7.2e+02 1.7e+02 0 0 0 1 0
S_rect_03: 1.242000e+03 3.750000e+02
R_rect_03: 1 0 0 0 1 0 0 0 1
P_rect_03: 7.2e+02 0 6.0e+02 -3.4e+02 0 7.2e+02 1.7e+02 0 0 0 1 0
"""


def write_image(path, value, size=(60, 120)):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((*size, 3), value, np.uint8))


def test_kitti_raw_split(tmp_path):
    drive = "2011_09_26/2011_09_26_drive_0001_sync"
    for frame in (5, 6):
        write_image(tmp_path / drive / "image_02" / "data" / f"{frame:010d}.png", 10)
        write_image(tmp_path / drive / "image_03" / "data" / f"{frame:010d}.png", 200)
    (tmp_path / "2011_09_26" / "calib_cam_to_cam.txt").write_text(CALIB)
    split = tmp_path / "train_files.txt"
    split.write_text(f"{drive} 5 l\n{drive} 6 r\n")
    records = kitti_raw_records(tmp_path, split)
    data = StereoPairs(records, 32, 64)
    first = data[0]
    assert first["first"].shape == (3, 32, 64) and first["first_is_left"]
    assert first["first"].max() == pytest.approx(10 / 255)
    assert first["second"].min() == pytest.approx(200 / 255)
    # The "r" line makes the right camera frame 0.
    assert not data[1]["first_is_left"] and data[1]["first"].min() == pytest.approx(200 / 255)
    # fx scales from the calibrated width (S_rect: 1242 px) to the training width.
    assert float(first["fx"]) == pytest.approx(720 * 64 / 1242)
    assert float(first["baseline"]) == pytest.approx((44 + 340) / 720, rel=1e-5)
    split.write_text(f"{drive} 5\n")
    with pytest.raises(DatasetError, match="expected"):
        kitti_raw_records(tmp_path, split)
    split.write_text(f"{drive} 7 l\n")
    with pytest.raises(DatasetError, match="no image"):
        kitti_raw_records(tmp_path, split)


def test_drivingstereo_layout(tmp_path):
    for side, value in (("left", 30), ("right", 90)):
        write_image(tmp_path / f"train-{side}-image" / "2018-07-09" / "a.jpg", value)
    records = drivingstereo_records(tmp_path)
    assert len(records) == 1 and records[0].name == "2018-07-09/a"
    sample = StereoPairs(records, 32, 64)[0]
    assert math.isnan(float(sample["baseline"]))
    with pytest.raises(DatasetError, match="DrivingStereo"):
        drivingstereo_records(tmp_path / "nothing")


def test_folder_pairs_with_json_calibration(tmp_path):
    write_image(tmp_path / "left" / "x.png", 1)
    write_image(tmp_path / "right" / "x.png", 2)
    (tmp_path / "calib.json").write_text(json.dumps({"fx": 451.0, "baseline_meters": 0.075, "width": 120}))
    records = folder_records(tmp_path / "left", tmp_path / "right", tmp_path / "calib.json")
    sample = StereoPairs(records, 32, 64)[0]
    assert float(sample["fx"]) == pytest.approx(451.0 * 64 / 120)
    assert float(sample["baseline"]) == pytest.approx(0.075)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(DatasetError, match="fx and baseline"):
        read_pair_calibration(tmp_path / "bad.json")
    write_image(tmp_path / "left" / "y.png", 1)
    with pytest.raises(DatasetError, match="no right image"):
        folder_records(tmp_path / "left", tmp_path / "right")


def test_bag_with_ground_truth(tmp_path):
    synthetic = pytest.importorskip("ccnext_core.scenes.sample")
    config = synthetic.SceneConfig(width=128, height=64, fx=72.0, fy=72.0, cx=63.5, cy=31.5, frames=2,
                                   supersample=1)
    synthetic.write_sample_bag(tmp_path / "bag", config)
    records = bag_records([tmp_path / "bag"], height=32, width=64)
    assert len(records) == 2
    data = StereoPairs(records, 32, 64, with_ground_truth=True)
    sample = data[0]
    gt = sample["gt_disparity"]
    assert gt.shape == (1, 32, 64) and torch.isfinite(gt).all()
    frame = synthetic.render_frame(config, 0)
    expected = 72.0 * 0.5 * 0.54 / frame.depth[::2, ::2]
    np.testing.assert_allclose(gt[0].numpy(), expected, rtol=1e-4)
    with pytest.raises(DatasetError):
        bag_records([tmp_path / "missing_bag"])


def test_bag_with_per_camera_stamps_pairs_only_with_approximate_sync():
    bare = Path(__file__).resolve().parents[2] / "bags" / "synthetic_kitti_bare.mcap"
    with pytest.raises(DatasetError, match="exact stamp matching.*--approximate-sync"):
        bag_records([bare], height=32, width=64)
    records = bag_records([bare], approximate=True, slop_s=0.005, height=32, width=64)
    assert len(records) == 8 and records[0].left.shape == (32, 64, 3)
    with pytest.raises(DatasetError, match="within 0.001 s; try a larger --sync-slop"):
        bag_records([bare], approximate=True, slop_s=0.001)
