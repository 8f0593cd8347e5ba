"""depth_node with the issue 19 outputs: calibration health in /diagnostics (WARN within one period
when the right camera sags 3 px), depth/color, the robot mask at start and as a live change."""

import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
import test_depth_node as base  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402

from ccnext_ros.conversions import image_to_array, stamp_to_ns  # noqa: E402

pytestmark = [pytest.mark.ros]
harness_factory = base.harness_factory   # the fixture: a DepthNode and a publishing / recording helper node
SECOND = 1_000_000_000


def _sagged_pair(stamp_ns, px=3):
    left, right = scene.stereo_arrays()
    right = np.ascontiguousarray(np.concatenate([np.repeat(right[:1], px, axis=0), right[:-px]], axis=0))
    return scene.image_msg(left, stamp_ns), scene.image_msg(right, stamp_ns)


def _calibration_statuses(messages):
    return [s for m in messages for s in m.status if s.name.endswith(" calibration")]


@pytest.mark.timeout(90)
def test_calibration_health_warns_within_one_period(harness_factory):
    harness = harness_factory(status_period_s=0.5, calibration_check_period_s=0.5)
    diagnostics = []
    harness.io.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 10)
    stamp = 10 * SECOND
    assert harness.depth_for(stamp) is not None
    assert harness.spin_until(lambda: _calibration_statuses(diagnostics), timeout=5)
    good = _calibration_statuses(diagnostics)[-1]
    assert good.level == DiagnosticStatus.OK and good.message.startswith("calibration ok")
    assert good.name == "depth_node: / calibration"
    assert {kv.key for kv in good.values} == {"baseline", "intrinsics", "size", "rows"}

    # The right camera sags by 3 px, same calibration: at 10 pairs/s of stamps the next periodic
    # check (0.5 s of stamps) finds it, and the next /diagnostics says it.
    before = len(diagnostics)
    start = time.monotonic()
    warned = []

    def warn_seen():
        statuses = _calibration_statuses(diagnostics[before:])
        warned[:] = [s for s in statuses if s.level == DiagnosticStatus.WARN]
        return bool(warned)

    for i in range(1, 40):
        harness.publish_infos(stamp + i * SECOND // 10)
        harness.publish_pair(stamp + i * SECOND // 10, *_sagged_pair(stamp + i * SECOND // 10))
        if harness.spin_until(warn_seen, timeout=0.1):
            break
    assert warned, "no calibration WARN"
    assert time.monotonic() - start < 10
    assert "rows differ by 3." in warned[0].message
    assert "the pair is not rectified or the calibration is stale" in warned[0].message
    said = [n for n in harness.node.processor.notices if "calibration health" in n]
    assert len(said) == 1  # once per calibration, however many checks fail


@pytest.mark.timeout(60)
def test_depth_color_follows_its_subscribers(harness_factory):
    harness = harness_factory(outputs=("depth",))
    assert not harness.node._selection().color
    colours = []
    harness.io.create_subscription(Image, "depth/color", colours.append, 10)
    assert harness.spin_until(lambda: harness.node._selection().color)
    stamp = 20 * SECOND
    depth = harness.depth_for(stamp)
    assert depth is not None
    assert harness.spin_until(lambda: any(stamp_to_ns(m.header.stamp) >= stamp for m in colours))
    colour = next(m for m in colours if m.header.stamp == depth.header.stamp)
    assert colour.encoding == "rgb8" and colour.header.frame_id == depth.header.frame_id
    grey = ~np.isfinite(image_to_array(depth))
    assert (image_to_array(colour)[grey] == 150).all() and grey.any() and not grey.all()


def _mask(tmp_path, width, height, name):
    keep = np.full((height, width), 255, np.uint8)
    keep[:, -40:] = 0
    cv2.imwrite(str(tmp_path / name), keep)
    return str(tmp_path / name)


@pytest.mark.timeout(60)
def test_robot_mask_live_change_is_refused_when_the_size_is_wrong(harness_factory, tmp_path):
    harness = harness_factory(mask_image=_mask(tmp_path, scene.WIDTH, scene.HEIGHT, "fits.png"))
    depth = harness.depth_for(30 * SECOND)
    assert depth is not None and np.isnan(image_to_array(depth)[:, -40:]).all()
    small = _mask(tmp_path, 80, 32, "small.png")
    result = harness.node.set_parameters([Parameter("mask_image", value=small)])
    assert not result[0].successful
    assert "small.png is 80x32 but the left images are 160x64" in result[0].reason
    result = harness.node.set_parameters([Parameter("mask_image", value=str(tmp_path / "none.png"))])
    assert not result[0].successful and "cannot read the mask" in result[0].reason
    assert harness.node.get_parameter("mask_image").value.endswith("fits.png")
    assert harness.node.set_parameters([Parameter("mask_image", value="")])[0].successful


@pytest.mark.timeout(60)
def test_robot_mask_of_the_wrong_size_at_start_publishes_nothing(harness_factory, tmp_path):
    harness = harness_factory(mask_image=_mask(tmp_path, 80, 32, "small.png"))
    assert harness.depth_for(40 * SECOND, timeout=3.0) is None
    assert harness.node.published == 0
    assert len(harness.node._mask_errors_said) == 1          # one error line, however many pairs
    assert "small.png is 80x32 but the left images are 160x64" in next(iter(harness.node._mask_errors_said))


@pytest.mark.timeout(60)
def test_unreadable_mask_is_one_error_line_at_start(tmp_path):
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args", "-p",
                             f"mask_image:={tmp_path / 'missing.png'}"],
                            capture_output=True, text=True, timeout=50)
    assert result.returncode == 1, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert "Traceback" not in result.stderr
    assert len(lines) == 1 and lines[0].startswith("error: parameter 'mask_image': ") and \
        "missing.png: cannot read the mask" in lines[0]
