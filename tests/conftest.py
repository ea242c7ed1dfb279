"""Test-wide settings: ROS stays on loopback in its own domain, logs go to a temporary folder."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

#: The golden recording of ``abf-run --geometry toy-bifurcation --policy greedy`` (seed 0), made before issue 21.
TOY_RECORDING = Path(__file__).resolve().parent / "data" / "toy_greedy_seed0.mcap"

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
def toy_recording() -> Path:
    """The golden recording of one closed-loop episode in the toy world (greedy policy, seed 0; tests/data/README.md):
    replay and figures read it instead of running the loop. Read only: a test that writes beside it copies it."""
    return TOY_RECORDING
