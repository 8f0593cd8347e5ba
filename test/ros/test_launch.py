"""launch/depth.launch.py and launch/kitti_bag.launch.py.

Where launch_ros is importable, the launch files run through a real LaunchService. launch and
launch_ros are not installable here, so a second set of tests executes the launch files with small
stand-ins for the launch classes they use (injected through sys.modules), evaluates the resulting
description the way launch does (argument defaults, overrides, OpaqueFunction, included files) and
checks the node they would start: package, executable, parameter files, namespace and remaps. The
command line that launch_ros would build from it is then run, and the node checked on the graph.
"""

import importlib.util
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LAUNCH_DIR = REPO / "launch"


# ---------------------------------------------------------------------------------------------
# stand-ins for the parts of launch / launch_ros the launch files use

class _Context:
    def __init__(self, arguments):
        self.launch_configurations = dict(arguments)


class _LaunchConfiguration:
    def __init__(self, name):
        self.name = name

    def perform(self, context):
        return context.launch_configurations[self.name]


def _perform(value, context):
    return value.perform(context) if hasattr(value, "perform") else value


class _Entity:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _LaunchDescription(_Entity):
    pass


class _DeclareLaunchArgument(_Entity):
    pass


class _OpaqueFunction(_Entity):
    pass


class _IncludeLaunchDescription(_Entity):
    pass


class _PythonLaunchDescriptionSource(_Entity):
    pass


class _Node(_Entity):
    pass


def _stand_in_modules():
    modules = {name: types.ModuleType(name) for name in (
        "launch", "launch.actions", "launch.substitutions", "launch.launch_description_sources",
        "launch_ros", "launch_ros.actions")}
    modules["launch"].LaunchDescription = _LaunchDescription
    modules["launch.actions"].DeclareLaunchArgument = _DeclareLaunchArgument
    modules["launch.actions"].OpaqueFunction = _OpaqueFunction
    modules["launch.actions"].IncludeLaunchDescription = _IncludeLaunchDescription
    modules["launch.substitutions"].LaunchConfiguration = _LaunchConfiguration
    sources = modules["launch.launch_description_sources"]
    sources.PythonLaunchDescriptionSource = _PythonLaunchDescriptionSource
    modules["launch_ros.actions"].Node = _Node
    return modules


def _load(path, monkeypatch):
    for name, module in _stand_in_modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location(f"launch_file_{path.stem.replace('.', '_')}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _evaluate(path, arguments, monkeypatch):
    """The Node entities a launch file produces with `arguments` (name -> str) given by the user."""
    description = _load(Path(path), monkeypatch).generate_launch_description()
    assert isinstance(description, _LaunchDescription)
    context = _Context(arguments)
    nodes = []

    def visit(entities):
        for entity in entities:
            if isinstance(entity, _DeclareLaunchArgument):
                name = entity.args[0]
                context.launch_configurations.setdefault(name, entity.kwargs["default_value"])
            elif isinstance(entity, _OpaqueFunction):
                visit(entity.kwargs["function"](context))
            elif isinstance(entity, _IncludeLaunchDescription):
                source = entity.args[0]
                assert isinstance(source, _PythonLaunchDescriptionSource)
                given = {_perform(k, context): _perform(v, context)
                         for k, v in entity.kwargs["launch_arguments"]}
                nodes.extend(_evaluate(source.args[0], given, monkeypatch))
            elif isinstance(entity, _Node):
                nodes.append(entity.kwargs)
            else:
                raise AssertionError(f"unexpected launch entity {entity!r}")

    visit(description.args[0])
    return nodes


def _command(node):
    """What launch_ros runs for a Node: <prefix>/lib/<package>/<executable> --ros-args ..."""
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix(node["package"])) / "lib" / node["package"] / node["executable"]
    command = [str(exe), "--ros-args", "-r", f"__node:={node['name']}"]
    if node.get("namespace"):
        command += ["-r", f"__ns:={node['namespace']}"]
    for parameter in node["parameters"]:
        if isinstance(parameter, dict):
            command += [arg for name, value in parameter.items() for arg in ("-p", f"{name}:={value}")]
        else:
            command += ["--params-file", parameter]
    command += [arg for src, dst in node["remappings"] for arg in ("-r", f"{src}:={dst}")]
    return command


# ---------------------------------------------------------------------------------------------

def test_depth_launch_defaults_run_depth_node_with_the_default_params_file(monkeypatch):
    [node] = _evaluate(LAUNCH_DIR / "depth.launch.py", {}, monkeypatch)
    assert node["package"] == "ccnext_ros" and node["executable"] == "depth_node"
    assert node["name"] == "depth_node" and node["namespace"] is None
    assert [Path(p).resolve() for p in node["parameters"]] == [REPO / "config" / "depth_node.yaml"]
    assert node["remappings"] == []           # identity names are not remapped


