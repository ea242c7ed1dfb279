"""sim_node: runs a world and publishes the ABF pose; the simulation clock is its own.

Wiring only: ``sim_node.loop.SimLoop`` holds the episode and clock logic, ``sim_node.config`` the parameters.
Lockstep: after publishing the pose stamped t_k it waits for the field command that answers it (answer = true,
stamped t_k), then advances; if nothing answers it re-sends the pose (answers are idempotent) and, after
``answer_timeout``, stops the run naming the node that went silent (it listens to the directions to tell which).
Free mode: a command older than max(2 control periods, 50 ms) of wall time no longer drives the swimmer (the
field is off), as a coil driver whose controller went quiet would have it.
"""

from __future__ import annotations

import json
import sys
import time

from abf_interfaces.msg import EpisodeEvent
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3Stamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg

from abf_ros import interrupt
from abf_ros.acceptance import StampWindow
from abf_ros.errors import AbfError, Interrupted, LoopError, MessageRejected
from abf_ros.params import build
from abf_ros.ros import convert
from abf_ros.ros.guard import Guard
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from msgs_schema import contract
from sim_node.config import SIM_NODE, SIM_PARAMS, SimConfig, build_loop

#: A pose that got no answer within max(this, 4 round trips) of wall time is sent again (a lost message, or one
#: refused by the time rule): each loss costs that wait, so under a flood it sets the loop's rate.
RESEND_AFTER_S = 0.02
#: Free mode: a command this much older (wall clock) than max(2 control periods, this) drives the swimmer no more.
STALE_COMMAND_S = 0.05
#: Wall-clock wait between every reader matching our pose and the first pose: a reader whose side of discovery is
#: a little late would miss the first poses (they leave the writer's history of 10 within 10 steps).
START_SETTLE_S = 0.1
#: Wall-clock period of the check for a second simulator on the domain (a graph query).
FOREIGN_CHECK_S = 0.5


