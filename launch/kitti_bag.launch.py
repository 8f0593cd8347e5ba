"""`ros2 launch ccnext_ros kitti_bag.launch.py`: depth_node for KITTI bags written by kitti2mcap.

depth.launch.py with config/kitti.yaml and the kitti2mcap topic layout
(/kitti/camera_color_{left,right}/{image_raw,camera_info}); outputs /depth, /points2, ...
Replay a bag beside it, e.g. `ccnext-bag play bags/synthetic_kitti_bare.mcap --wait-for-subscribers 10`.
Launch arguments: weights (empty: sgbm), namespace, and params_file to replace kitti.yaml.
"""

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration

HERE = Path(__file__).resolve().parent
KITTI_PARAMS = HERE.parent / "config" / "kitti.yaml"
# kitti2mcap's synced+rectified drive: image_raw topics that are already rectified.
KITTI_TOPICS = {
    "left_image": "/kitti/camera_color_left/image_raw",
    "right_image": "/kitti/camera_color_right/image_raw",
    "left_camera_info": "/kitti/camera_color_left/camera_info",
    "right_camera_info": "/kitti/camera_color_right/camera_info",
}


def generate_launch_description() -> LaunchDescription:
    passed = {"params_file": (str(KITTI_PARAMS), "ROS 2 params file (default: config/kitti.yaml)"),
              "weights": ("", "CCNeXt weights; empty: the sgbm backend"),
              "namespace": ("", "namespace of the node and its outputs")}
    declared = [DeclareLaunchArgument(name, default_value=default, description=text)
                for name, (default, text) in passed.items()]
    arguments = {name: LaunchConfiguration(name) for name in passed}
    include = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(str(HERE / "depth.launch.py")),
        launch_arguments={**arguments, **KITTI_TOPICS}.items())
    return LaunchDescription([*declared, include])
