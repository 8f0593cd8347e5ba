"""Fault catalogue: the processor's rule that a camera whose last three camera_infos carry one
calibration is not waited for (`DepthProcessor._calibration_stable`, issue 24), attacked with
calibrations that change and camera_infos that come late, early, never, or from a looping bag.

- test_a_camera_mode_switch_waits_for_its_late_camera_info: images of a new size (a camera switched
  mode) after three equal camera_infos used the newest, old-size one at once and dropped the pair with
  "camera_info is 160x64 but the images are 320x128"; the late camera_info of the new size is now
  waited for. (Failed before the fix.)
- test_an_alternating_calibration_is_always_waited_for[alternating / every frame]: two calibrations
  taking turns, or one that changes each frame, are never "stable": each late camera_info is waited
  for and used.
- test_a_bag_loop_keeps_the_calibration_and_the_wait_rule: after stamps go back (a looping bag), a
  stable calibration is still used at once, without waiting out info_wait_s.
- test_no_camera_info_at_all_is_one_input_error_after_the_wait: nothing is taken as stable before any
  camera_info came.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from test_processor import SECOND, ConstantDisparity, _infos_at, _pair_at, _processor  # noqa: E402

from ccnext_ros.processor import InputError  # noqa: E402

WAIT_S = 5.0   # far longer than any late camera_info below (0.2 s): a test that waits it out fails


def _late_infos(processor, stamp_ns, delay_s=0.2, **kwargs) -> threading.Timer:
    """Both camera_infos of ``stamp_ns`` added ``delay_s`` from now (a driver thread behind its images)."""
    def add():
        for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp_ns, **kwargs), strict=True):
            processor.add_info(side, info)
    timer = threading.Timer(delay_s, add)
    timer.start()
    return timer


def _stable(processor, count=3, fx=scene.FX):
    for n in range(1, count + 1):
        _infos_at(processor, n * SECOND, fx=fx)
        processor.process(_pair_at(processor, n * SECOND))


def test_a_camera_mode_switch_waits_for_its_late_camera_info():
    processor = _processor(ConstantDisparity())
    _stable(processor)                                    # three 160x64 camera_infos
    stamp = 4 * SECOND
    image = np.zeros((128, 320, 3), np.uint8)             # the camera now sends 320x128
    assert processor.add_image("left", scene.image_msg(image, stamp, "rgb8"), 1) is None
    pair = processor.add_image("right", scene.image_msg(image, stamp, "rgb8"), 2)
    timer = _late_infos(processor, stamp, width=320, height=128)
    try:
        out = processor.process(pair, info_wait_s=WAIT_S)
    finally:
        timer.join()
    assert (out.depth_info.width, out.depth_info.height) == (320, 128)


@pytest.mark.parametrize("name", ["alternating", "every frame"])
def test_an_alternating_calibration_is_always_waited_for(name):
    fx_of = {"alternating": lambda n: 100.0 + 10.0 * (n % 2), "every frame": lambda n: 100.0 + n}[name]
    processor = _processor(ConstantDisparity())
    for n in range(1, 7):
        _infos_at(processor, n * SECOND, fx=fx_of(n))
        processor.process(_pair_at(processor, n * SECOND))
    pair = _pair_at(processor, 7 * SECOND)
    timer = _late_infos(processor, 7 * SECOND, fx=fx_of(7))
    try:
        out = processor.process(pair, info_wait_s=WAIT_S)
    finally:
        timer.join()
    assert out.depth_info.k[0] == fx_of(7), name


def test_a_bag_loop_keeps_the_calibration_and_the_wait_rule():
    processor = _processor(ConstantDisparity())
    _stable(processor, count=4)
    _infos_at(processor, 1 * SECOND)                      # the bag starts again
    with pytest.raises(InputError, match="stamp went back"):
        processor.process(_pair_at(processor, 1 * SECOND))
    for n in (2, 3, 4):
        _infos_at(processor, n * SECOND)
        processor.process(_pair_at(processor, n * SECOND))
    pair = _pair_at(processor, 5 * SECOND)                # its camera_info never comes
    start = time.monotonic()
    out = processor.process(pair, info_wait_s=WAIT_S)
    assert time.monotonic() - start < WAIT_S / 2
    assert out.depth_info.k[0] == scene.FX


def test_no_camera_info_at_all_is_one_input_error_after_the_wait():
    processor = _processor(ConstantDisparity())
    start = time.monotonic()
    with pytest.raises(InputError, match="no camera_info received yet"):
        processor.process(_pair_at(processor, SECOND), info_wait_s=0.3)
    assert time.monotonic() - start >= 0.25
