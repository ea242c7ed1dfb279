"""lab_node (abf-lab): the emulated lab, a process that stands for the hardware behind the real interfaces.

Wiring only. The amplifier (``abf_ros.amplifier.emulator``) listens on 127.0.0.1 tcp or a pseudo-terminal in a thread of
its own. A steady-clock physics timer reads the coil currents, gives the swimmer its field (``sim_node.lab.swimmer``)
and advances the SDE world by as many steps as wall time asks; the camera timer renders a frame of the recent
path (``abf_ros.camera``), stamps it with its capture time (mid-exposure, system clock) and publishes it
``camera_latency`` later on /camera/image. The lab judges its episodes from the true position: /abf/target,
/abf/episode (started when the field first rotates, reached or timed_out). Faults on demand, std_srvs/SetBool
services: ~/cut_link, ~/stuck_coil (pair 0 freezes), ~/second_blob, ~/lose_frames. It stops after ``episodes``
and prints a JSON summary; exit 3 when an episode could not start.
"""

from __future__ import annotations

import json
import random
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from abf_interfaces.msg import EpisodeEvent
from geometry_msgs.msg import PointStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_srvs.srv import SetBool

from abf_ros.amplifier.emulator import AmplifierEndpoint, AmplifierSpec, PtyAmplifierServer, TcpAmplifierServer
from abf_ros.camera import Camera, CameraSpec
from abf_ros.coils import coil_model
from abf_ros.field import PAPER_MAGNITUDE_T
from abf_ros.params import build
from abf_ros.ros import convert, convert_hil
from abf_ros.ros.guard import Guard
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from abf_ros.units import UnitSystem
from msgs_schema import contract
from sim_node.lab.config import LAB_PARAMS, LabConfig
from sim_node.lab.swimmer import LabSwimmer
from sim_node.worlds.stepout import StepOutModel

#: Wall seconds between physics ticks at most (the tick catches up on as many SDE steps as wall time asks).
PHYSICS_TICK_S = 0.005
#: The most SDE steps one tick may take: a process that stalled longer loses time instead of jumping.
MAX_CATCH_UP = 20


