"""depth_node parameters: one table, validation, params files, declaration on a node, CLI errors."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ccnext_ros.params import (
    PARAMETERS,
    SPECS,
    ParameterError,
    build_config,
    declare_parameters,
    default_values,
    load_params_file,
)

CONFIG = Path(__file__).resolve().parents[2] / "config"


def test_defaults_pick_sgbm_and_say_so():
    config = build_config({})
    assert config.backend.name == "sgbm" and config.backend_auto_selected
    assert (config.backend.input_width, config.backend.input_height) == (640, 192)
    assert not config.approximate_sync and config.sync_slop == 0.02 and config.queue_size == 5
    assert config.image_qos_reliability == "auto" and config.depth_encoding == "32FC1"
    assert config.backend.sgbm.disparity_range == SPECS["disparity_range"].default


def test_weights_select_ccnext(tmp_path):
    weights = tmp_path / "model.pt"
    weights.write_bytes(b"")
    config = build_config({"weights": str(weights), "precision": "bf16", "device": "cpu"})
    assert config.backend.name == "ccnext" and not config.backend_auto_selected
    assert config.backend.weights == str(weights) and config.backend.precision == "bf16"
    assert build_config({"weights": str(weights), "backend": "sgbm"}).backend.name == "sgbm"


@pytest.mark.parametrize("values, message", [
    ({"backend": "magic"}, "'backend' must be one of auto, ccnext, sgbm"),
    ({"backend": "ccnext"}, "needs the 'weights' parameter"),
    ({"weights": "/nonexistent/ccnext.pt"}, "does not exist"),
    ({"input_width": 100}, "'input_width' = 100 must be a positive multiple of 32"),
    ({"input_height": 0}, "'input_height' = 0 is outside"),
    ({"input_height": -64}, "outside"),
    ({"image_qos_reliability": "sometimes"}, "must be one of auto, best_effort, reliable"),
    ({"image_transport": "theora"}, "must be one of raw, compressed"),
    ({"sync_slop": 1}, r"must be float, got int 1 \(write 1.0\)"),
    ({"approximate_sync": "yes"}, "must be bool"),
    ({"min_depth": 5.0, "max_depth": 2.0}, "min_depth"),
    ({"sync_slop": float("nan")}, "finite"),
    ({"correlation_window_size": 4}, "odd"),
    ({"disparity_range": 40}, "multiple of 16"),
    ({"depth_encoding": "8UC1"}, "32FC1, 16UC1"),
    ({"precision": "fp16", "device": "cpu", "backend": "ccnext", "weights": __file__},
     "fp16 needs device cuda"),
    ({"sync_sloop": 0.1}, r"unknown parameter: 'sync_sloop' \(did you mean 'sync_slop'\?\)"),
    ({"rectify": "yes"}, "'rectify' must be bool"),
    ({"max_image_pixels": 0}, "'max_image_pixels' = 0 is outside"),
    ({"input_width": 32}, "'input_width' = 32 is outside"),
])
def test_validation_errors_are_one_clear_line(values, message):
    with pytest.raises(ParameterError, match=message) as info:
        build_config(values)
    assert "\n" not in str(info.value)


def test_every_spec_default_is_valid_and_described():
    for spec in PARAMETERS:
        assert spec.description and spec.type in (bool, int, float, str)
        if spec.choices:
            assert spec.default in spec.choices
    assert build_config(default_values()).values == default_values()


def test_default_params_file_lists_every_default():
    document = yaml.safe_load((CONFIG / "depth_node.yaml").read_text())
    assert document["/**/depth_node"]["ros__parameters"] == default_values()
    assert load_params_file(CONFIG / "depth_node.yaml") == build_config({})


def test_kitti_params_file():
    config = load_params_file(CONFIG / "kitti.yaml")
    assert config.approximate_sync and 0.005 < config.sync_slop < 0.05  # < half the 10 Hz frame period
    assert config.backend.input_width % 32 == 0 and config.backend.input_height % 32 == 0
    assert config.max_depth == 80.0


def test_wildcard_and_node_sections(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(
        "/**:\n  ros__parameters:\n    use_sim_time: true\n    queue_size: 9\n    point_stride: 3\n"
        "/robot/depth_node:\n  ros__parameters:\n    point_stride: 4\n"
        "other_node:\n  ros__parameters:\n    point_stride: 7\n")
    config = load_params_file(path)
    assert (config.queue_size, config.point_stride) == (9, 4)
    assert load_params_file(path, node_name="other_node").point_stride == 7


@pytest.mark.parametrize("text, message", [
    ("depth_node:\n  ros__parameters:\n    backend: magic\n", "params.yaml: parameter 'backend'"),
    ("some_node:\n  ros__parameters:\n    queue_size: 3\n", "no 'depth_node:' or '/\\*\\*:' section"),
    ("depth_node: [unclosed\n", "not valid YAML"),
])
def test_params_file_errors(tmp_path, text, message):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ParameterError, match=message):
        load_params_file(path)


def test_missing_params_file():
    with pytest.raises(ParameterError, match="cannot read params file"):
        load_params_file("/nonexistent/params.yaml")


@pytest.mark.ros
def test_declared_on_a_node_with_descriptions_and_ranges(ros_context):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    node = Node("depth_node", context=ros_context,
                parameter_overrides=[Parameter("approximate_sync", value=True),
                                     Parameter("sync_slop", value=0.05)])
    try:
        config = declare_parameters(node)
        assert config.approximate_sync and config.sync_slop == 0.05
        descriptor = node.describe_parameter("sync_slop")
        assert "seconds" in descriptor.description and descriptor.read_only
        assert descriptor.floating_point_range[0].to_value == SPECS["sync_slop"].max
        assert node.describe_parameter("input_width").integer_range[0].step == 32
        assert "best_effort" in node.describe_parameter("image_qos_reliability").additional_constraints
    finally:
        node.destroy_node()


@pytest.mark.ros
@pytest.mark.parametrize("override, message", [
    ("sync_slop:=1", r"parameter 'sync_slop' must be float \(write a decimal point"),  # int for a double
    ("queue_size:=0", "parameter 'queue_size'"),         # outside the declared range
])
def test_rclpy_rejections_become_parameter_errors(ros_context, override, message):
    from rclpy.node import Node

    name, value = override.split(":=")
    from rclpy.parameter import Parameter

    node = Node("depth_node", context=ros_context, parameter_overrides=[Parameter(name, value=int(value))])
    try:
        with pytest.raises(ParameterError, match=message):
            declare_parameters(node)
    finally:
        node.destroy_node()


@pytest.mark.ros
@pytest.mark.timeout(60)
@pytest.mark.parametrize("ros_args, message", [
    (["-p", "backend:=magic"], "error: parameter 'backend' must be one of auto, ccnext, sgbm"),
    (["-p", "input_width:=100"], "error: parameter 'input_width'"),
    (["-p", "backend:=ccnext", "-p", "weights:=/nonexistent.pt"], "error: parameter 'weights'"),
    (["--params-file", "/nonexistent/params.yaml"],
     "error: cannot read params file /nonexistent/params.yaml: does not exist"),
])
def test_node_exits_with_one_error_line(ros_args, message):
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args", *ros_args],
                            capture_output=True, text=True, timeout=50, cwd=CONFIG.parent)
    assert result.returncode == 1, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert "Traceback" not in result.stderr
    assert any(line.startswith(message) for line in lines), result.stderr


@pytest.mark.ros
@pytest.mark.parametrize("namespace", ["/", "/kitti"])
def test_kitti_params_file_applies_in_any_namespace(ros_context, namespace):
    import rclpy

    context = rclpy.context.Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(CONFIG / "kitti.yaml")])
    node = rclpy.create_node("depth_node", namespace=namespace, context=context)
    try:
        config = declare_parameters(node)
        assert config.approximate_sync and config.sync_slop == 0.03
        assert (config.backend.input_width, config.backend.input_height) == (1280, 384)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_network_size_below_64_is_rejected():
    with pytest.raises(ParameterError, match="'input_height' = 32 is outside"):
        build_config({"input_height": 32})


def test_unknown_names_are_listed_with_the_closest_valid_name():
    with pytest.raises(ParameterError) as info:
        build_config({"dispartiy_range": 64, "zzz": 1, "sync_slop": 0.01})
    assert str(info.value) == ("unknown parameters: 'dispartiy_range' (did you mean 'disparity_range'?), "
                               "'zzz'")


def test_ros_own_names_are_accepted():
    values = {"use_sim_time": True, "qos_overrides./left/image_rect.subscription.reliability": "reliable",
              "qos_overrides": {"/left/image_rect": {"subscription": {"depth": 3}}}}
    assert build_config(values).backend.name == "sgbm"


def test_params_file_with_qos_overrides_and_an_unknown_name(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("depth_node:\n  ros__parameters:\n    qos_overrides:\n      /left/image_rect:\n"
                    "        subscription:\n          reliability: reliable\n    rectify: true\n")
    assert load_params_file(path).rectify
    path.write_text("depth_node:\n  ros__parameters:\n    max_image_pixel: 100\n")
    with pytest.raises(ParameterError, match=r"params.yaml: unknown parameter: 'max_image_pixel' "
                                             r"\(did you mean 'max_image_pixels'\?\)"):
        load_params_file(path)


@pytest.mark.ros
def test_unknown_overrides_are_refused_when_declaring(ros_context):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    node = Node("depth_node", context=ros_context,
                parameter_overrides=[Parameter("queue_sise", value=3), Parameter("use_sim_time", value=False),
                                     Parameter("qos_overrides./x.subscription.depth", value=2)])
    try:
        with pytest.raises(ParameterError, match=r"'queue_sise' \(did you mean 'queue_size'\?\)$"):
            declare_parameters(node)
    finally:
        node.destroy_node()


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_node_refuses_unknown_names_from_a_params_file_and_p(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("/**/depth_node:\n  ros__parameters:\n    aproximate_sync: true\n"
                      "    qos_overrides:\n      /left/image_rect:\n        subscription:\n"
                      "          depth: 3\n")
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args", "--params-file",
                             str(params), "-p", "min_dept:=1.0"],
                            capture_output=True, text=True, timeout=50, cwd=CONFIG.parent)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert lines == ["error: unknown parameters: 'aproximate_sync' (did you mean 'approximate_sync'?), "
                     "'min_dept' (did you mean 'min_depth'?)"], result.stderr


@pytest.mark.parametrize("period", [0.001, 0.05])
def test_a_status_period_that_floods_the_log_is_refused_at_start(period):
    with pytest.raises(ParameterError, match="status_period_s.*>= 0.1"):
        build_config({"status_period_s": period})
    assert build_config({"status_period_s": 0.0}).status_period_s == 0.0    # off
    assert build_config({"status_period_s": 0.1}).status_period_s == 0.1
