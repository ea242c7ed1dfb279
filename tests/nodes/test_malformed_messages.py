"""Nodes reject malformed messages with a log line, publish nothing for them, and keep working."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from rosgraph_msgs.msg import Clock

from abf_ros.geometry.toy import bifurcation
from abf_ros.ros import convert
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import parameter_overrides
from field_node.node import FieldNode
from msgs_schema import contract
from policy_node.node import PolicyNode


def _probe(ros, pub_topic, pub_type, sub_topic, sub_type):
    probe = ros.add(rclpy.create_node("probe", context=ros.context))
    pub = probe.create_publisher(pub_type, pub_topic.name, profile(pub_topic.qos))
    got = []
    probe.create_subscription(sub_type, sub_topic.name, got.append, profile(sub_topic.qos))
    return probe, pub, got


def _direction(v, stamp, frame=contract.WORLD_FRAME):
    return convert.direction_msg(np.asarray(v, dtype=float), stamp, frame)


def test_field_node_rejects_bad_directions_and_survives(ros, capfd):
    node = ros.add(FieldNode(parameter_overrides({}), context=ros.context))
    probe, pub, got = _probe(ros, contract.DIRECTION, Vector3Stamped, contract.COMMAND, RotatingFieldMsg)
    clock = probe.create_publisher(Clock, contract.CLOCK.name, profile(contract.CLOCK.qos))
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0 and node.count_subscribers(
        contract.COMMAND.name) > 0)
    pub.publish(_direction([0, 1, 0], 500))  # before the field node's first /clock: not judged, refused
    ros.spin_until(lambda: node.guard.rejections.total == 1, 5.0)
    clock.publish(Clock(clock=Time(nanosec=6000)))  # on simulation time: every stamp below is at most its clock
    assert ros.spin_until(lambda: node.clock.now_ns() == 6000, 5.0)
    bad = [_direction([math.nan, 0, 1], 1000), _direction([0, 0, 0], 2000), _direction([0, 1, 0], 3000, "map"),
           _direction([1, math.inf, 0], 4000)]
    good = _direction([0, 0, 2.0], 5000)
    backwards = _direction([0, 1, 0], 4500)
    for m in [*bad, good, backwards]:
        pub.publish(m)
    answers = lambda: [m for m in got if m.answer]  # noqa: E731 (the watchdog's own updates are no answers)
    assert ros.spin_until(lambda: len(answers()) >= 1, 5.0)
    ros.spin_until(lambda: False, 0.3)
    assert [convert.time_ns(m.header.stamp) for m in answers()] == [5000]
    assert (got[0].axis.x, got[0].axis.y, got[0].axis.z) == pytest.approx((0, 0, 1))
    err = capfd.readouterr().err
    assert err.count("rejected /abf/direction") == 5  # two non-finite ones: one line within a second
    for reason in ("(no clock yet)", "(non-finite)", "(zero direction)", "(wrong frame)", "(out of order)"):
        assert reason in err
    assert node.guard.rejections.total == 6
    pub.publish(_direction([1, 0, 0], 6000))  # still alive
    assert ros.spin_until(lambda: len(answers()) == 2, 5.0)


def test_policy_node_rejects_bad_poses_and_survives(ros, capfd):
    flow = bifurcation()
    node = ros.add(PolicyNode(parameter_overrides({"policy": "greedy", "geometry": "toy-bifurcation"}), flow=flow,
                              context=ros.context))
    probe, pub, got = _probe(ros, contract.POSE, PoseStamped, contract.DIRECTION, Vector3Stamped)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0 and node.count_subscribers(
        contract.DIRECTION.name) > 0)
    x = flow.inlet * 1e-6
    q = np.array([0, 0, 0, 1.0])
    bad_q = convert.pose_msg(x, [0, 0, 0, 2.0], 1000)
    msgs = [convert.pose_msg([math.nan, 0, 0], q, 1000), convert.pose_msg(x, q, 2000, "odom"), bad_q,
            convert.pose_msg(x, q, 3000), convert.pose_msg(x, q, 2500)]
    for m in msgs:
        pub.publish(m)
    assert ros.spin_until(lambda: len(got) >= 2, 5.0)
    ros.spin_until(lambda: False, 0.3)
    assert [convert.time_ns(m.header.stamp) for m in got] == [3000, 2500]  # an older pose is answered too
    err = capfd.readouterr().err
    assert err.count("rejected /abf/pose") == 3


def test_sim_node_rejects_bad_commands(ros, capfd):
    from sim_node.node import SimNode

    flow = bifurcation()
    sim = ros.add(SimNode(parameter_overrides({"geometry": "toy-bifurcation", "min_subscribers": 0}), flow=flow,
                          context=ros.context))
    probe = ros.add(rclpy.create_node("probe", context=ros.context))
    pub = probe.create_publisher(RotatingFieldMsg, contract.COMMAND.name, profile(contract.COMMAND.qos))
    assert ros.spin_until(lambda: sim.started, 5.0)
    m = convert.rotating_field_msg(None, 0)
    m.enabled, m.magnitude, m.frequency = True, 3e-3, math.nan
    wrong_frame = convert.rotating_field_msg(None, 0, frame="map")
    zero_axis = convert.rotating_field_msg(None, 0, axis_if_off=np.zeros(3))
    zero_axis.enabled, zero_axis.magnitude, zero_axis.frequency = True, 3e-3, 1e3
    for msg in (m, wrong_frame, zero_axis):
        pub.publish(msg)
    ros.spin_until(lambda: False, 0.5)
    assert sim.loop.k == 0  # nothing advanced the world
    assert capfd.readouterr().err.count("rejected /field/command") == 3
    good = convert.rotating_field_msg(None, 0)
    pub.publish(good)
    assert ros.spin_until(lambda: sim.loop.k == 1, 5.0)
