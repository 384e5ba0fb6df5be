"""ROS-free core of cvdsfm_ros: nothing under this package imports rclpy."""
