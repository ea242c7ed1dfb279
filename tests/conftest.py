"""Test-wide settings: ROS stays on loopback in its own domain, logs go to a temporary folder."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# Before anything can import rclpy: localhost-only discovery and a domain of this test run's own.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(60 + os.getpid() % 40))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="abf-ros-logs-"))
os.environ.setdefault("ABF_ROS_CACHE", os.path.join(tempfile.gettempdir(), "abf-ros-test-cache"))


@pytest.fixture(scope="session")
def toy_world():
    """The built-in Y-shaped world with analytic flow."""
    from abf_ros.geometry.toy import bifurcation

    return bifurcation()


@pytest.fixture(scope="session")
def toy_recording(toy_world, tmp_path_factory) -> Path:
    """One real closed-loop episode in the toy world (greedy policy), recorded; shared by replay and figures."""
    from abf_app.launch import ALL_PARAMS, run_in_process
    from abf_ros.params import resolve

    path = tmp_path_factory.mktemp("toy-recording") / "run.mcap"
    values = resolve(ALL_PARAMS, {"geometry": "toy-bifurcation", "policy": "greedy"})
    assert run_in_process(values, path, flow=toy_world)["error"] is None
    return path
