"""`ros2 launch ccnext_ros depth.launch.py`: one depth_node with a params file, namespace and remaps.

Launch arguments (`name:=value`):
    params_file   ROS 2 params file (default: config/depth_node.yaml of this package)
    namespace     node namespace, e.g. /stereo (outputs then /stereo/depth, /stereo/points2, ...)
    weights       CCNeXt weights; empty keeps what the params file says (backend auto: sgbm without)
    left_image, right_image            what left/image_rect and right/image_rect read
    left_camera_info, right_camera_info  what left/camera_info and right/camera_info read; empty:
                  no remap, so the node derives them from the image topics (image_pipeline rule)
    node_name     default depth_node
    lifecycle     true: run depth_lifecycle_node (a managed node, unconfigured until a lifecycle
                  manager or `ros2 lifecycle set` configures and activates it)

Only arguments that differ from the node's own names become remaps or parameters, so an empty
`weights` never overrides the params file.
"""

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

PACKAGE = "ccnext_ros"
EXECUTABLES = {"false": "depth_node", "true": "depth_lifecycle_node"}
# launch/ and config/ sit side by side both in the source tree and in share/ccnext_ros.
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"

# launch argument -> the node's own topic name it remaps
REMAPPED_TOPICS = {
    "left_image": "left/image_rect",
    "right_image": "right/image_rect",
    "left_camera_info": "left/camera_info",
    "right_camera_info": "right/camera_info",
}
ARGUMENTS = {
    "params_file": (str(CONFIG_DIR / "depth_node.yaml"), "ROS 2 params file of the depth node"),
    "namespace": ("", "namespace of the node and its topics, e.g. /stereo"),
    "node_name": ("depth_node", "name of the node"),
    "lifecycle": ("false", "true: the managed depth_lifecycle_node instead of depth_node"),
    "weights": ("", "CCNeXt weights (checkpoint file or release directory); empty: as the params file"),
    "left_image": ("left/image_rect", "left rectified image topic"),
    "right_image": ("right/image_rect", "right rectified image topic"),
    "left_camera_info": ("", "left camera_info topic; empty: beside the left image topic"),
    "right_camera_info": ("", "right camera_info topic; empty: beside the right image topic"),
}


def remappings(values: dict[str, str]) -> list[tuple[str, str]]:
    """(node topic, launch value) for every topic argument that names another topic."""
    return [(own, values[arg]) for arg, own in REMAPPED_TOPICS.items() if values[arg] not in ("", own)]


def _depth_node(context: object, *args: object, **kwargs: object) -> list:
    values = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    lifecycle = values["lifecycle"].strip().lower()
    if lifecycle not in EXECUTABLES:
        raise ValueError(f"launch argument lifecycle must be true or false, got {values['lifecycle']!r}")
    parameters = [values["params_file"]]
    if values["weights"]:
        parameters.append({"weights": values["weights"]})
    return [Node(package=PACKAGE, executable=EXECUTABLES[lifecycle], name=values["node_name"],
                 namespace=values["namespace"] or None, parameters=parameters, remappings=remappings(values),
                 output="screen")]


def generate_launch_description() -> LaunchDescription:
    declared = [DeclareLaunchArgument(name, default_value=default, description=text)
                for name, (default, text) in ARGUMENTS.items()]
    return LaunchDescription([*declared, OpaqueFunction(function=_depth_node)])