class LabNode(Node):
    def __init__(self, parameter_overrides: list | None = None, flow=None, **node_options) -> None:
        super().__init__("lab_node", parameter_overrides=parameter_overrides or [], **node_options)
        v = self.values = declare(self, LAB_PARAMS)
        if flow is None:
            from abf_ros.geometry.catalog import get_world

            flow = get_world(str(v["geometry"]))
        self.flow = flow
        self.units = UnitSystem()
        coils = coil_model(str(v["coil_model"]))
        self.endpoint = AmplifierEndpoint(AmplifierSpec(
            n_coils=coils.n_coils, max_current_a=float(np.max(coils.max_current_a)), tau_s=v["amp_tau"],
            max_slew_a_s=float(np.min(coils.max_slew_a_s)), latency_s=v["amp_latency"],
            watchdog_s=v["amp_watchdog"]), seed=int(v["seed"]))
        self.endpoint.faults.drop_probability = v["drop_probability"]
        self.endpoint.faults.extra_delay_s = v["extra_delay"]
        self.server = (TcpAmplifierServer(self.endpoint, int(v["amp_port"])) if v["amp_link"] == "tcp"
                       else PtyAmplifierServer(self.endpoint))
        params = build(LabConfig, v).sde
        stepout = StepOutModel(swim_speed=params.swim_speed, operating_frequency_hz=v["field_frequency"],
                               operating_magnitude_t=PAPER_MAGNITUDE_T, step_out_frequency_hz=v["step_out_frequency"])
        self.swimmer = LabSwimmer(flow, coils, params, stepout, seed=int(v["seed"]))
        self.camera = Camera(flow, CameraSpec(exposure=v["exposure"], blob_sigma_um=v["blob_sigma"],
                                              read_noise=v["read_noise"]), seed=int(v["seed"]))
        self._rng = random.Random(int(v["seed"]))
        self.lose_frames = False
        self.outcomes: list[dict] = []
        self.error: str | None = None
        self.finished = False
        self._episode = 0
        self._running = False
        self._steps = 0
        self._waiting_since = time.monotonic()
        self._t0 = 0.0
        self._last_tick = time.monotonic()
        self._path: deque[tuple[float, np.ndarray]] = deque(maxlen=400)
        self.frames = {"captured": 0, "published": 0, "lost": 0}
        self.guard = Guard(self, stamp_ns=time.time_ns, state=lambda: "RUNNING" if self._running else "WAITING")
        self._image_pub = self.create_publisher(Image, contract.CAMERA.name, profile(contract.CAMERA.qos))
        self._target_pub = self.create_publisher(PointStamped, contract.TARGET.name, profile(contract.TARGET.qos))
        self._episode_pub = self.create_publisher(EpisodeEvent, contract.EPISODE.name, profile(contract.EPISODE.qos))
        for name, call in (("cut_link", self._cut_link), ("stuck_coil", self._stuck_coil),
                           ("second_blob", self._second_blob), ("lose_frames", self._lose_frames)):
            self.create_service(SetBool, f"~/{name}", self._service(call))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(PHYSICS_TICK_S, self._on_physics, clock=steady)
        self.create_timer(1.0 / v["fps"], self._on_capture, clock=steady)
        self._reset_swimmer()
        self.server.start()
        ready = {"amp_link": v["amp_link"], **({"port": self.server.port} if v["amp_link"] == "tcp"
                                               else {"device": self.server.path})}
        self.get_logger().info(f"emulated lab ready: amplifier on {ready}, camera {v['fps']:g} frames/s, "
                               f"{flow.name} network")
        if v["ready_file"]:
            Path(str(v["ready_file"])).write_text(json.dumps(ready))

    # -- faults (std_srvs/SetBool) ---------------------------------------------------------------------------
    def _service(self, call):
        def handle(request, response):
            response.message = call(bool(request.data))
            response.success = True
            self.get_logger().warning(f"fault: {response.message}")
            return response

        return handle

    def _cut_link(self, on: bool) -> str:
        self.endpoint.faults.cut = on
        return "amplifier link cut" if on else "amplifier link restored"

    def _stuck_coil(self, on: bool) -> str:
        if on:
            self.endpoint.stick(0)
            return "coil 0 stuck at its present current"
        self.endpoint.unstick()
        return "coils follow their set points again"

    def _second_blob(self, on: bool) -> str:
        self.camera.second_blob_um = np.asarray(self.flow.target, dtype=float)[:2] - [20.0, 0.0] if on else None
        return "a second bright blob in view" if on else "second blob gone"

    def _lose_frames(self, on: bool) -> str:
        self.lose_frames = on
        return "frames lost" if on else "frames published again"

    # -- physics ---------------------------------------------------------------------------------------------
    def _reset_swimmer(self) -> None:
        self.swimmer.reset(self._episode, self.flow.inlet)
        self._steps = 0
        self._waiting_since = time.monotonic()
        self._target_pub.publish(convert.target_msg(self.units.length_m * np.asarray(self.flow.target),
                                                    time.time_ns()))

    def _on_physics(self) -> None:
        now = time.monotonic()
        self.swimmer.sense(self.endpoint.currents(), now - self._last_tick)
        self._last_tick = now
        if self.finished:
            return
        if not self._running:
            lab = self.values
            if self.swimmer.observer.frequency_hz > 0.5 * lab["field_frequency"]:
                self._running, self._t0, self._steps = True, now, 0
                self._event("started")
            elif now - self._waiting_since > lab["start_timeout"]:
                self.error = (f"the field did not come on within start_timeout = {lab['start_timeout']:g} s "
                              f"(episode {self._episode})")
                self._event("aborted", self.error)
                self.finished = True
            self._path.append((time.time(), self.swimmer.position.copy()))
            return
        step_wall = self.values["sde.dt"] * self.values["time_unit"]
        due = min(int((now - self._t0) / step_wall) - self._steps, MAX_CATCH_UP)
        for _ in range(max(due, 0)):
            reached, timed_out = self.swimmer.step()
            self._steps += 1
            if reached or timed_out:
                self._event("reached" if reached else "timed_out")
                self._next_episode()
                return
        self._path.append((time.time(), self.swimmer.position.copy()))

    def _distance_um(self) -> float:
        return float(np.linalg.norm(self.swimmer.position - self.flow.target))

    def _event(self, outcome: str, reason: str = "") -> None:
        elapsed = self._steps * self.values["sde.dt"] * self.values["time_unit"]
        self._episode_pub.publish(convert.episode_msg(self._episode, outcome, time.time_ns(), elapsed,
                                                      self._distance_um() * self.units.length_m, self._steps,
                                                      reason=reason))
        if outcome != "started":
            self.outcomes.append({"episode": self._episode, "outcome": outcome, "elapsed_s": elapsed,
                                  "distance_to_target": self._distance_um(), "steps": self._steps,
                                  **({"reason": reason} if reason else {})})
        self.get_logger().info(f"episode {self._episode}: {outcome}"
                               + (f" after {elapsed:.2f} s, {self._distance_um():.1f} um from the target"
                                  if outcome != "started" else ""))

    def _next_episode(self) -> None:
        self._running = False
        self._episode += 1
        if self._episode >= int(self.values["episodes"]):
            self.finished = True
            return
        self._reset_swimmer()

    # -- camera ----------------------------------------------------------------------------------------------
    def _on_capture(self) -> None:
        end = time.time()
        start = end - self.values["exposure_time"]
        path = [p for t, p in self._path if t >= start] or [self.swimmer.position.copy()]
        self.frames["captured"] += 1
        if self.lose_frames or self._rng.random() < self.values["lost_frame_probability"]:
            self.frames["lost"] += 1
            return
        msg = convert_hil.image_msg(self.camera.render(np.array(path)), int((end - (end - start) / 2) * 1e9))
        latency = self.values["camera_latency"]
        if latency <= 0.0:
            self._publish_frame(msg)
            return
        timer = None

        def later() -> None:
            self.destroy_timer(timer)
            self._publish_frame(msg)

        timer = self.create_timer(latency, later, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _publish_frame(self, msg: Image) -> None:
        self._image_pub.publish(msg)
        self.frames["published"] += 1

    def summary(self) -> dict:
        reached = [o for o in self.outcomes if o["outcome"] == "reached"]
        return {"summary": {"episodes": len(self.outcomes), "reached": len(reached),
                            "success_rate": len(reached) / max(1, len(self.outcomes)),
                            "time_to_target_s": [o["elapsed_s"] for o in reached], "outcomes": self.outcomes,
                            "frames": dict(self.frames)},
                "error": self.error}

    def destroy_node(self) -> None:
        self.server.stop()
        super().destroy_node()


def _print_summary(node: LabNode) -> int:
    print(json.dumps(node.summary()), flush=True)
    return 3 if node.error else 0


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "abf-lab", "lab_node", "The emulated lab: an amplifier and coils on 127.0.0.1 tcp or a pseudo-terminal "
        "(abf_ros.amplifier.protocol), the ABF in the SDE world swimming along the rotation of the field the "
        "coil currents make (below step-out), and a microscope camera on /camera/image. Faults on "
        "demand: ~/cut_link, ~/stuck_coil, ~/second_blob, ~/lose_frames (std_srvs/SetBool), and the "
        "drop, delay and lost-frame flags.", LAB_PARAMS, lambda overrides: LabNode(overrides), argv,
        until=lambda node: node.finished, on_exit=_print_summary)


if __name__ == "__main__":
    sys.exit(main())
