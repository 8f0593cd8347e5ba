"""Status figures -> diagnostic_msgs/DiagnosticArray (ccnext_ros.diagnostics)."""

import dataclasses

import pytest

pytest.importorskip("diagnostic_msgs")

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402

from ccnext_ros.diagnostics import StatusFigures, build_diagnostics, level_and_message  # noqa: E402

HEALTHY = StatusFigures(period_s=5.0, left_images_per_s=10.0, right_images_per_s=10.0, pairs_per_s=10.0,
                        outputs_per_s=8.0, pairs=50, outputs=40, dropped_newer=10, dropped_newer_total=12,
                        dropped_unpaired_total=3, median_latency_s=0.042, backend="sgbm", idle=False,
                        input_publishers=2, input_warnings=0, backend_failures=0)


def _level(**changes):
    return level_and_message(dataclasses.replace(HEALTHY, **changes))


def test_healthy_period_is_ok_with_every_figure_as_key_value():
    array = build_diagnostics(HEALTHY, "depth_node", "/stereo", "stereo_left_optical", Time(sec=7, nanosec=5))
    assert array.header.stamp.sec == 7 and len(array.status) == 1
    status = array.status[0]
    assert status.level == DiagnosticStatus.OK and status.message == "ok"
    assert status.name == "depth_node: /stereo" and status.hardware_id == "stereo_left_optical"
    values = {kv.key: kv.value for kv in status.values}
    assert values["input left (img/s)"] == "10.00" and values["output (1/s)"] == "8.00"
    assert values["dropped pairs, newer arrived (total)"] == "12" and values["median latency"] == "42 ms"
    assert values["backend"] == "sgbm" and values["unpaired images (total)"] == "3"
    assert values["median backend compute"] == "n/a"   # nothing said of the backend's part


def test_the_backends_part_of_the_latency_is_a_value_of_its_own():
    figures = dataclasses.replace(HEALTHY, median_compute_s=0.0314, median_queued_s=0.0021)
    array = build_diagnostics(figures, "depth_node", "/stereo", "left", Time())
    values = {kv.key: kv.value for kv in array.status[0].values}
    assert values["median backend compute"] == "31 ms" and values["median latency"] == "42 ms"
    assert values["median queued behind the previous pair"] == "2 ms"


def test_root_namespace_and_missing_hardware_id_follow_diagnostic_updater():
    status = build_diagnostics(HEALTHY, "depth_node", "", "", Time()).status[0]
    assert status.name == "depth_node: /" and status.hardware_id == "none"


def test_no_input_while_publishers_exist_warns():
    level, message = _level(left_images_per_s=0.0, right_images_per_s=0.0, pairs=0, outputs=0)
    assert level == DiagnosticStatus.WARN and "no input for 5.0 s" in message and "2 publisher" in message
    level, _ = _level(left_images_per_s=0.0, right_images_per_s=0.0, pairs=0, outputs=0, input_publishers=0,
                      idle=True)
    assert level == DiagnosticStatus.OK


def test_drop_share_and_persistent_input_warnings_warn():
    level, message = _level(dropped_newer=30)
    assert level == DiagnosticStatus.WARN and "30 of 50 pairs dropped" in message
    assert _level(dropped_newer=25)[0] == DiagnosticStatus.OK         # exactly half: not more than
    level, message = _level(outputs=0, input_warnings=4, last_problem="left/camera_info: no camera_info")
    assert level == DiagnosticStatus.WARN and message.endswith("no camera_info")
    assert _level(input_warnings=4)[0] == DiagnosticStatus.OK         # problems but depth still flows


def test_backend_failure_is_an_error():
    level, message = _level(outputs=0, backend_failures=3, last_problem="RuntimeError: out of memory")
    assert level == DiagnosticStatus.ERROR and message == "backend sgbm failed: RuntimeError: out of memory"
