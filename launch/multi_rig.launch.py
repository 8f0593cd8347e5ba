"""`ros2 launch ccnext_ros multi_rig.launch.py`: one depth_node serving several stereo rigs, one backend.

The rigs and their per-rig overrides come from the params file (default config/multi_rig.yaml: rigs
front, rear, left). Launch arguments (`name:=value`):
    params_file   ROS 2 params file with `rigs` (default: config/multi_rig.yaml of this package)
    namespace     node namespace, e.g. /robot (topics then /robot/front/depth, ...)
    weights       CCNeXt weights, loaded once for every rig; empty keeps what the params file says
    node_name     default depth_node
    lifecycle     true: run depth_lifecycle_node (one backend, with backend_process child one child
                  process, for all rigs)

Each rig's topics are remappable as usual: `<rig>/left/image_rect` etc. (docs/DEPTH_NODE.md, "Several
cameras").
"""

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "ccnext_ros"
EXECUTABLES = {"false": "depth_node", "true": "depth_lifecycle_node"}
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
ARGUMENTS = {
    "params_file": (str(CONFIG_DIR / "multi_rig.yaml"), "ROS 2 params file with the rigs"),
    "namespace": ("", "namespace of the node and its topics, e.g. /robot"),
    "node_name": ("depth_node", "name of the node"),
    "lifecycle": ("false", "true: the managed depth_lifecycle_node instead of depth_node"),
    "weights": ("", "CCNeXt weights (checkpoint file or release directory); empty: as the params file"),
}


def _depth_node(context: object, *args: object, **kwargs: object) -> list:
    values = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    lifecycle = values["lifecycle"].strip().lower()
    if lifecycle not in EXECUTABLES:
        raise ValueError(f"launch argument lifecycle must be true or false, got {values['lifecycle']!r}")
    parameters = [values["params_file"]]
    if values["weights"]:
        parameters.append({"weights": values["weights"]})
    return [Node(package=PACKAGE, executable=EXECUTABLES[lifecycle], name=values["node_name"],
                 namespace=values["namespace"] or None, parameters=parameters, output="screen")]


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(name, default_value=default, description=text)
                for name, (default, text) in ARGUMENTS.items()]
    return LaunchDescription([*declared, OpaqueFunction(function=_depth_node)])
