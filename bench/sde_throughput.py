"""Env-steps per second of the batch SDE engine (one env-step = one walker advanced by one control step dt).

Goals (issue 4): >= 2e6 env-steps/s at batch >= 4096 on 2 CPU cores, >= 1e8 on one H100. On a machine shared
with other work the wall-clock rate undercounts, so the JSON also has env-steps per CPU-second of this process.
Measured for the on-device path (``SDEWorld.step_device``: what a trainer that keeps tensors on the device
sees), the host path (``SDEWorld.step``: numpy in, numpy out, as the evaluation and the ROS node use it) and, on
the CPU, the same batch on one thread as the in-process baseline. Walkers never finish (target_radius = 0, huge
T_max), so every step does the full work of 10 substeps. Also the per-step latency at N = 1 (the ROS node's case).

    python bench/sde_throughput.py                     # CPU
    python bench/sde_throughput.py --device cuda:0     # GPU: larger batches by default
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import warp as wp

from abf_ros import warp_init
from abf_ros.benchmarking import describe_machine
from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from sim_node.worlds.sde import SDEWorld

RESULTS = Path(__file__).resolve().parent / "results" / "sde_throughput.json"


def time_steps(step, seconds: float, synchronize) -> tuple[int, float, float]:
    """Steps run in about ``seconds``, the wall time and this process's CPU time, after one warm-up step."""
    step()
    synchronize()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        for _ in range(10):
            step()
        n += 10
        synchronize()
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            return n, elapsed, time.process_time() - c0


def measure(flow, device: str, batch: int, seconds: float, threads: int | None, host_path: bool) -> dict:
    prm = SDEParams(noise_D=0.1, target_radius=0.0, t_max=1e9)
    world = SDEWorld(flow, prm, num_walkers=batch, seed=0, device=device, threads=threads)
    rng = np.random.default_rng(0)
    world.reset(np.broadcast_to(flow.inlet, (batch, 3)))
    p = rng.normal(size=(batch, 3))
    p_dev = wp.array(p.astype(np.float32), dtype=wp.float32, device=device)
    world.step_device(p_dev)

    def sync():
        wp.synchronize_device(device)

    out = {"batch": batch, "threads": world.threads}
    n, dt, cpu = time_steps(lambda: world.step_device(), seconds, sync)
    out["device_path_env_steps_per_s"] = batch * n / dt
    out["device_path_us_per_step"] = 1e6 * dt / n
    # On a shared machine wall time undercounts; env-steps per CPU-second of this process does not.
    out["device_path_env_steps_per_cpu_s"] = batch * n / cpu
    if host_path:
        n, dt, _ = time_steps(lambda: world.step(p), seconds, sync)
        out["host_path_env_steps_per_s"] = batch * n / dt
        out["host_path_us_per_step"] = 1e6 * dt / n
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="toy-bifurcation",
                        help="world spec: toy-bifurcation (fits in cache), retina, or a saved .npz world")
    ap.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:0 (default: cpu)")
    ap.add_argument("--batch", type=int, nargs="+", default=None,
                    help="walker counts (default: 4096 16384 on cpu, 65536 1048576 4194304 on cuda)")
    ap.add_argument("--seconds", type=float, default=3.0, help="timing window per measurement (default: 3)")
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default: {RESULTS})")
    args = ap.parse_args(argv)
    warp_init.init(args.device)
    dev = wp.get_device(args.device)
    batches = args.batch or ([4096, 16384] if dev.is_cpu else [65536, 1 << 20, 1 << 22])
    if args.world.endswith(".npz"):
        from abf_ros.geometry.world import CapillaryFlow

        flow = CapillaryFlow.load(args.world)
    elif args.world == "toy-bifurcation":
        flow = bifurcation()
    else:
        from abf_ros.geometry.catalog import get_world

        flow = get_world(args.world)
    result = {"benchmark": "sde_throughput", "world": flow.name, "substeps": SDEParams().substeps,
              "machine": describe_machine(args.device), "runs": []}
    if dev.is_cpu:
        single = measure(flow, args.device, 1, args.seconds, 1, host_path=True)
        result["ros_node_n1_us_per_step"] = single["host_path_us_per_step"]
        print(f"N=1 (ROS node): {single['host_path_us_per_step']:.1f} us/step")
    for b in batches:
        run = measure(flow, args.device, b, args.seconds, None, host_path=True)
        if dev.is_cpu and run["threads"] > 1:
            base = measure(flow, args.device, b, args.seconds, 1, host_path=False)
            run["one_thread_env_steps_per_s"] = base["device_path_env_steps_per_s"]
            run["speedup_vs_one_thread"] = run["device_path_env_steps_per_s"] / base["device_path_env_steps_per_s"]
        result["runs"].append(run)
        print(json.dumps(run))
    goal = 2e6 if dev.is_cpu else 1e8
    best = max(r["device_path_env_steps_per_s"] for r in result["runs"])
    result["goal_env_steps_per_s"] = goal
    result["best_env_steps_per_s"] = best
    result["goal_met"] = bool(best >= goal)
    if dev.is_cpu:  # what the usable cores would give unshared: CPU-time rate times threads
        result["load_free_projection_env_steps_per_s"] = max(
            r["device_path_env_steps_per_cpu_s"] * r["threads"] for r in result["runs"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    path = args.out
    if args.out == RESULTS and not dev.is_cpu:  # keep the CPU record next to the GPU one
        path = args.out.with_name("sde_throughput_cuda.json")
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"best {best:.3g} env-steps/s (goal {goal:.0e}): {'met' if result['goal_met'] else 'NOT met'} -> {path}")
    return result


if __name__ == "__main__":
    main()
