"""sim_node: runs a world and publishes the ABF pose; the simulation clock is its own.

Wiring only: ``sim_node.loop.SimLoop`` holds the episode and clock logic, ``sim_node.config`` the parameters.
Lockstep: after publishing the pose stamped t_k it waits for the field command stamped t_k, then advances;
if nothing answers it re-sends the pose (answers are idempotent) and aborts after ``answer_timeout``.
"""

from __future__ import annotations

import json
import sys
import time

from abf_interfaces.msg import EpisodeEvent
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from geometry_msgs.msg import PointStamped, PoseStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg

from abf_ros.errors import LoopError, MessageRejected
from abf_ros.ros import convert
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from msgs_schema import contract
from sim_node.config import SIM_PARAMS, build_loop

RESEND_AFTER_S = 0.5


class SimNode(Node):
    def __init__(self, parameter_overrides: list | None = None, flow=None, **node_options) -> None:
        super().__init__("sim_node", parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, SIM_PARAMS)
        self.loop = build_loop(self.values, flow=flow)
        self.get_logger().info(self.loop.world.describe(self.loop.dt_ns * 1e-9))
        self._resumed = self.loop.resume()
        if self._resumed:
            self.get_logger().info(f"resuming {self.values['checkpoint']} at {self.loop.t_ns} ns, in episode "
                                   f"{self.loop.episode} after {len(self.loop.outcomes)} finished")
        self.error: str | None = None
        self._clock_pub = self.create_publisher(ClockMsg, contract.CLOCK.name, profile(contract.CLOCK.qos))
        self._pose_pub = self.create_publisher(PoseStamped, contract.POSE.name, profile(contract.POSE.qos))
        self._target_pub = self.create_publisher(PointStamped, contract.TARGET.name, profile(contract.TARGET.qos))
        self._episode_pub = self.create_publisher(EpisodeEvent, contract.EPISODE.name,
                                                  profile(contract.EPISODE.qos))
        self.create_subscription(RotatingFieldMsg, contract.COMMAND.name, self._on_command,
                                 profile(contract.COMMAND.qos))
        self._command = None
        self._answered = True  # no pose is waiting for an answer until the loop starts
        self._started = False
        self._sent_at = self._first_sent_at = 0.0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.02, self._supervise, clock=steady)
        if self.values["mode"] == "free":
            period = self.loop.dt_ns / 1e9 / float(self.values["real_time_factor"])
            self.create_timer(period, self._free_step, clock=steady)

    @property
    def finished(self) -> bool:
        return self.loop.finished

    # -- publishing ----------------------------------------------------------------------------------------
    def _publish_state(self) -> None:
        t = self.loop.t_ns
        self._clock_pub.publish(convert.clock_msg(t))
        position, quaternion = self.loop.pose_si()
        self._pose_pub.publish(convert.pose_msg(position, quaternion, t))
        self._answered = False
        self._sent_at = self._first_sent_at = time.monotonic()

    def _publish_events(self, events) -> None:
        for ev in events:
            self._episode_pub.publish(convert.episode_msg(ev.episode, ev.outcome, ev.t_ns, ev.elapsed_s,
                                                          ev.distance * self.loop.units.length_m, ev.steps))
            if ev.outcome == "started":
                self._target_pub.publish(convert.target_msg(self.loop.target_si(), ev.t_ns))
            else:
                self.get_logger().info(f"episode {ev.episode}: {ev.outcome} after {ev.elapsed_s * 1e3:.2f} ms "
                                       f"({ev.steps} steps), {ev.distance:.2f} units from the target")

    # -- the loop -------------------------------------------------------------------------------------------
    def _supervise(self) -> None:
        if self.loop.finished:
            return
        if not self._started:
            if self._pose_pub.get_subscription_count() >= int(self.values["min_subscribers"]) and (
                    self.count_publishers(contract.COMMAND.name) >= 1 or self.values["mode"] == "free"):
                self._started = True
                if not self._resumed:
                    self._publish_events([self.loop.start_next()])
                self._publish_state()
            return
        if self.values["mode"] != "lockstep" or self._answered:
            return
        now = time.monotonic()
        if now - self._first_sent_at > float(self.values["answer_timeout"]):
            self._fail(LoopError(f"no field command answered the pose stamped {self.loop.t_ns} ns within "
                                 f"answer_timeout={self.values['answer_timeout']} s; is field_node running?"))
        elif now - self._sent_at > RESEND_AFTER_S:
            position, quaternion = self.loop.pose_si()
            self._pose_pub.publish(convert.pose_msg(position, quaternion, self.loop.t_ns))
            self._sent_at = now

    def _on_command(self, msg: RotatingFieldMsg) -> None:
        try:
            stamp, command = convert.rotating_field_from_msg(msg)
        except MessageRejected as e:
            self.get_logger().warning(f"rejected field command: {e}")
            return
        self._command = command
        if self.values["mode"] != "lockstep" or self._answered or not self._started:
            return
        if stamp != self.loop.t_ns:
            if stamp > self.loop.t_ns:
                self.get_logger().warning(f"rejected field command stamped {stamp} ns: ahead of the clock "
                                          f"({self.loop.t_ns} ns)")
            return  # an answer to an older pose (a resend's duplicate): nothing to do
        self._step()

    def _free_step(self) -> None:
        if self._started and not self.loop.finished:
            self._step()

    def _step(self) -> None:
        self._answered = True
        events = self.loop.advance(self._command)
        self._publish_events(events)
        if not self.loop.finished:
            self._publish_state()
        else:
            self._clock_pub.publish(convert.clock_msg(self.loop.t_ns))

    def _fail(self, error: Exception) -> None:
        self.error = str(error)
        self.get_logger().error(self.error)
        self._publish_events([self.loop.abort()])


def _report(node: SimNode) -> int:
    summary = node.loop.summary()
    print(json.dumps({"summary": summary, "error": node.error}), file=sys.stdout, flush=True)
    return 3 if node.error else 0


def main(argv: list[str] | None = None) -> int:
    return run_node("abf-sim", "Simulate the ABF in a capillary world (SDE or DPD) and publish its pose; owns the "
                    "simulation clock. Prints a JSON summary of the episodes when done.", SIM_PARAMS,
                    lambda overrides: SimNode(overrides), argv, until=lambda n: n.finished, on_exit=_report)


if __name__ == "__main__":
    sys.exit(main())
