"""MCAP recording of the loop, readable by ROS tools, Rerun and Foxglove. No rclpy: bytes in, file out."""

from abf_ros.recording.mcap_ros2 import McapRecorder, RecordStream, iter_recovered, ros2msg_schema

__all__ = ["McapRecorder", "RecordStream", "iter_recovered", "ros2msg_schema"]
