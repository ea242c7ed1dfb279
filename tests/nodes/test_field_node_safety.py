"""The field node as a coil driver: watchdog on the simulation clock, emergency stop, coil state recorded."""

from __future__ import annotations

import numpy as np
import rclpy
from abf_interfaces.msg import CoilState
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from geometry_msgs.msg import Vector3Stamped
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from abf_ros.ros import convert
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import parameter_overrides
from field_node.node import FieldNode
from msgs_schema import contract
from tests.ros_helpers import RosHarness


def _setup(ros, **params):
    node = ros.add(FieldNode(parameter_overrides(params), context=ros.context))
    probe = ros.add(rclpy.create_node("probe", context=ros.context))
    clock = probe.create_publisher(Clock, contract.CLOCK.name, profile(contract.CLOCK.qos))
    direction = probe.create_publisher(Vector3Stamped, contract.DIRECTION.name, profile(contract.DIRECTION.qos))
    commands, coils = [], []
    probe.create_subscription(RotatingFieldMsg, contract.COMMAND.name, commands.append, profile(contract.COMMAND.qos))
    probe.create_subscription(CoilState, contract.COILS.name, coils.append, profile(contract.COILS.qos))
    assert ros.spin_until(lambda: direction.get_subscription_count() > 0 and node.count_subscribers(
        contract.COMMAND.name) > 0 and clock.get_subscription_count() > 0)
    return node, probe, clock, direction, commands, coils


def test_watchdog_ramps_the_field_down_when_directions_stop():
    ros = RosHarness()
    try:
        node, probe, clock, direction, commands, coils = _setup(ros, watchdog_timeout_s=0.01, ramp_time_s=0.01)
        clock.publish(convert.clock_msg(0))
        direction.publish(convert.direction_msg(np.array([0, 1.0, 0]), 0))
        assert ros.spin_until(lambda: len(commands) >= 1)
        assert commands[0].enabled and commands[0].magnitude > 0
        for k in range(1, 80):  # 40 ms of simulated time and no direction: timeout 10 ms, ramp 10 ms
            clock.publish(convert.clock_msg(k * 500_000))
            ros.spin_until(lambda: False, 0.005)
        assert ros.spin_until(lambda: not commands[-1].enabled, 5.0)
        assert coils[-1].state == "IDLE" and np.allclose(coils[-1].currents, 0.0)
        mags = [c.magnitude for c in commands[1:]]
        assert any(0 < m < commands[0].magnitude for m in mags)  # it ramped rather than cut
    finally:
        ros.close()


def test_estop_zeroes_the_currents_and_latches():
    ros = RosHarness()
    try:
        node, probe, clock, direction, commands, coils = _setup(ros)
        client = probe.create_client(Trigger, "/field_node/estop")
        assert client.wait_for_service(timeout_sec=5.0)
        for k in range(3):  # currents slew up from zero over the first samples
            clock.publish(convert.clock_msg(k * 100_000))  # the time rule: no direction ahead of the clock
            ros.spin_until(lambda: False, 0.005)  # well within the wall-clock watchdog's 20 ms
            direction.publish(convert.direction_msg(np.array([1.0, 0, 0]), k * 100_000))
            ros.spin_until(lambda: False, 0.005)
        assert ros.spin_until(lambda: len(coils) >= 3)
        assert np.abs(coils[-1].currents).max() > 0
        future = client.call_async(Trigger.Request())
        assert ros.spin_until(future.done, 5.0) and future.result().success
        assert ros.spin_until(lambda: coils[-1].state == "ESTOP")
        assert np.allclose(coils[-1].currents, 0.0)
        clock.publish(convert.clock_msg(300_000))
        ros.spin_until(lambda: False, 0.05)
        direction.publish(convert.direction_msg(np.array([0, 0, 1.0]), 300_000))
        assert ros.spin_until(lambda: convert.time_ns(commands[-1].header.stamp) == 300_000 and commands[-1].answer)
        assert not commands[-1].enabled  # latched: a new direction gets an answer, but the field stays off
    finally:
        ros.close()