def test_depth_launch_arguments_become_namespace_remaps_and_weights(monkeypatch, tmp_path):
    weights = tmp_path / "model.pt"
    arguments = {"namespace": "/front", "weights": str(weights), "params_file": str(tmp_path / "p.yaml"),
                 "left_image": "/cam/left/image_raw", "right_image": "/cam/right/image_raw"}
    [node] = _evaluate(LAUNCH_DIR / "depth.launch.py", arguments, monkeypatch)
    assert node["namespace"] == "/front"
    assert node["parameters"] == [str(tmp_path / "p.yaml"), {"weights": str(weights)}]
    # camera_info stays unremapped: the node derives it from the image topic.
    assert node["remappings"] == [("left/image_rect", "/cam/left/image_raw"),
                                  ("right/image_rect", "/cam/right/image_raw")]


def test_depth_launch_can_start_the_lifecycle_node(monkeypatch):
    [node] = _evaluate(LAUNCH_DIR / "depth.launch.py", {"lifecycle": "true"}, monkeypatch)
    assert node["executable"] == "depth_lifecycle_node" and node["name"] == "depth_node"
    with pytest.raises(ValueError, match="lifecycle must be true or false"):
        _evaluate(LAUNCH_DIR / "depth.launch.py", {"lifecycle": "maybe"}, monkeypatch)


def test_multi_rig_launch_runs_one_node_with_the_three_rig_params_file(monkeypatch):
    from ccnext_ros.params import load_rig_configs

    [node] = _evaluate(LAUNCH_DIR / "multi_rig.launch.py", {"weights": "/w.pt"}, monkeypatch)
    assert node["executable"] == "depth_node" and node["name"] == "depth_node"
    params_file, weights = node["parameters"]
    assert Path(params_file).resolve() == REPO / "config" / "multi_rig.yaml"
    assert weights == {"weights": "/w.pt"}
    _, rigs = load_rig_configs(params_file)
    assert list(rigs) == ["front", "rear", "left"]
    [managed] = _evaluate(LAUNCH_DIR / "multi_rig.launch.py", {"lifecycle": "true"}, monkeypatch)
    assert managed["executable"] == "depth_lifecycle_node"


def test_kitti_launch_uses_kitti_yaml_and_the_kitti2mcap_topics(monkeypatch):
    from ccnext_ros.params import load_params_file

    [node] = _evaluate(LAUNCH_DIR / "kitti_bag.launch.py", {}, monkeypatch)
    assert node["executable"] == "depth_node"
    [params] = node["parameters"]
    assert Path(params).resolve() == REPO / "config" / "kitti.yaml"
    assert load_params_file(params).approximate_sync       # the file the node gets is valid
    assert dict(node["remappings"]) == {
        "left/image_rect": "/kitti/camera_color_left/image_raw",
        "right/image_rect": "/kitti/camera_color_right/image_raw",
        "left/camera_info": "/kitti/camera_color_left/camera_info",
        "right/camera_info": "/kitti/camera_color_right/camera_info"}
    [with_weights] = _evaluate(LAUNCH_DIR / "kitti_bag.launch.py", {"weights": "/w.pt"}, monkeypatch)
    assert with_weights["parameters"][1] == {"weights": "/w.pt"}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(90)
def test_the_command_kitti_launch_builds_starts_the_node_on_the_kitti_topics(monkeypatch, ros_context):
    [node] = _evaluate(LAUNCH_DIR / "kitti_bag.launch.py", {"namespace": "/launched"}, monkeypatch)
    import rclpy

    process = subprocess.Popen(_command(node), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               cwd=REPO)
    probe = rclpy.create_node("launch_probe", context=ros_context)
    try:
        deadline = time.monotonic() + 45
        topic = "/kitti/camera_color_left/image_raw"

        def up():
            return (probe.count_subscribers(topic) == 1 and probe.count_publishers("/launched/depth") == 1
                    and ("depth_node", "/launched") in probe.get_node_names_and_namespaces())

        while time.monotonic() < deadline and process.poll() is None and not up():
            time.sleep(0.2)
        assert up(), (probe.get_node_names_and_namespaces(), process.poll())
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=20)
        assert process.returncode == 0 and "Traceback" not in stderr, stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        probe.destroy_node()


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ros2_launch_runs_depth_launch_py(ros_context):
    """The real thing: launch's LaunchService runs depth.launch.py (only where launch_ros exists)."""
    pytest.importorskip("launch_ros")
    import launch
    import rclpy
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    service = launch.LaunchService(argv=[])
    service.include_launch_description(launch.actions.IncludeLaunchDescription(
        PythonLaunchDescriptionSource(str(LAUNCH_DIR / "depth.launch.py")),
        launch_arguments={"namespace": "/ros2_launch_test"}.items()))
    import threading

    runner = threading.Thread(target=service.run, daemon=True)
    runner.start()
    probe = rclpy.create_node("ros2_launch_probe", context=ros_context)
    try:
        deadline = time.monotonic() + 60
        topic = "/ros2_launch_test/left/image_rect"
        while time.monotonic() < deadline and not probe.count_subscribers(topic):
            time.sleep(0.2)
        assert probe.count_subscribers(topic) == 1
    finally:
        service.shutdown()
        runner.join(30)
        probe.destroy_node()
    assert not runner.is_alive()

