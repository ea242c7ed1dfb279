"""What makes a node's callbacks total: every subscription goes through ``Guard.subscribe``.

Nothing a message holds may raise out of a callback (rclpy would end the node's spin, and the node with it):
refusals (``MessageRejected``) are counted by reason, and anything else that escapes our own code is counted as an
internal error and logged as one, while the node carries on. ``NodeClock`` is a node's own clock for the contract's
time rule (simulation time from a checked /clock, or the system clock); ``/diagnostics`` shows the counts.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg

from abf_ros.acceptance import ClockRule, RejectionLog, truncated
from abf_ros.errors import MessageRejected
from abf_ros.ros import convert
from abf_ros.ros.qos import profile, subscriber_profile
from msgs_schema import contract

DIAGNOSTICS_PERIOD_S = 1.0


class Guard:
    """Subscriptions whose callbacks cannot raise, the node's rejection counts, and their /diagnostics status."""

    def __init__(self, node: Node, stamp_ns: Callable[[], int], state: Callable[[], str] = lambda: "") -> None:
        """``stamp_ns``: the time the node's diagnostics are stamped with (its own time base, so a recording's
        timeline stays the run's); ``state``: a word for the status message (the field node's safety state)."""
        self._node = node
        self.rejections = RejectionLog(node.get_logger().warning)
        self._stamp_ns = stamp_ns
        self._state = state
        self._published: tuple = ()
        self._pub = node.create_publisher(DiagnosticArray, contract.DIAGNOSTICS.name,
                                          profile(contract.DIAGNOSTICS.qos))
        node.create_timer(DIAGNOSTICS_PERIOD_S, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def subscribe(self, msg_type, topic: contract.Topic, callback: Callable[[bytes], None]) -> None:
        """``callback`` gets the message's CDR bytes (``abf_ros.ros.convert.*_from_cdr`` read them)."""
        def total(cdr: bytes) -> None:
            try:
                callback(cdr)
            except MessageRejected as e:
                self.rejections.refuse(topic.name, e)
            except Exception as e:  # noqa: BLE001 -- the node must outlive any message; counted and logged loudly
                self.rejections.reject(topic.name, f"internal error ({type(e).__name__})", str(e))
                self._node.get_logger().error(f"internal error handling {topic.name}: {truncated(repr(e))}",
                                              throttle_duration_sec=1.0)

        self._node.create_subscription(msg_type, topic.name, total, subscriber_profile(topic.qos), raw=True)

    def publish(self) -> None:
        """The node's counts on /diagnostics, when they (or the state) changed since the last time."""
        counts = dict(self.rejections.counts)
        state = self._state()
        if (counts, state) == self._published:
            return
        self._published = (counts, state)
        status = DiagnosticStatus(name=self._node.get_name(), hardware_id="abf-ros",
                                  level=DiagnosticStatus.WARN if counts else DiagnosticStatus.OK,
                                  message=state or (f"{sum(counts.values())} messages rejected" if counts else "ok"))
        status.values = [KeyValue(key=k, value=str(v)) for k, v in sorted(counts.items())]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = convert.time_msg(max(0, int(self._stamp_ns())))
        self._pub.publish(msg)


class NodeClock:
    """A node's clock for the time rule: ``sim`` follows /clock as ``ClockRule`` admits it (from the run's
    ``clock_origin_ns`` on), ``wall`` is the system clock that hardware stamps with. ``now_ns()`` is None on sim
    before the first /clock."""

    def __init__(self, node: Node, guard: Guard, source: str, clock_origin_ns: int = 0) -> None:
        if source not in ("sim", "wall"):
            raise ValueError(f"time_source={source!r} is not allowed: expected sim or wall")
        self.source = source
        self.max_lead_ns = contract.MAX_LEAD_SIM_NS if source == "sim" else contract.MAX_LEAD_WALL_NS
        self._rule = ClockRule(clock_origin_ns)
        if source == "sim":
            guard.subscribe(ClockMsg, contract.CLOCK, lambda cdr: self._rule.accept(convert.clock_from_cdr(cdr)))

    def now_ns(self) -> int | None:
        return self._rule.now_ns if self.source == "sim" else time.time_ns()
