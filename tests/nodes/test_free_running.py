"""Free-running mode: the simulator advances on its own timer, like hardware, whether or not anyone answers."""

from __future__ import annotations

import rclpy
from geometry_msgs.msg import PoseStamped

from abf_ros.geometry.toy import bifurcation
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import parameter_overrides
from msgs_schema import contract
from sim_node.node import SimNode
from tests.ros_helpers import RosHarness


def test_free_mode_advances_without_answers_at_the_real_time_factor():
    ros = RosHarness()
    try:
        sim = ros.add(SimNode(parameter_overrides({"geometry": "toy-bifurcation", "mode": "free",
                                                   "real_time_factor": 0.002, "min_subscribers": 1}),
                              flow=bifurcation(), context=ros.context))
        probe = ros.add(rclpy.create_node("probe", context=ros.context))
        poses = []
        probe.create_subscription(PoseStamped, contract.POSE.name, poses.append, profile(contract.POSE.qos))
        assert ros.spin_until(lambda: len(poses) >= 20, 20.0)  # 0.1 ms of sim time every 50 ms of wall time
        stamps = [p.header.stamp.nanosec for p in poses]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert sim.loop.k >= 19
        xs = [p.pose.position.x for p in poses]
        assert xs[-1] > xs[0]  # the flow carries the ABF even with the field off
    finally:
        ros.close()
