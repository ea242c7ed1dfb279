"""field_node: turns each swimming direction into a rotating-field command and coil currents, as a coil driver.

Wiring only: ``field_node.driver.FieldDriver`` holds the synthesis (phase-continuous B(t)), the coil model
(currents within current and slew limits), the safety logic (watchdogs, enable / disable / emergency stop) and
the ramp envelope (``command_at``, ``watchdog_tick``). Each accepted direction is answered with a command stamped
like it (lockstep needs that answer even with the field off). A steady wall-clock timer ticks the watchdogs, and
when the driver says so the node publishes the weakened command (answer = false) so a free-running simulator or
real coils follow it. Stamps are checked by the contract's time rule against ``time_source``.
"""

from __future__ import annotations

import sys
import time

from abf_interfaces.msg import CoilState
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import MagneticField
from std_srvs.srv import Trigger

from abf_ros.acceptance import StampWindow
from abf_ros.ros import convert
from abf_ros.ros.guard import Guard, NodeClock
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from field_node.config import FIELD_NODE, FIELD_PARAMS, driver_config
from field_node.driver import FieldDriver
from msgs_schema import contract

#: Steady-clock period of the watchdog tick: a fraction of the wall watchdog's shortest timeout (25 ms).
WATCHDOG_TICK_S = 0.005


class FieldNode(Node):
    def __init__(self, parameter_overrides: list | None = None, **node_options) -> None:
        super().__init__(FIELD_NODE, parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, FIELD_PARAMS)
        self.driver = FieldDriver(driver_config(self.values))
        self._origin_ns = int(self.values["clock_origin"]) * 1_000_000_000
        """The driver counts time from the run's clock origin; stamps on the wire are origin + that."""
        self._t_ns = self._origin_ns  # latest time sampled, on the stamps' clock: samples never go back
        self._stopped = False  # the emergency stop on the way out is sent once
        self.guard = Guard(self, stamp_ns=lambda: self._t_ns, state=lambda: self.driver.told_state.value)
        self.clock = NodeClock(self, self.guard, str(self.values["time_source"]), self._origin_ns)
        self._directions = StampWindow(contract.DIRECTION.name, self.clock.max_lead_ns)
        self._poses = StampWindow(contract.POSE.name, self.clock.max_lead_ns)
        self._cmd_pub = self.create_publisher(RotatingFieldMsg, contract.COMMAND.name, profile(contract.COMMAND.qos))
        self._b_pub = self.create_publisher(MagneticField, contract.FIELD_SAMPLE.name,
                                            profile(contract.FIELD_SAMPLE.qos))
        self._coil_pub = self.create_publisher(CoilState, contract.COILS.name, profile(contract.COILS.qos))
        self.guard.subscribe(Vector3Stamped, contract.DIRECTION, self._on_direction)
        self.guard.subscribe(PoseStamped, contract.POSE, self._on_pose)
        for name, call in (("enable", self.driver.enable), ("disable", self.driver.disable),
                           ("estop", self.driver.estop), ("reset", self.driver.reset)):
            self.create_service(Trigger, f"~/{name}", self._service(call))
        self.create_timer(WATCHDOG_TICK_S, self._on_watchdog_tick, clock=Clock(clock_type=ClockType.STEADY_TIME))
        if float(self.values["coil_rate"]) > 0.0:
            self.create_timer(1.0 / float(self.values["coil_rate"]), lambda: self._sample(self._now_ns()),
                              clock=Clock(clock_type=ClockType.STEADY_TIME))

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

    def _now_ns(self) -> int:
        return max(self._t_ns, self.clock.now_ns() or self._origin_ns)

    def _seconds(self, t_ns: int) -> float:
        """The driver's time: seconds since the run's clock origin."""
        return (t_ns - self._origin_ns) / convert.NS

    def _on_direction(self, cdr: bytes) -> None:
        stamp, p = convert.direction_from_cdr(cdr)
        self._directions.accept(stamp, self.clock.now_ns())
        cmd = self.driver.on_direction(p, self._seconds(stamp), wall_s=time.monotonic())
        self._log_events()
        if cmd is None:
            return
        self._cmd_pub.publish(convert.rotating_field_msg(cmd, stamp, axis_if_off=p, clock_origin_ns=self._origin_ns))
        self._sample(stamp)

    def _on_pose(self, cdr: bytes) -> None:
        stamp, _, _ = convert.pose_from_cdr(cdr)
        self.driver.on_pose(self._seconds(self._poses.accept(stamp, self.clock.now_ns())))

    def _sample(self, t_ns: int) -> None:
        self._t_ns = max(self._t_ns, int(t_ns))
        s = self.driver.sample(self._seconds(self._t_ns), time.monotonic())
        coils = self.driver.coils
        self._b_pub.publish(convert.magnetic_field_msg(s.b_actual, self._t_ns))
        self._coil_pub.publish(convert.coil_state_msg(coils.coil_names, s.currents, coils.max_current_a,
                                                      s.b_commanded, s.b_actual, s.scale, s.state.value, self._t_ns))
        self._log_events()

    def _publish_now(self) -> None:
        """Tell the world (free-running sim, coils) at once what the field is after a state change or during a
        ramp: the command as it is now, marked as no answer, so a lockstep simulator does not step on it."""
        now = self._now_ns()
        cmd = self.driver.command_at(self._seconds(now), time.monotonic())
        if cmd is not None:
            self._cmd_pub.publish(convert.rotating_field_msg(cmd, now, answer=False, clock_origin_ns=self._origin_ns))
        self._sample(now)

    def stop(self) -> None:
        """A field node that stops leaves the coils at zero: an emergency stop, published once more (once)."""
        if not self._stopped:
            self._stopped = True
            self.driver.estop()
            self._publish_now()

    def destroy_node(self) -> None:
        self.stop()
        super().destroy_node()

    def _on_watchdog_tick(self) -> None:
        if self.driver.watchdog_tick(self._seconds(self._now_ns()), time.monotonic()):
            self._publish_now()


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "abf-field", FIELD_NODE, "Turn swimming directions into rotating-field commands B(t) = B R_x(p) (0, cos wt, "
        "sin wt) and coil currents within their limits, with a watchdog and enable/disable/estop/reset "
        "services (std_srvs/Trigger on ~/enable, ~/disable, ~/estop, ~/reset).", FIELD_PARAMS,
        lambda overrides: FieldNode(overrides), argv, on_exit=FieldNode.stop)  # before run_node's flush


if __name__ == "__main__":
    sys.exit(main())
