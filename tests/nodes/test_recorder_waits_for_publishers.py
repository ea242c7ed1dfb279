"""A recorder that others wait for subscribes to the pose last: only once it hears every other node."""

from __future__ import annotations

import pytest
import rclpy

from abf_ros.ros.qos import profile
from abf_ros.ros.recorder_node import RecorderNode, message_class
from abf_ros.ros.runtime import parameter_overrides
from msgs_schema import contract


def _recorder(ros, path, wait_s: float) -> RecorderNode:
    return ros.add(RecorderNode(parameter_overrides({"output": str(path), "await_publishers_s": wait_s}),
                                context=ros.context))


def test_pose_is_subscribed_once_every_other_topic_has_a_publisher(ros, tmp_path):
    _recorder(ros, tmp_path / "r.mcap", 30.0)
    others = ros.add(rclpy.create_node("others", context=ros.context))
    ros.spin_until(lambda: False, timeout_s=0.5)
    assert others.count_subscribers(contract.POSE.name) == 0  # nobody publishes yet: the pose is held back
    for topic in contract.TOPICS:
        if topic.name != contract.POSE.name:
            others.create_publisher(message_class(topic.type), topic.name, profile(topic.qos))
    assert ros.spin_until(lambda: others.count_subscribers(contract.POSE.name) == 1)


def test_pose_is_subscribed_after_the_wait_even_if_a_node_is_missing(ros, tmp_path):
    _recorder(ros, tmp_path / "r.mcap", 0.5)
    probe = ros.add(rclpy.create_node("probe", context=ros.context))
    assert ros.spin_until(lambda: probe.count_subscribers(contract.POSE.name) == 1)


def test_a_recorder_stopped_while_it_is_made_leaves_no_file(ros, tmp_path, monkeypatch):
    """Ctrl-C in the first second of a run can land while the recorder subscribes (a fresh clone's CI run hit
    it): the run never started, so no half-written recording may stay behind."""
    def interrupted(self, topic):
        raise KeyboardInterrupt

    monkeypatch.setattr(RecorderNode, "_subscribe", interrupted)
    path = tmp_path / "early.mcap"
    with pytest.raises(KeyboardInterrupt):
        _recorder(ros, path, 0.0)
    assert not path.exists()
