"""The recorder: every contract topic, as raw CDR, into one MCAP file that ROS tools and Rerun open as is.

Messages are stamped in the file with their own header time (every contract type begins with a
builtin_interfaces/Time: the header stamp, or the clock value), so the file's timeline is simulation time and
identical between runs with the same seed. Every message is recorded: one whose stamp cannot be a log time
(negative, or too short to hold one) is logged at the time it was received on the file's timeline (the newest log
time so far), counted per topic and noted in the metadata. Episode events are also decoded to write the run's
outcome as MCAP metadata when the file is closed. A write that fails (a full disk) stops the recording and sets
``error``, which ends the run: no recording is silently short.
"""

from __future__ import annotations

import importlib
import json
import struct
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

from abf_interfaces.msg import EpisodeEvent
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.serialization import deserialize_message

from abf_ros import __version__
from abf_ros.params import Param
from abf_ros.recording.mcap_ros2 import McapRecorder, recording_path
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile, recorder_profile
from abf_ros.ros.runtime import run_node
from msgs_schema import contract

RECORDER_NODE = "recorder"

RECORD_PARAMS: tuple[Param, ...] = (
    Param("output", "", "Recording file (.mcap); empty: recordings/<time>_<world>_<policy>.mcap"),
    Param("output_dir", "recordings", "Folder for automatically named recordings"),
    Param("world", "sde", "World name used in the automatic file name"),
    Param("policy", "unknown", "Policy name used in the automatic file name"),
    Param("config_json", "{}", "The run's full configuration as JSON, stored as MCAP metadata 'config'"),
    Param("await_publishers_s", 0.0, "Subscribe to the pose only once every other contract topic has a publisher, "
          "waiting at most this many wall-clock seconds (0: at once). A simulator that waits for the recorder's "
          "pose subscription (min_subscribers) then starts only when the recorder hears every node",
          (0.0, 3600.0)),
    Param("log_time", "stamp", "MCAP log time: stamp (each message's own stamp: simulation time, the same for a "
          "seed in every run) or wall (the wall clock at receipt, so viewers show real dates; the stamp stays the "
          "publish time)", choices=("stamp", "wall")),
)


def message_class(type_name: str):
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def stamp_ns(cdr: bytes) -> int:
    """The leading builtin_interfaces/Time of a CDR message (after the 4-byte encapsulation header)."""
    little = cdr[1] == 1
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", cdr, 4)
    return sec * 1_000_000_000 + nsec


def qos_yaml(topic: contract.Topic) -> str:
    """The offered QoS in rosbag2's channel-metadata YAML (zero durations mean the defaults)."""
    q = profile(topic.qos)
    zero = "\n    sec: 0\n    nsec: 0"
    return (f"- history: {int(q.history)}\n  depth: {q.depth}\n  reliability: {int(q.reliability)}\n"
            f"  durability: {int(q.durability)}\n  deadline:{zero}\n  lifespan:{zero}\n"
            f"  liveliness: {int(q.liveliness)}\n  liveliness_lease_duration:{zero}\n"
            f"  avoid_ros_namespace_conventions: false\n")


