"""`ccnext-bag process` with the issue 19 options: the same depth/color, voxel clouds, cloud period
and robot mask as the live pipeline gives for the same messages; a wrong mask is one error line."""

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy")

from rclpy.serialization import deserialize_message  # noqa: E402
from small_bags import frame_messages, write_mcap_bag  # noqa: E402

from ccnext_core.bags.io import BagReader, read_images  # noqa: E402
from ccnext_core.scenes.sample import SceneConfig  # noqa: E402
from ccnext_ros.bag.cli import main  # noqa: E402
from ccnext_ros.bag.process import message_class  # noqa: E402
from ccnext_ros.conversions import image_to_array  # noqa: E402
from ccnext_ros.params import build_config  # noqa: E402
from ccnext_ros.processor import DepthProcessor, OutputSelection  # noqa: E402

SCENE = SceneConfig(width=96, height=48, fx=60.0, fy=60.0, cx=47.5, cy=23.5, baseline=0.1)
FRAMES = 6     # 10 Hz of stamps


def _mask(tmp_path, width=SCENE.width, height=SCENE.height):
    keep = np.full((height, width), 255, np.uint8)
    keep[30:, 40:70] = 0
    path = tmp_path / f"mask_{width}x{height}.png"
    cv2.imwrite(str(path), keep)
    return path


def _params(mask):
    return {"disparity_range": 16, "correlation_window_size": 5, "points_voxel_size": 0.02,
            "points_period_s": 0.25, "mask_image": str(mask)}


def _live_outputs(values):
    """What the node's pipeline gives for the bag's messages (in write order), every output selected."""
    processor = DepthProcessor(build_config(values))
    sides = {"/stereo/left/camera_info": ("info", "left"), "/stereo/right/camera_info": ("info", "right"),
             "/stereo/left/image_rect": ("image", "left"), "/stereo/right/image_rect": ("image", "right")}
    outputs = []
    for topic, log_time, data, msgtype in frame_messages(FRAMES, SCENE):
        kind, side = sides[topic]
        msg = deserialize_message(data, message_class(msgtype))
        if kind == "info":
            processor.add_info(side, msg)
            continue
        pair = processor.add_image(side, msg, log_time)
        if pair is not None:
            outputs.append(processor.process(pair, OutputSelection(color=True)))
    return outputs


def test_bag_outputs_match_the_live_pipeline(tmp_path, capsys):
    bag = write_mcap_bag(tmp_path / "in", FRAMES, SCENE)
    mask = _mask(tmp_path)
    values = _params(mask)
    out = tmp_path / "out"
    args = ["process", str(bag), "-o", str(out), "--outputs", "depth,disparity,points,depth/color", "--quiet"]
    for name, value in values.items():
        args += ["--param", f"{name}={value}"]
    assert main(args) == 0, capsys.readouterr().err
    assert "/stereo/depth/color" in capsys.readouterr().out
    with BagReader(out) as reader:
        counts = {t.topic: t.count for t in reader.topics}
        clouds = list(reader.messages({"/stereo/points2"}))
    assert counts["/stereo/depth"] == counts["/stereo/depth/color"] == FRAMES
    assert counts["/stereo/points2"] == 2              # stamps 0, 0.1, ..., 0.5 s: clouds at 0 and 0.3 s

    live = _live_outputs(values)
    colours = read_images(out, "/stereo/depth/color")
    depths = read_images(out, "/stereo/depth")
    for expected in live:
        stamp = expected.depth.header.stamp.sec * 1_000_000_000 + expected.depth.header.stamp.nanosec
        np.testing.assert_array_equal(colours[stamp], image_to_array(expected.color))
        np.testing.assert_array_equal(depths[stamp], image_to_array(expected.depth))
        keep = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) > 0
        assert np.isnan(depths[stamp][~keep]).all() and np.isfinite(depths[stamp][keep]).any()
    live_clouds = [o.points for o in live if o.points is not None]
    assert len(live_clouds) == len(clouds) == 2
    for raw, expected in zip(clouds, live_clouds, strict=True):
        cloud = deserialize_message(raw.data, message_class(raw.msgtype))
        assert cloud.height == 1 and cloud.is_dense and bytes(cloud.data) == bytes(expected.data)


def test_mask_of_the_wrong_size_is_one_error_line(tmp_path, capsys):
    bag = write_mcap_bag(tmp_path / "in", 2, SCENE)
    mask = _mask(tmp_path, 48, 24)
    code = main(["process", str(bag), "-o", str(tmp_path / "out"), "--quiet", "--param",
                 f"mask_image={mask}"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2
    assert [line for line in err if line.startswith("error:")] == [err[-1]]
    assert "mask_48x24.png is 48x24 but the left images are 96x48" in err[-1]
    code = main(["process", str(bag), "-o", str(tmp_path / "out2"), "--quiet", "--param",
                 f"mask_image={tmp_path / 'none.png'}"])
    assert code == 2 and "cannot read the mask" in capsys.readouterr().err.splitlines()[-1]
