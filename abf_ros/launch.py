"""abf-run: the whole closed loop (sim, policy and field nodes plus the recorder), the composition root.

By default every node lives in this one process on one executor, which is deterministic and fastest; with
``--processes`` each node runs as its own process from its entry point, as on a lab machine where the simulator
is replaced by hardware. Either way the run is recorded to MCAP and the outcome printed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from abf_ros.errors import AbfError
from abf_ros.params import add_arguments, overrides_from_args, resolve
from abf_ros.recording.mcap_ros2 import recording_path
from field_node.config import FIELD_PARAMS
from policy_node.config import POLICY_PARAMS
from sim_node.config import SIM_PARAMS

SHARED = {"geometry"}
ALL_PARAMS = SIM_PARAMS + tuple(p for p in POLICY_PARAMS if p.name not in SHARED) + FIELD_PARAMS


RECORDED_POSE_SUBSCRIBERS = 3
"""The pose's subscribers when a run is recorded (policy, field and recorder nodes): the simulator starts only
once all three listen, or the recorder may miss the first poses (or, across processes, all of them)."""

RECORDER_AWAIT_PUBLISHERS_S = 30.0
"""Across processes, the longest the recorder waits to hear every node before it subscribes to the pose (and so
before the simulator starts): discovery takes seconds, a node that never comes should not stall the run."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="abf-run",
        description="Run the closed loop: sim_node publishes the ABF pose, policy_node picks a swimming direction, "
                    "field_node turns it into a rotating magnetic field, and the simulator swims the ABF along the "
                    "field's axis, until the target is reached or t_max passes. The run is recorded to MCAP. "
                    "With no arguments: one episode in the default retina network from its inlet, at the blood "
                    "noise level D_sim, lockstep, recorded under recordings/.")
    parser.add_argument("--processes", action="store_true",
                        help="Run each node as its own process (abf-sim, abf-policy, abf-field, abf-record)")
    parser.add_argument("--executor", choices=("events", "single"), default="events",
                        help="In-process executor: rclpy's experimental EventsExecutor (about 3x faster here; "
                             "single-threaded use only, which is how we use it) or the SingleThreadedExecutor "
                             "(default: events)")
    parser.add_argument("--no-record", dest="record", action="store_false", help="Do not write a recording")
    parser.add_argument("--output", default="", help="Recording file (default: recordings/<time>_<world>_"
                        "<policy>.mcap)")
    parser.add_argument("--output-dir", default="recordings",
                        help="Folder for automatically named recordings (default: recordings)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain id (default: $ROS_DOMAIN_ID or 42)")
    parser.add_argument("--quiet", action="store_true", help="Print only the final JSON summary")
    add_arguments(parser, ALL_PARAMS)
    return parser


def _split(values: dict) -> tuple[dict, dict, dict]:
    sim = {p.name: values[p.name] for p in SIM_PARAMS}
    pol = {p.name: values[p.name] for p in POLICY_PARAMS}
    fld = {p.name: values[p.name] for p in FIELD_PARAMS}
    return sim, pol, fld


def run_in_process(values: dict, output: Path | None, executor_kind: str = "events", flow=None) -> dict:
    """The loop in this process; returns the summary. Assumes configure_network() already ran."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    from abf_ros.ros.recorder_node import RecorderNode
    from abf_ros.ros.runtime import parameter_overrides, stop_requested
    from field_node.node import FieldNode
    from policy_node.node import PolicyNode
    from sim_node.node import SimNode

    sim_v, pol_v, fld_v = _split(values)
    if flow is None:
        from abf_ros.geometry.catalog import get_world

        flow = get_world(str(values["geometry"]))
    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = []
    summary: dict = {}
    try:
        if output is not None:
            rec = RecorderNode(parameter_overrides({"output": str(output), "world": sim_v["world"],
                                                    "policy": pol_v["policy"], "config_json": json.dumps(values)}),
                               context=context)
            nodes.append(rec)
            sim_v = {**sim_v, "min_subscribers": max(RECORDED_POSE_SUBSCRIBERS, int(sim_v["min_subscribers"]))}
        nodes.append(FieldNode(parameter_overrides(fld_v), context=context))
        nodes.append(PolicyNode(parameter_overrides(pol_v), flow=flow, context=context))
        sim = SimNode(parameter_overrides(sim_v), flow=flow, context=context)
        nodes.append(sim)
        if executor_kind == "events":
            from rclpy.experimental import EventsExecutor

            executor = EventsExecutor(context=context)
        else:
            executor = SingleThreadedExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        try:
            with stop_requested() as stop:
                while context.ok() and not sim.finished and not stop.is_set():
                    executor.spin_once(timeout_sec=0.1)
            if stop.is_set():
                sim.error = sim.error or "interrupted"
            _drain(executor, rec if output is not None else None, len(sim.loop.outcomes))
        except (KeyboardInterrupt, ExternalShutdownException):
            sim.error = sim.error or "interrupted"
        summary = {**sim.loop.summary(), "error": sim.error}
    finally:
        for n in reversed(nodes):
            n.destroy_node()  # the recorder closes its file here, after everything it heard
        context.try_shutdown()
    if output is not None:
        summary["recording"] = str(output)
    return summary


def _drain(executor, recorder, episodes_ended: int, timeout_s: float = 2.0) -> None:
    """Let the recorder hear the last messages (the final episode event) before the nodes go."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
        if recorder is None or recorder.outcome()["episodes"] >= episodes_ended:
            break
    for _ in range(5):  # best-effort samples still in flight
        executor.spin_once(timeout_sec=0.005)


