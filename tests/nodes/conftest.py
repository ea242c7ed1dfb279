"""Fixtures of the in-process node tests."""

import pytest

from tests.ros_helpers import RosHarness


@pytest.fixture
def ros():
    """A private ROS context and executor (localhost-only, its own domain), closed after the test."""
    h = RosHarness()
    yield h
    h.close()
