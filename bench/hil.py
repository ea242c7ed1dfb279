"""Benchmark hardware in the loop (issue 22): the shipped policy through the emulated lab against the same seeds in
lockstep, and the time from a camera frame to the coil set points that answer it.

Written to bench/results/hil.json. For each noise level (``--noise``, multiples of D_sim), camera frame rate
(``--fps``) and added camera latency (``--latency-ms``), one ``abf-run --hil emulated`` run of ``--episodes``
episodes (lab, calibration, tracker, policy, field node and coil driver, each a process, in wall-clock time)
and one lockstep run in this process with the same seed, episodes (walker id = episode), noise and policy:

* ``success``: episodes reached in each, and how many episodes had the same outcome both ways;
* ``latency_ms``: a probe node in this process hears /camera/image, /field/command and /field/coils and stamps
  each message with the system clock as it arrives. A frame's answer is the /field/command stamped with the
  frame's capture stamp (tracker, policy and field node carry it by the contract); its set points are the first
  /field/coils heard at or after that answer (the field node publishes them in the same callback, so this is
  never early). Two figures, p50 and p99: ``from_frame``: from the frame reaching the stack (the probe hears it
  when the tracker does) to the set points: the stack's own share, the figure the target is for; and
  ``from_capture``: from the capture stamp (mid-exposure) to the set points, which adds half the exposure
  (5 ms), the render and the added latency; and ``frame_to_command``: to the answer on /field/command alone,
  which bounds what the probe's pairing with /field/coils adds (at most one 5 ms coil_rate tick). Not included
  in any: the coil driver sends the newest set points on its own tick (``HIL_COIL_RATE_HZ``, 200/s), up to 5 ms
  later.

Trials are cut to fit the issue's machine: the default (8 episodes per condition at
D_sim, 4 at 10 D_sim, t_max 200 time units = 10 s of wall time per episode) took 396 s (6.6 min) on two
shared cores, so a success rate here is good to about 1/8; the JSON records the counts.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

from abf_app.hil import HIL_FAULT_TIME_S
from abf_ros.benchmarking import write_result

#: Wall seconds an episode may wait for the field: the stack's start-up (about 8 s on two loaded cores) for the
#: first; a later one waits only if the coil driver latched, which this run then records as aborted.
START_TIMEOUT_S = 25.0


def _stamp_ns(cdr: bytes) -> int:
    """header.stamp of a serialized message whose first field is a std_msgs/Header (after the 4-byte CDR
    encapsulation), read without deserialising a camera frame."""
    sec, nanosec = struct.unpack_from("<iI", cdr, 4)
    return sec * 1_000_000_000 + nanosec


class Probe:
    """Arrival times on the system clock of frames, field commands and coil set points, in a thread of its own."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from abf_interfaces.msg import CoilState, RotatingField
        from sensor_msgs.msg import Image

        from abf_ros.ros.qos import profile
        from abf_ros.ros.runtime import init_context
        from msgs_schema import contract

        self.frames: dict[int, int] = {}
        self.commands: dict[int, int] = {}
        self.coils: list[int] = []
        self.context = rclpy.Context()
        init_context(self.context, domain_id=domain)
        self.node = rclpy.create_node("bench_hil_probe", context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        for msg, topic, store in ((Image, contract.CAMERA, self.frames), (RotatingField, contract.COMMAND,
                                                                          self.commands)):
            self.node.create_subscription(msg, topic.name, lambda cdr, s=store: s.setdefault(
                _stamp_ns(cdr), time.time_ns()), profile(topic.qos), raw=True)
        self.node.create_subscription(CoilState, contract.COILS.name, lambda _cdr: self.coils.append(time.time_ns()),
                                      profile(contract.COILS.qos), raw=True)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> dict:
        self._stop.set()
        self._thread.join()
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
        coils = np.array(self.coils, dtype=np.int64)
        to_command, from_frame, from_capture = [], [], []
        for stamp, t_frame in self.frames.items():
            t_cmd = self.commands.get(stamp)
            if t_cmd is None:
                continue
            k = int(np.searchsorted(coils, t_cmd))
            if k == coils.size:
                continue
            to_command.append((t_cmd - t_frame) / 1e6)
            from_frame.append((coils[k] - t_frame) / 1e6)
            from_capture.append((coils[k] - stamp) / 1e6)
        return {"frames_heard": len(self.frames), "frames_answered": len(from_frame),
                "frame_to_command": _percentiles(to_command), "from_frame": _percentiles(from_frame),
                "from_capture": _percentiles(from_capture)}


def _percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(ms)
    return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3)}