class RecorderNode(Node):
    def __init__(self, parameter_overrides: list | None = None, extra_metadata: dict | None = None,
                 **node_options) -> None:
        super().__init__(RECORDER_NODE, parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, RECORD_PARAMS)
        out = str(self.values["output"])
        path = Path(out) if out else recording_path(self.values["output_dir"], str(self.values["world"]),
                                                    str(self.values["policy"]))
        config = json.loads(str(self.values["config_json"]) or "{}")
        start_ns = time.time_ns()  # the file's timeline is simulation time: this dates the run for viewers
        meta = {"run": {"package": "abf-ros", "version": __version__, "world": self.values["world"],
                        "policy": self.values["policy"], "python": sys.version.split()[0],
                        "start_time_ns": start_ns, "log_time": self.values["log_time"],
                        "start_time": datetime.fromtimestamp(start_ns / 1e9, UTC).isoformat()},
                "config": config, **(extra_metadata or {})}
        self.error: str | None = None
        """Why the recording stopped (a write failed); the launcher stops the run on it."""
        self.receive_time_logged: dict[str, int] = {}
        """Messages per topic whose own stamp could not be the log time."""
        self._newest_ns = 0
        self._wall = self.values["log_time"] == "wall"
        self.events: list[dict] = []
        self.recorder = McapRecorder(path, meta)
        try:
            for topic in contract.TOPICS:
                self.recorder.add_channel(topic.name, topic.type, qos_yaml(topic))
                if topic.name != contract.POSE.name:
                    self._subscribe(topic)
            wait_s = float(self.values["await_publishers_s"])
            if wait_s <= 0.0:
                self._subscribe(contract.POSE)
            else:
                self._pose_deadline = time.monotonic() + wait_s
                # Wall-clock: the simulation clock starts only once the pose is subscribed.
                self._pose_timer = self.create_timer(0.05, self._subscribe_pose_when_heard,
                                                     clock=Clock(clock_type=ClockType.STEADY_TIME))
        except BaseException:  # a Ctrl-C while the node is made: the run never started, so no file of it stays
            self.recorder.discard()
            raise

    def _subscribe(self, topic) -> None:
        self.create_subscription(message_class(topic.type), topic.name, self._writer_for(topic.name),
                                 recorder_profile(topic.qos), raw=True)

    def _subscribe_pose_when_heard(self) -> None:
        silent = [t.name for t in contract.TOPICS
                  if t.name != contract.POSE.name and not t.hardware and not self.count_publishers(t.name)]
        if silent and time.monotonic() < self._pose_deadline:
            return
        if silent:
            self.get_logger().warning(f"no publisher yet for {', '.join(silent)}: recording starts without them")
        self.destroy_timer(self._pose_timer)
        self._subscribe(contract.POSE)

    @property
    def path(self) -> Path:
        return self.recorder.path

    def _log_time(self, name: str, cdr: bytes) -> int:
        try:
            t = stamp_ns(cdr)
        except (IndexError, struct.error):
            t = -1
        if t >= 0:
            self._newest_ns = max(self._newest_ns, t)
            return t
        n = self.receive_time_logged.get(name, 0)
        self.receive_time_logged[name] = n + 1
        if n == 0:
            self.get_logger().warning(f"{name}: a message whose stamp cannot be a log time is recorded at its "
                                      f"receive time ({self._newest_ns} ns on this file's timeline); counted in "
                                      "the metadata 'outcome'")
        return self._newest_ns

    def _writer_for(self, name: str):
        def write(cdr: bytes) -> None:
            if self.error is not None:
                return
            try:
                stamp = self._log_time(name, cdr)
                if self._wall:
                    self.recorder.write(name, cdr, time.time_ns(), publish_time_ns=stamp)
                else:
                    self.recorder.write(name, cdr, stamp)
            except OSError as e:
                self._failed(e)
                return
            if name == contract.EPISODE.name:
                try:
                    ev = deserialize_message(cdr, EpisodeEvent)
                except Exception:  # noqa: BLE001 -- a foreign, malformed event is recorded, not understood
                    return
                self.events.append({"episode": ev.episode, "outcome": ev.outcome, "elapsed_s": ev.elapsed,
                                    "distance_to_target_m": ev.distance_to_target, "steps": ev.steps,
                                    **({"reason": ev.reason} if ev.reason else {})})

        return write

    def _failed(self, e: OSError) -> None:
        self.error = (f"cannot write the recording {self.path}: {e.strerror or e}; it is cut at its last complete "
                      "chunk (abf_ros.recording.iter_recovered reads it)")
        self.get_logger().error(self.error)

    def outcome(self) -> dict:
        ends = [e for e in self.events if e["outcome"] != "started"]
        reached = [e for e in ends if e["outcome"] == "reached"]
        aborted = [e for e in ends if e["outcome"] == "aborted"]
        out = {"status": "aborted" if aborted else "completed", "episodes": len(ends), "reached": len(reached),
               "time_to_target_s": [e["elapsed_s"] for e in reached], "events": ends}
        if aborted:
            out["reason"] = aborted[-1].get("reason", "")
        if self.receive_time_logged:
            out["logged_at_receive_time"] = dict(self.receive_time_logged)
        return out

    def close(self, reason: str | None = None) -> Path:
        """Close the file with its outcome; ``reason``: the run was aborted for it (when the simulator could not
        say so itself). A close that cannot write sets ``error``."""
        outcome = self.outcome()
        if reason and outcome["status"] != "aborted":
            outcome.update(status="aborted", reason=reason)
        if self.error is None or not self.recorder.closed:
            try:
                self.recorder.close({"outcome": outcome})
            except OSError as e:
                if self.error is None:
                    self._failed(e)
        return self.path

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def _report(node: RecorderNode) -> int:
    node.close()
    if node.error is None and not any(node.recorder.counts.values()):
        node.path.unlink(missing_ok=True)  # heard nothing: an empty file would pass for a run
        print(f"abf-record: no message heard: {node.path} not kept", file=sys.stderr)
    kept = str(node.path) if node.path.exists() else None
    print(json.dumps({"recording": kept, "counts": node.recorder.counts, "error": node.error}), flush=True)
    if node.error is not None:
        print(f"abf-record: error: {node.error}", file=sys.stderr)
        return 4
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "abf-record", RECORDER_NODE, "Record every topic of the abf-ros contract to an MCAP file (ros2 profile, CDR) "
        "until interrupted; Ctrl-C or SIGTERM closes the file properly, and a killed run stays readable "
        "up to its last chunk. Exits 4 if the file cannot be written (a full disk).", RECORD_PARAMS,
        lambda overrides: RecorderNode(overrides), argv, until=lambda n: n.error is not None,
        on_exit=_report, progress=lambda n: sum(n.recorder.counts.values()))


if __name__ == "__main__":
    sys.exit(main())