class SimNode(Node):
    def __init__(self, parameter_overrides: list | None = None, flow=None, **node_options) -> None:
        super().__init__(SIM_NODE, parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, SIM_PARAMS)
        self.loop = build_loop(build(SimConfig, self.values), flow=flow)
        self.get_logger().info(self.loop.world.describe(self.loop.dt_ns * 1e-9))
        self._resumed = self.loop.resume()
        if self._resumed:
            self.get_logger().info(f"resuming {self.values['checkpoint']} at {self.loop.t_ns} ns, in episode "
                                   f"{self.loop.episode} after {len(self.loop.outcomes)} finished")
        self.error: str | None = None
        self.guard = Guard(self, stamp_ns=lambda: self.loop.t_ns)
        self._clock_pub = self.create_publisher(ClockMsg, contract.CLOCK.name, profile(contract.CLOCK.qos))
        self._pose_pub = self.create_publisher(PoseStamped, contract.POSE.name, profile(contract.POSE.qos))
        self._target_pub = self.create_publisher(PointStamped, contract.TARGET.name, profile(contract.TARGET.qos))
        self._episode_pub = self.create_publisher(EpisodeEvent, contract.EPISODE.name,
                                                  profile(contract.EPISODE.qos))
        self._free = self.values["mode"] == "free"
        self._commands = StampWindow(contract.COMMAND.name, contract.MAX_LEAD_SIM_NS)
        self.guard.subscribe(RotatingFieldMsg, contract.COMMAND, self._on_command)
        self.guard.subscribe(Vector3Stamped, contract.DIRECTION, self._on_direction)
        self._command = None
        self._command_at = 0.0  # steady time of the latest accepted command
        self._direction_stamp: int | None = None  # the latest direction heard: who went silent, policy or field?
        self._answered = True  # no pose is waiting for an answer until the loop starts
        self._started = False
        self._ready_at: float | None = None
        self._sent_at = self._first_sent_at = self._foreign_checked = 0.0
        self._refused_at_send = 0
        self._round_trip_s = 0.0  # smoothed wall time from a pose to its answer
        self._period_s = float(self.values["sde.dt"]) * self.loop.units.time_s / float(self.values["real_time_factor"])
        self._stale_warned = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.02, self._supervise, clock=steady)
        if self._free:
            self.create_timer(self._period_s, self._free_step, clock=steady)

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
        self._refused_at_send = self.guard.rejections.total

    def _publish_events(self, events) -> None:
        for ev in events:
            self._episode_pub.publish(convert.episode_msg(ev.episode, ev.outcome, ev.t_ns, ev.elapsed_s,
                                                          ev.distance * self.loop.units.length_m, ev.steps,
                                                          reason=ev.reason))
            if ev.outcome == "started":
                self._target_pub.publish(convert.target_msg(self.loop.target_si(), ev.t_ns))
            else:
                self.get_logger().info(f"episode {ev.episode}: {ev.outcome} after {ev.elapsed_s * 1e3:.2f} ms "
                                       f"({ev.steps} steps), {ev.distance:.2f} units from the target")

    # -- the loop -------------------------------------------------------------------------------------------
    def _supervise(self) -> None:
        if self.loop.finished:
            return
        now = time.monotonic()
        if now - self._foreign_checked > FOREIGN_CHECK_S:
            self._foreign_checked = now
            self._refuse_foreign_simulators()
            if self.loop.finished:
                return
        if not self._started:
            ready = self._pose_pub.get_subscription_count() >= int(self.values["min_subscribers"]) and (
                self.count_publishers(contract.COMMAND.name) >= 1 or self._free)
            if not ready:
                self._ready_at = None
            elif self._ready_at is None:
                self._ready_at = now  # matched on our side; the readers' side of discovery may lag behind
            elif now - self._ready_at >= START_SETTLE_S:
                self._started = True
                if not self._resumed:
                    self._publish_events([self.loop.start_next()])
                self._publish_state()
            return
        if self._free:
            self._check_command_fresh(now)
            return
        if self._answered:
            return
        if now - self._first_sent_at > float(self.values["answer_timeout"]):
            refused = self.guard.rejections.total - self._refused_at_send
            flood = (f"; meanwhile this node refused {refused} bad messages, which can push the loop's own out "
                     "of the readers' queues (see /diagnostics)") if refused > 100 else ""
            self._fail(LoopError(f"{self._silent_node()} went silent: no field command answered the pose stamped "
                                 f"{self.loop.t_ns} ns within answer_timeout={self.values['answer_timeout']} s{flood}"))
        elif now - self._sent_at > max(RESEND_AFTER_S, 4.0 * self._round_trip_s):
            # The clock too: a node whose /clock was lost (a flood) refuses the pose as ahead of its clock.
            self._clock_pub.publish(convert.clock_msg(self.loop.t_ns))
            position, quaternion = self.loop.pose_si()
            self._pose_pub.publish(convert.pose_msg(position, quaternion, self.loop.t_ns))
            self._sent_at = now

    def _silent_node(self) -> str:
        """Which node stopped answering the pose stamped t_k: the policy (no direction for it) or the field node."""
        if self._direction_stamp is not None and self._direction_stamp >= self.loop.t_ns:
            return "field_node (the policy's direction for it arrived)"
        return "policy_node (no direction answered it)"

    def _check_command_fresh(self, now: float) -> None:
        """Free mode: the field goes off when commands stop, and the run stops if they stay away (a simulator with
        no field node at all, the field never on, keeps running: nothing went silent)."""
        if not self._command_at:
            return
        silent = now - self._command_at
        if self._command is not None and silent > max(2 * self._period_s, STALE_COMMAND_S):
            self._command = None
            if not self._stale_warned:
                self._stale_warned = True
                self.get_logger().warning(f"no field command for {silent * 1e3:.0f} ms: the field is off")
        if silent > float(self.values["answer_timeout"]):
            who = "field_node" if self._direction_stamp is not None else "policy_node and field_node"
            self._fail(LoopError(f"{who} went silent: no field command for answer_timeout="
                                 f"{self.values['answer_timeout']} s"))

    def _refuse_foreign_simulators(self) -> None:
        """Two simulators on one domain would answer each other's nodes: stop loudly rather than run wrong."""
        for topic in (contract.POSE, contract.CLOCK):
            sims = [i for i in self.get_publishers_info_by_topic(topic.name) if i.node_name == self.get_name()]
            if len(sims) > 1:
                self._fail(LoopError(f"another simulator publishes {topic.name} on this ROS domain, and two runs "
                                     "would answer each other's nodes: give each run its own --domain-id (or none, "
                                     "so that abf-run picks a free one)"))
                return

    def _on_direction(self, cdr: bytes) -> None:
        stamp, _ = convert.direction_from_cdr(cdr)
        self._direction_stamp = stamp if self._direction_stamp is None else max(self._direction_stamp, stamp)

    def _on_command(self, cdr: bytes) -> None:
        stamp, command, answer = convert.rotating_field_from_cdr(cdr)
        if not self._started or self.loop.finished:
            return
        if self._free:
            self._commands.accept(stamp, self.loop.t_ns)
            self._command, self._command_at, self._stale_warned = command, time.monotonic(), False
            return
        if self._answered or not answer:
            return  # not an answer (a watchdog ramp), or nothing is waiting for one
        if stamp != self.loop.t_ns:
            if stamp > self.loop.t_ns:
                raise MessageRejected(f"command stamped {stamp} ns is ahead of the clock ({self.loop.t_ns} "
                                              "ns)", "ahead of the clock")
            return  # an answer to an older pose (a resend's duplicate): nothing to do
        self._command = command
        self._round_trip_s += 0.1 * (time.monotonic() - self._first_sent_at - self._round_trip_s)
        self._step()

    def _free_step(self) -> None:
        if self._started and not self.loop.finished:
            self._step()

    def _step(self) -> None:
        self._answered = True
        try:
            events = self.loop.advance(self._command)
        except Interrupted as e:  # Ctrl-C between two DPD steps of a long control step
            self._fail(e)
            return
        except AbfError as e:
            self._fail(LoopError(f"the world failed at {self.loop.t_ns} ns: {e}"))
            return
        self._publish_events(events)
        if not self.loop.finished:
            self._publish_state()
        else:
            self._clock_pub.publish(convert.clock_msg(self.loop.t_ns))

    def abort(self, reason: str) -> None:
        """Stop the run now for ``reason`` (Ctrl-C, a dead node, a recording that cannot be written)."""
        if not self.loop.finished:
            self._fail(LoopError(reason))

    def _fail(self, error: Exception) -> None:
        self.error = str(error)
        self.get_logger().error(self.error)
        ended = self.loop.abort(self.error)
        self._publish_events([ended] if ended is not None else [])


def _report(node: SimNode) -> int:
    if interrupt.requested():
        node.abort(f"interrupted by {interrupt.signal_name()}")
    summary = {**node.loop.summary(), "rejected": {node.get_name(): node.guard.rejections.counts}}
    print(json.dumps({"summary": summary, "error": node.error}), file=sys.stdout, flush=True)
    if interrupt.requested():
        return interrupt.exit_code()
    return 3 if node.error else 0


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "abf-sim", SIM_NODE, "Simulate the ABF in a capillary world (SDE or DPD) and publish its pose; owns the "
        "simulation clock. Prints a JSON summary of the episodes when done.", SIM_PARAMS,
        lambda overrides: SimNode(overrides), argv, until=lambda n: n.finished, on_exit=_report)


if __name__ == "__main__":
    sys.exit(main())
