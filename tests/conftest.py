"""Test-wide settings: ROS stays on loopback in its own domain, logs go to a temporary folder."""

from __future__ import annotations

import os
import tempfile

# Before anything can import rclpy: localhost-only discovery and a domain of this test run's own.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(60 + os.getpid() % 40))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="abf-ros-logs-"))
os.environ.setdefault("ABF_ROS_CACHE", os.path.join(tempfile.gettempdir(), "abf-ros-test-cache"))
