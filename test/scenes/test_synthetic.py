"""The synthetic scene: exact geometry, and the committed sample bags match the generator bit for bit."""

from pathlib import Path

import numpy as np
import pytest

from ccnext_core.bags.io import BagReader, iter_stereo_frames
from ccnext_core.scenes.sample import (
    CAMERA_HEIGHT_M,
    KITTI_LEFT_TX_M,
    SceneConfig,
    camera_infos,
    camera_pose,
    render_frame,
    right_stamp_offset_ns,
)
from ccnext_core.stereo.geometry import StereoCamera

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
BARE = REPO / "bags" / "synthetic_kitti_bare.mcap"
COMPRESSED = REPO / "bags" / "synthetic_stereo_compressed"
SMALL = SceneConfig(width=96, height=32, fx=60.0, fy=60.0, cx=47.5, cy=15.5, supersample=1)


def test_ground_depth_is_exact_below_the_horizon():
    frame = render_frame(SMALL, 0)  # frame 0: no yaw, no sway, camera 1.65 m above the ground plane
    assert np.allclose(camera_pose(SMALL, 0), np.eye(4))
    v = SMALL.height - 1
    expected = CAMERA_HEIGHT_M * SMALL.fy / (v - SMALL.cy)
    # the bottom row's centre sees the ground (nothing stands in front of the camera at the start)
    assert frame.depth[v, SMALL.width // 2] == pytest.approx(expected, rel=1e-6)
    assert np.isfinite(frame.depth).all() and frame.depth.min() > 0


def test_right_view_is_rendered_from_the_right_camera():
    config = SceneConfig(width=160, height=48, fx=90.0, fy=90.0, cx=79.5, cy=23.5, supersample=1)
    frame = render_frame(config, 5)
    disparity = config.fx * config.baseline / frame.depth
    rows, cols = np.mgrid[0:config.height, 0:config.width]
    target = np.rint(cols - disparity).astype(int)
    inside = target >= 0
    # a left pixel re-found in the right image at u - d: most pixels agree exactly (no occlusion),
    # while a merely shifted copy of the left image would agree everywhere
    left = frame.left.astype(int)
    right = frame.right[rows[inside], target[inside]].astype(int)
    close = np.abs(left[inside] - right).max(axis=1) <= 24
    assert 0.6 < close.mean() < 0.999
    assert not np.array_equal(frame.left, frame.right)


def test_camera_infos_encode_the_baseline_with_and_without_a_left_offset():
    for tx in (0.0, KITTI_LEFT_TX_M):
        left, right = camera_infos(SceneConfig(), left_tx=tx)
        assert StereoCamera.from_camera_infos(left, right).baseline == pytest.approx(0.54)
        assert left.p[0, 3] == pytest.approx(SceneConfig().fx * tx)


@pytest.mark.parametrize("index", [0, 19])
def test_sample_bag_frames_regenerate_bitwise(index):
    config = SceneConfig()
    frames = list(iter_stereo_frames(SAMPLE))
    assert len(frames) == config.frames
    frame = render_frame(config, index)
    stored = frames[index]
    assert stored.stamp_ns == frame.stamp_ns
    assert np.array_equal(stored.left, frame.left)
    assert np.array_equal(stored.right, frame.right)
    assert np.array_equal(stored.depth, frame.depth)


def test_bare_mcap_matches_the_generator_with_kitti_stamps():
    frames = list(iter_stereo_frames(BARE, approximate=True, slop_s=0.01))
    assert len(frames) == 8
    with BagReader(BARE) as reader:
        assert {t.topic for t in reader.topics} == {
            "/kitti/camera_color_left/image_raw", "/kitti/camera_color_left/camera_info",
            "/kitti/camera_color_right/image_raw", "/kitti/camera_color_right/camera_info"}
    frame = render_frame(SceneConfig(frames=8), 3)
    assert np.array_equal(frames[3].left, frame.left) and np.array_equal(frames[3].right, frame.right)
    assert frames[3].left_info.p[0, 3] == pytest.approx(SceneConfig().fx * KITTI_LEFT_TX_M)
    assert 2_000_000 <= right_stamp_offset_ns(3) <= 5_000_000


def test_compressed_sample_holds_the_sample_frames_bit_for_bit():
    """The generator wrote the first frames of the sample sequence (re-rendered above) as lossless png
    CompressedImage: decoded, they equal the raw sample's images."""
    compressed = list(iter_stereo_frames(COMPRESSED))
    raw = list(iter_stereo_frames(SAMPLE))
    assert len(compressed) == 6
    with BagReader(COMPRESSED) as reader:
        assert reader.topic_type("/stereo/left/image_rect/compressed") == "sensor_msgs/msg/CompressedImage"
    for a, b in zip(compressed, raw[:6], strict=True):
        assert a.stamp_ns == b.stamp_ns
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
        assert np.array_equal(a.depth, b.depth, equal_nan=True)
