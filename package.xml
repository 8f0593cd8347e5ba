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
  <exec_depend>python3-torch</exec_depend>
  <!-- rosbags (bag tools) has no rosdep key: `pip install rosbags` (scripts/setup.sh does). -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>launch</test_depend>
  <test_depend>launch_ros</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