def _values(policy: str, seed: int, episodes: int, noise_d: float, t_max: float) -> dict:
    from abf_app.launch import ALL_PARAMS
    from abf_ros.params import resolve

    return resolve(ALL_PARAMS, {"geometry": "toy-bifurcation", "policy": policy, "seed": seed, "episodes": episodes,
                                "sde.noise_D": noise_d, "sde.t_max": t_max, "answer_timeout": 20.0})


def lockstep(values: dict) -> list[str]:
    from abf_app.launch import run_in_process
    from abf_ros import interrupt
    from abf_ros.geometry.toy import bifurcation

    summary = run_in_process(values, None, flow=bifurcation())
    interrupt.reset()
    return [o["outcome"] for o in summary["outcomes"]]


def hil(values: dict, fps: float, latency_s: float, domain: int, fault_time_s: float) -> tuple[dict, dict]:
    """One emulated-lab run; (its summary, the probe's latencies)."""
    from abf_app.hil import run_hil
    from abf_app.launch import LAB_FLAGS
    from abf_ros import interrupt
    from abf_ros.params import resolve

    lab = {k[len("lab."):]: v for k, v in resolve(LAB_FLAGS, {
        "lab.fps": fps, "lab.camera_latency": latency_s, "lab.sde.t_max": values["sde.t_max"],
        "lab.start_timeout": START_TIMEOUT_S}).items()}
    probe = Probe(domain)
    try:
        t0 = time.perf_counter()
        summary = run_hil(values, lab, None, fault_time_s=fault_time_s)
        summary["wall_s"] = round(time.perf_counter() - t0, 1)
    finally:
        latency = probe.close()
    interrupt.reset()
    return summary, latency


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="vracer", help="policy (default: the learned one shipped for the toy "
                        "network)")
    parser.add_argument("--noise", type=float, nargs="*", default=[1.0, 10.0], help="noise levels, multiples of D_sim")
    parser.add_argument("--episodes", type=int, nargs="*", default=[8, 4],
                        help="episodes per condition at each noise level (one value for all, or one per level)")
    parser.add_argument("--fps", type=float, nargs="*", default=[30.0, 100.0], help="camera frame rates")
    parser.add_argument("--latency-ms", type=float, nargs="*", default=[0.0, 20.0, 50.0],
                        help="camera latency added by the emulated lab, ms")
    parser.add_argument("--t-max", type=float, default=200.0, help="episode time limit, simulation time units "
                        "(x 0.05 wall s in the lab), both ways")
    parser.add_argument("--fault-time", type=float, default=HIL_FAULT_TIME_S, help="the coil driver's fault "
                        "window, s (default: abf-run --hil's); a trip latches and the run's later episodes abort")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="result JSON (default bench/results/hil.json)")
    args = parser.parse_args(argv)
    episodes = args.episodes if len(args.episodes) == len(args.noise) else args.episodes[:1] * len(args.noise)
    from abf_ros.ros.network import configure_network
    from abf_ros.units import D_SIM

    domain = configure_network(int(os.environ.get("ROS_DOMAIN_ID", "89")))
    t_start = time.perf_counter()
    rows = []
    for level, n in zip(args.noise, episodes, strict=True):
        values = _values(args.policy, args.seed, n, level * D_SIM, args.t_max)
        reference = lockstep(values)
        for fps in args.fps:
            for latency_ms in args.latency_ms:
                summary, latency = hil(values, fps, latency_ms / 1e3, domain, args.fault_time)
                if str(summary["error"]).startswith("interrupted"):
                    print(f"bench/hil.py: {summary['error']}", file=sys.stderr)
                    return 130
                outcomes = [o["outcome"] for o in summary["outcomes"]]
                row = {"noise_D_sim": level, "fps": fps, "latency_ms": latency_ms, "episodes": n,
                       "hil_reached": outcomes.count("reached"), "lockstep_reached": reference.count("reached"),
                       "same_outcome": sum(a == b for a, b in zip(outcomes, reference, strict=False)),
                       "hil_outcomes": outcomes, "lockstep_outcomes": reference, "error": summary["error"],
                       "frames": summary.get("frames"), "wall_s": summary["wall_s"], "latency_ms_e2e": latency}
                rows.append(row)
                print(json.dumps(row), flush=True)
    result = {"policy": args.policy, "geometry": "toy-bifurcation", "seed": args.seed, "t_max": args.t_max,
              "coil_fault_time_s": args.fault_time,
              "trials_note": "episodes per condition cut to fit about 10 minutes on two shared cores: each success "
                             "rate is good to about 1 / episodes", "total_wall_s": round(time.perf_counter() -
                                                                                         t_start, 1),
              "load_average_at_end": list(os.getloadavg()), "rows": rows}
    path = write_result("hil", result, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
