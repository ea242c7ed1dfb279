"""field_node: turns each swimming direction into a rotating-field command and coil currents, as a coil driver.

Wiring only: ``field_node.driver.FieldDriver`` holds the synthesis (phase-continuous B(t)), the coil model
(currents within current and slew limits) and the safety logic (watchdog, enable / disable / emergency stop).
Each direction is answered with a command stamped like it (lockstep needs that answer even with the field off);
a watchdog timer on the simulation clock ramps the field down when directions or poses stop, and publishes the
weakened command so a free-running simulator or real coils follow it.
"""

from __future__ import annotations

import dataclasses
import sys

from abf_interfaces.msg import CoilState
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import MagneticField
from std_srvs.srv import Trigger

from abf_ros.errors import MessageRejected
from abf_ros.ros import convert
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from field_node.config import FIELD_PARAMS, driver_config
from field_node.driver import FieldDriver
from field_node.safety import FieldState
from msgs_schema import contract


class FieldNode(Node):
    def __init__(self, parameter_overrides: list | None = None, **node_options) -> None:
        super().__init__("field_node", parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, FIELD_PARAMS)
        self.driver = FieldDriver(driver_config(self.values))
        self._t_ns = 0  # latest time sampled: samples never go back
        self._last_state = self.driver.state
        self._cmd_pub = self.create_publisher(RotatingFieldMsg, contract.COMMAND.name, profile(contract.COMMAND.qos))
        self._b_pub = self.create_publisher(MagneticField, contract.FIELD_SAMPLE.name,
                                            profile(contract.FIELD_SAMPLE.qos))
        self._coil_pub = self.create_publisher(CoilState, contract.COILS.name, profile(contract.COILS.qos))
        self.create_subscription(Vector3Stamped, contract.DIRECTION.name, self._on_direction,
                                 profile(contract.DIRECTION.qos))
        self.create_subscription(PoseStamped, contract.POSE.name, self._on_pose, profile(contract.POSE.qos))
        for name, call in (("enable", self.driver.enable), ("disable", self.driver.disable),
                           ("estop", self.driver.estop), ("reset", self.driver.reset)):
            self.create_service(Trigger, f"~/{name}", self._service(call))
        self.create_timer(float(self.values["watchdog_timeout_s"]) / 4.0, self._on_watchdog_tick)

    def _service(self, call):
        def handle(_request, response):
            response.success, response.message = call()
            self._log_events()
            self._publish_now()
            return response

        return handle

    def _log_events(self) -> None:
        for ev in self.driver.drain_events():
            if ev.kind == "state":
                self.get_logger().info(f"state: {ev.detail}")
            else:
                self.get_logger().warning(f"{ev.kind}: {ev.detail}")

    def _on_direction(self, msg: Vector3Stamped) -> None:
        try:
            stamp, p = convert.direction_from_msg(msg)
        except MessageRejected as e:
            self.get_logger().warning(f"rejected direction: {e}")
            return
        cmd = self.driver.on_direction(p, stamp / convert.NS)
        self._log_events()
        if cmd is None:
            return
        self._cmd_pub.publish(convert.rotating_field_msg(cmd, stamp, axis_if_off=p))
        self._sample(stamp)

    def _on_pose(self, msg: PoseStamped) -> None:
        try:
            stamp, _, _ = convert.pose_from_msg(msg)
        except MessageRejected:
            return  # the policy node reports bad poses
        self.driver.on_pose(stamp / convert.NS)

    def _sample(self, t_ns: int) -> None:
        self._t_ns = max(self._t_ns, int(t_ns))
        s = self.driver.sample(self._t_ns / convert.NS)
        coils = self.driver.coils
        self._b_pub.publish(convert.magnetic_field_msg(s.b_actual, self._t_ns))
        self._coil_pub.publish(convert.coil_state_msg(coils.coil_names, s.currents, coils.max_current_a,
                                                      s.b_commanded, s.b_actual, s.scale, s.state.value, self._t_ns))
        self._log_events()

    def _publish_now(self) -> None:
        """Tell the world (free-running sim, coils) at once what the field is after a state change."""
        now = max(self._t_ns, self.get_clock().now().nanoseconds)
        state = self.driver.safety.update(now / convert.NS)
        cmd = self.driver.command
        if cmd is not None and state is not FieldState.ACTIVE:
            g = self.driver.safety.envelope(now / convert.NS)
            cmd = dataclasses.replace(cmd, magnitude_t=cmd.magnitude_t * g)
        if cmd is not None:
            self._cmd_pub.publish(convert.rotating_field_msg(cmd, now))
        self._sample(now)

    def _on_watchdog_tick(self) -> None:
        state = self.driver.safety.update(max(self._t_ns, self.get_clock().now().nanoseconds) / convert.NS)
        if state is FieldState.RAMPING_DOWN or (state is not FieldState.ACTIVE and state is not self._last_state):
            self._publish_now()
        self._last_state = state


def main(argv: list[str] | None = None) -> int:
    return run_node("abf-field", "Turn swimming directions into rotating-field commands B(t) = B R_x(p) (0, cos wt, "
                    "sin wt) and coil currents within their limits, with a watchdog and enable/disable/estop/reset "
                    "services (std_srvs/Trigger on ~/enable, ~/disable, ~/estop, ~/reset).", FIELD_PARAMS,
                    lambda overrides: FieldNode(overrides), argv)


if __name__ == "__main__":
    sys.exit(main())
