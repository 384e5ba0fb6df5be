"""Thin ROS 2 nodes over the core: parameters, QoS, message conversion and TF only."""
