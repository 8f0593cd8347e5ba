<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>ccnext_ros</name>
  <version>0.1.0</version>
  <description>CCNeXt self-supervised stereo depth estimation for ROS 2: depth, disparity and point clouds from a rectified stereo camera, plus MCAP bag tools.</description>
  <maintainer email="maintainers@ccnext-ros.invalid">ccnext_ros maintainers</maintainer>
  <license>MIT</license>

  <depend>diagnostic_msgs</depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>stereo_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <!-- Every key in this file resolves on Ubuntu 24.04 / Jazzy (test/project/rosdep_keys.yaml). torch and rosbags are
       not declared: rosdep's python3-torch is Ubuntu's own build, not the pinned CPU torch, and
       python3-rosbags-pip is a pip key that rosdep runs with the system pip, which PEP 668 refuses on
       Ubuntu 24.04. docs/INSTALLING.md installs both in one pip step (scripts/setup.sh does in the .venv). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>launch</test_depend>
  <test_depend>launch_ros</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
