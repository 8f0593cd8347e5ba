# The rosdep keys of package.xml, checked for Ubuntu 24.04 (noble) / ROS 2 Jazzy (issue 26), so that
# `rosdep install --from-paths src --ignore-src -y` resolves every one of them.
# Source: https://github.com/ros/rosdistro, commit 8468e88ccd523427f9131e39d2af0938f1c298b2 (2026-08-22),
# read on 2026-12-24: rosdep/python.yaml for the system keys (rosdep/base.yaml has none of them),
# jazzy/distribution.yaml for the ROS packages (rosdep resolves those to ros-jazzy-<name>).
# test/project/test_rosdep_keys.py checks that every package.xml key is listed here.

# key: what rosdep installs on Ubuntu (its `ubuntu:` entry, which covers noble)
system:
  python3-numpy: {apt: python3-numpy}
  python3-opencv: {apt: python3-opencv}
  python3-yaml: {apt: python3-yaml}
  python3-scipy: {apt: python3-scipy}
  python3-pytest: {apt: python3-pytest}

# Read too, and deliberately NOT in package.xml (the pip step of docs/INSTALLING.md installs them):
not_declared:
  # resolves ('*': [python3-torch]; null only for bionic and focal), but to Ubuntu's own torch build, not the
  # pinned CPU torch the project is tested with; the pip step pins that one from the PyTorch CPU index.
  python3-torch: {apt: python3-torch}
  # a pip key: rosdep would run the system pip (sudo pip3 install), which Ubuntu 24.04 refuses (PEP 668,
  # externally-managed-environment) unless pip is configured to break system packages.
  python3-rosbags-pip: {pip: rosbags}

# ROS package: [its repository in jazzy/distribution.yaml, release version there]
ros:
  ament_index_python: [ament_index, 1.8.4-1]
  builtin_interfaces: [rcl_interfaces, 2.0.4-1]
  diagnostic_msgs: [common_interfaces, 5.3.8-1]
  launch: [launch, 3.4.11-1]
  launch_ros: [launch_ros, 0.26.12-1]
  lifecycle_msgs: [rcl_interfaces, 2.0.4-1]
  rclpy: [rclpy, 7.1.11-1]
  rosgraph_msgs: [rcl_interfaces, 2.0.4-1]
  sensor_msgs: [common_interfaces, 5.3.8-1]
  std_msgs: [common_interfaces, 5.3.8-1]
  stereo_msgs: [common_interfaces, 5.3.8-1]