def _flags(values: dict, names) -> list[str]:
    out = []
    for k in names:
        v = values[k]
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + k.replace("_", "-"))
        else:
            out += [flag, str(v)]
    return out


def run_processes(values: dict, output: Path | None) -> dict:
    """Each node as its own process, started from its module's entry point; returns the sim's summary."""
    sim_v, pol_v, fld_v = _split(values)
    py = sys.executable
    procs: list[subprocess.Popen] = []
    rec = None
    if output is not None:
        rec = subprocess.Popen([py, "-m", "abf_ros.ros.recorder_node", "--output", str(output), "--world",
                                str(sim_v["world"]), "--policy", str(pol_v["policy"]), "--config-json",
                                json.dumps(values), "--await-publishers-s", str(RECORDER_AWAIT_PUBLISHERS_S)],
                               stdout=subprocess.PIPE, text=True)
        sim_v = {**sim_v, "min_subscribers": max(RECORDED_POSE_SUBSCRIBERS, int(sim_v["min_subscribers"]))}
    procs.append(subprocess.Popen([py, "-m", "field_node.node", *_flags(fld_v, fld_v)]))
    procs.append(subprocess.Popen([py, "-m", "policy_node.node", *_flags(pol_v, pol_v)]))
    sim = subprocess.Popen([py, "-m", "sim_node.node", *_flags(sim_v, sim_v)], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = sim.communicate()
    except KeyboardInterrupt:
        sim.send_signal(signal.SIGINT)
        out, _ = sim.communicate()
    finally:
        for p in procs + ([rec] if rec else []):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10
        for p in procs + ([rec] if rec else []):
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
    lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
    if not lines:
        raise AbfError(f"abf-sim exited with code {sim.returncode} and no summary")
    result = json.loads(lines[-1])
    summary = {**result["summary"], "error": result["error"]}
    if rec is not None:
        summary["recording"] = str(output)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        values = resolve(ALL_PARAMS, overrides_from_args(args, ALL_PARAMS))
    except AbfError as e:
        parser.error(str(e))
    from abf_ros.ros.network import configure_network

    configure_network(args.domain_id)
    output = None
    if args.record:
        output = Path(args.output) if args.output else recording_path(args.output_dir, str(values["world"]),
                                                                      str(values["policy"]))
    if not args.quiet:
        print(f"abf-run: {values['world']} world in {values['geometry']}, policy {values['policy']}, "
              f"{values['episodes']} episode(s), {values['mode']}, ROS domain {os.environ['ROS_DOMAIN_ID']} "
              f"(localhost only)", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        summary = run_processes(values, output) if args.processes else run_in_process(values, output, args.executor)
    except AbfError as e:
        print(f"abf-run: error: {e}", file=sys.stderr)
        return 2
    summary["wall_time_s"] = round(time.perf_counter() - t0, 3)
    if not args.quiet:
        for o in summary["outcomes"]:
            print(f"episode {o['episode']}: {o['outcome']} after {o['elapsed_s'] * 1e3:.1f} ms of simulated time "
                  f"({o['steps']} control steps), {o['distance_to_target']:.1f} um from the target",
                  file=sys.stderr)
        if output is not None:
            print(f"recording: {output}", file=sys.stderr)
    print(json.dumps(summary))
    return 3 if summary.get("error") else 0


if __name__ == "__main__":
    sys.exit(main())
