"""ROS 2 (rclpy) front end of CCNeXt: the depth_node and the bag tools."""
