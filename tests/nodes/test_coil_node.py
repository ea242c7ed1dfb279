"""The coil driver node against the emulated amplifier on a 127.0.0.1 socket: set points reach the coils,
measured currents come back on /coils/measured, and a dropped link or silent input leaves the coils at zero."""

from __future__ import annotations

import time

import numpy as np
import rclpy
from abf_interfaces.msg import CoilState
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from abf_ros.amplifier.emulator import AmplifierEndpoint, AmplifierSpec, TcpAmplifierServer
from abf_ros.ros import convert
from abf_ros.ros.qos import profile
from coil_node.driver import CoilDriverState
from coil_node.node import CoilNode
from msgs_schema import contract

NAMES = ("pair-x", "pair-y", "pair-z")


def test_coil_node_follows_set_points_and_zeroes_on_silence_and_link_loss(ros):
    endpoint = AmplifierEndpoint(AmplifierSpec())
    server = TcpAmplifierServer(endpoint, port=0)
    server.start()
    try:
        node = ros.add(CoilNode([Parameter("port", value=server.port), Parameter("start_enabled", value=True)],
                                context=ros.context))
        helper = ros.add(rclpy.create_node("helper", context=ros.context))
        pub = helper.create_publisher(CoilState, contract.COILS.name, profile(contract.COILS.qos))
        measured: list[JointState] = []
        helper.create_subscription(JointState, contract.MEASURED_CURRENTS.name, measured.append,
                                   profile(contract.MEASURED_CURRENTS.qos))
        target = np.array([1.2, -0.7, 0.4])

        def feed(until_s: float, done=lambda: False) -> None:
            end = time.monotonic() + until_s
            while time.monotonic() < end and not done():
                pub.publish(convert.coil_state_msg(NAMES, target, np.full(3, 5.0), np.zeros(3), np.zeros(3), 1.0,
                                                   "ACTIVE", time.time_ns()))
                ros.spin_until(lambda: False, timeout_s=0.005)

        feed(5.0, lambda: bool(measured) and np.allclose(measured[-1].effort, target, atol=2e-3))  # load
        assert np.allclose(endpoint.currents(), target, atol=2e-3)
        assert np.allclose(measured[-1].effort, target, atol=2e-3) and list(measured[-1].name) == list(NAMES)
        # the input goes silent: zero within input_timeout (50 ms) and the slew
        ros.spin_until(lambda: np.max(np.abs(endpoint.currents())) < 1e-3, timeout_s=1.0)
        assert np.max(np.abs(endpoint.currents())) < 1e-3 and node.driver.state is CoilDriverState.IDLE
        feed(5.0, lambda: np.allclose(endpoint.currents(), target, atol=2e-3))
        assert node.driver.state is CoilDriverState.ACTIVE
        endpoint.faults.cut = True  # the cable is cut mid-run
        feed(0.5)
        assert node.driver.state is CoilDriverState.LINK_LOST
        assert np.max(np.abs(endpoint.currents())) < 1e-3
        endpoint.faults.cut = False  # back, but latched until enable
        feed(0.3)
        assert node.driver.state is CoilDriverState.LINK_LOST and np.max(np.abs(endpoint.currents())) < 1e-3
        assert node.driver.enable(time.monotonic())[0]
        feed(5.0, lambda: np.allclose(endpoint.currents(), target, atol=2e-3))
        assert np.allclose(endpoint.currents(), target, atol=2e-3)
    finally:
        server.stop()
