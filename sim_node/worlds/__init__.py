"""Worlds the simulator node can run. Libraries only: nothing here imports rclpy."""
