"""Benchmark the ROS loop: lockstep control steps per second in one process, recording overhead, and the
cross-process round trip from a pose to the field command that answers it.

Targets (issue 2): >= 1,000 control steps/s with all three nodes in one process; p99 <= 2 ms across processes;
recording overhead <= 5% of loop time. Writes bench/results/loop_rate.json.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from abf_ros.benchmarking import write_result


def loop_rate(executor: str, record: bool, episodes: int, tmp: str) -> dict:

    from abf_app.launch import ALL_PARAMS, run_in_process
    from abf_ros.geometry.toy import bifurcation
    from abf_ros.params import resolve

    values = resolve(ALL_PARAMS, {"geometry": "toy-bifurcation", "policy": "greedy", "episodes": episodes})
    t0 = time.perf_counter()
    summary = run_in_process(values, Path(tmp) / f"bench-{executor}.mcap" if record else None, executor,
                             flow=bifurcation())
    wall = time.perf_counter() - t0
    steps = sum(o["steps"] for o in summary["outcomes"])
    return {"executor": executor, "record": record, "steps": steps, "wall_s": wall, "steps_per_s": steps / wall}


def round_trip(n: int) -> dict:
    """Pose out from this process, command back from policy and field node processes; RTT per pose. Each pose
    goes out after its /clock, as the simulator sends them (a node on sim time refuses stamps before its clock)."""
    import rclpy
    from abf_interfaces.msg import RotatingField
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rosgraph_msgs.msg import Clock

    from abf_ros.ros import convert
    from abf_ros.ros.qos import profile
    from msgs_schema import contract

    py = sys.executable
    procs = [subprocess.Popen([py, "-m", "policy_node.node", "--policy", "greedy", "--geometry", "toy-bifurcation"]),
             subprocess.Popen([py, "-m", "field_node.node"])]
    rclpy.init()
    node = rclpy.create_node("bench_probe")
    pub = node.create_publisher(PoseStamped, contract.POSE.name, profile(contract.POSE.qos))
    clock = node.create_publisher(Clock, contract.CLOCK.name, profile(contract.CLOCK.qos))
    got: dict[int, float] = {}
    node.create_subscription(RotatingField, contract.COMMAND.name,
                             lambda m: got.setdefault(convert.time_ns(m.header.stamp), time.perf_counter()),
                             profile(contract.COMMAND.qos))
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    x = np.array([8e-6, 40e-6, 12e-6])
    q = np.array([0, 0, 0, 1.0])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and 1 not in got:  # wait until the whole chain answers
            clock.publish(convert.clock_msg(1))
            pub.publish(convert.pose_msg(x, q, 1))
            ex.spin_once(timeout_sec=0.2)
        if 1 not in got:
            raise SystemExit("loop_rate: the policy and field node processes never answered a pose (60 s)")
        rtts = []
        for k in range(2, n + 2):
            t0 = time.perf_counter()
            clock.publish(convert.clock_msg(k))
            pub.publish(convert.pose_msg(x, q, k))
            while k not in got:
                ex.spin_once(timeout_sec=1.0)
                if time.perf_counter() - t0 > 10.0:
                    raise SystemExit(f"loop_rate: no command answered the pose stamped {k} ns within 10 s")
            rtts.append((got[k] - t0) * 1e3)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        for p in procs:
            p.send_signal(2)
            p.wait(timeout=10)
    r = np.array(rtts)
    return {"round_trips": n, "median_ms": float(np.median(r)), "p99_ms": float(np.percentile(r, 99)),
            "max_ms": float(r.max())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per loop-rate run (about 600 steps each)")
    parser.add_argument("--round-trips", type=int, default=2000, help="poses sent for the latency measurement")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the four loop runs, alternated so that a "
                        "slow spell of a shared machine meets every configuration; each is reported by its median")
    parser.add_argument("--tmp", default="/tmp", help="where the benchmark's recordings go")
    parser.add_argument("--only-latency", action="store_true", help="measure the cross-process round trip only")
    args = parser.parse_args(argv)
    from abf_ros.ros.network import configure_network

    configure_network(int(os.environ.get("ROS_DOMAIN_ID", "91")))
    if args.only_latency:
        print(round_trip(args.round_trips))
        return 0
    configs = [(ex, rec) for ex in ("events", "single") for rec in (False, True)]
    rounds = [[loop_rate(ex, rec, args.episodes, args.tmp) for ex, rec in configs] for _ in range(args.rounds)]
    runs = []
    for i, (ex, rec) in enumerate(configs):
        rates = [r[i]["steps_per_s"] for r in rounds]
        runs.append({"executor": ex, "record": rec, "steps": rounds[0][i]["steps"], "rounds_steps_per_s": rates,
                     "steps_per_s": float(np.median(rates))})
    # per round, recording against no recording right beside it; the median of those ratios
    overhead = {ex: float(np.median([a["steps_per_s"] / b["steps_per_s"] - 1.0
                                     for r in rounds for a, b in [(r[configs.index((ex, False))],
                                                                   r[configs.index((ex, True))])]]))
                for ex in ("events", "single")}
    rtt = round_trip(args.round_trips)
    path = write_result("loop_rate", {"loop": runs, "recording_overhead": overhead, "cross_process": rtt,
                                      "targets": {"steps_per_s": 1000, "p99_ms": 2.0, "recording_overhead": 0.05}})
    for r in runs:
        print(f"{r['executor']:>6} record={r['record']!s:5} {r['steps_per_s']:8.0f} steps/s (median of "
              f"{', '.join(f'{v:.0f}' for v in r['rounds_steps_per_s'])})")
    print(f"recording overhead: {overhead}")
    print(f"cross-process pose->command RTT: median {rtt['median_ms']:.3f} ms, p99 {rtt['p99_ms']:.3f} ms")
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
