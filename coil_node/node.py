"""coil_node (abf-coils): /field/coils set points -> a current amplifier, measured currents -> /coils/measured.

Wiring only: ``coil_node.driver.CoilDriver`` holds the limits and the safety logic, ``coil_node.backends`` the
link. A steady-clock timer at ``rate_hz`` reads what the amplifier measured, lets the driver decide, and writes
one SET (or ZERO) per tick, which is also the amplifier's heartbeat. A link that fails is reopened once a second;
the driver stays at zero (LINK_LOST, latched) until ``~/enable``. Services (std_srvs/Trigger): ~/enable,
~/disable, ~/estop. A node that stops sends ZERO before it closes the link.
"""

from __future__ import annotations

import sys
import time

from abf_interfaces.msg import CoilState
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from abf_ros.acceptance import StampWindow
from abf_ros.ros import convert_hil
from abf_ros.ros.guard import Guard, NodeClock
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from coil_node.backends import LinkError
from coil_node.config import COIL_PARAMS, build_backend, build_driver
from coil_node.driver import LATCHED
from msgs_schema import contract

#: Seconds between attempts to reopen a failed link.
REOPEN_PERIOD_S = 1.0


class CoilNode(Node):
    def __init__(self, parameter_overrides: list | None = None, **node_options) -> None:
        super().__init__("coil_node", parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, COIL_PARAMS)
        self.driver = build_driver(self.values, time.monotonic())
        self.backend = build_backend(self.values, self.driver.n)
        self._link_up = False
        self._next_open_s = 0.0
        self.guard = Guard(self, stamp_ns=time.time_ns, state=lambda: self.driver.state.value)
        self.clock = NodeClock(self, self.guard, str(self.values["time_source"]))
        self._window = StampWindow(contract.COILS.name, self.clock.max_lead_ns)
        self._pub = self.create_publisher(JointState, contract.MEASURED_CURRENTS.name,
                                          profile(contract.MEASURED_CURRENTS.qos))
        self.guard.subscribe(CoilState, contract.COILS, self._on_coils)
        for name, call in (("enable", lambda: self.driver.enable(time.monotonic())),
                           ("disable", self.driver.disable), ("estop", self.driver.estop)):
            self.create_service(Trigger, f"~/{name}", self._service(call))
        self._open()
        self.create_timer(1.0 / float(self.values["rate_hz"]), self._on_tick,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _service(self, call):
        def handle(_request, response):
            response.success, response.message = call()
            self._log_events()
            return response

        return handle

    def _open(self) -> None:
        self._next_open_s = time.monotonic() + REOPEN_PERIOD_S
        try:
            self.backend.open()
        except LinkError as e:
            self.driver.link_failed(str(e))
            self._log_events()
            return
        self._link_up = True
        self.driver.link_opened(time.monotonic())
        self.get_logger().info(f"amplifier link up: {self.backend.description}")

    def _on_coils(self, cdr: bytes) -> None:
        stamp, names, currents, _ = convert_hil.coil_setpoints_from_cdr(cdr)
        self._window.accept(stamp, self.clock.now_ns())
        self.driver.on_setpoints(names, currents, time.monotonic())

    def _on_tick(self) -> None:
        now = time.monotonic()
        if not self._link_up and now >= self._next_open_s:
            self._open()
        if self._link_up:
            try:
                m = self.backend.read()
                if m is not None:
                    self.driver.on_measurement(m, now)
                    self._pub.publish(convert_hil.measured_currents_msg(self.driver.coil_names, m.currents_a,
                                                                        self.driver.sent, time.time_ns()))
            except LinkError as e:
                self._lose_link(str(e))
        seq, currents = self.driver.tick(now)
        if self._link_up:
            try:
                self.backend.write(seq, currents)
            except LinkError as e:
                self._lose_link(str(e))
        self._log_events()

    def _lose_link(self, reason: str) -> None:
        self.driver.link_failed(reason)
        self.backend.close()
        self._link_up = False

    def _log_events(self) -> None:
        for ev in self.driver.drain_events():
            if self.driver.state in LATCHED:
                self.get_logger().error(ev)
            else:
                self.get_logger().info(ev)
        while self.backend.errors:
            self.get_logger().warning(self.backend.errors.pop(0), throttle_duration_sec=1.0)

    def destroy_node(self) -> None:
        """ZERO to the amplifier before the link closes: a driver that stops leaves the coils at zero."""
        self.driver.estop()
        if self._link_up:
            try:
                self.backend.write(0, None)
            except LinkError as e:
                self.get_logger().error(f"ZERO on shutdown not sent ({e}); the amplifier's watchdog zeroes it")
        self.backend.close()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "abf-coils", "coil_node", "Drive a current amplifier from /field/coils set points through a serial, tcp or "
        "emulated backend (line protocol: abf_ros.amplifier.protocol), within per-coil current, slew and total "
        "power limits, with input and link watchdogs, a coil-fault trip, measured currents on "
        "/coils/measured and std_srvs/Trigger services ~/enable, ~/disable, ~/estop.", COIL_PARAMS,
        lambda overrides: CoilNode(overrides), argv)


if __name__ == "__main__":
    sys.exit(main())
