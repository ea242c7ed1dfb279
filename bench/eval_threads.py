"""Why abf-eval runs a learned policy's network on one torch thread: the same evaluation with 2 threads and with 1,
back to back in one process, beside ``--load`` V-RACER training runs on the toy world (a training run or a second
evaluation on a 2-core machine is what users have beside it).

    python bench/eval_threads.py                  # vracer, 10 D_sim, 500 trials, one training run beside it
    python bench/eval_threads.py --load 0 --out bench/results/eval_threads_idle.json   # the price of one thread

Writes bench/results/eval_threads.json: wall time per thread count, the ratio, and the success rates (equal: the
thread count changes nothing but time).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from abf_app.evaluation import EvalConfig, evaluate
from abf_ros.benchmarking import write_result
from abf_ros.geometry.catalog import get_world

LOAD_START_S = 15.0
"""Time the training runs get to load their world and start learning before the clock starts."""


def training_run(out: str) -> list[str]:
    """The load: a V-RACER training run on the toy world (what users run beside an evaluation)."""
    return [sys.executable, "-m", "abf_app.train", "--world", "toy-bifurcation", "--out", out, "--no-progress",
            "--eval-interval", "0", "--total-experiences", str(10**9)]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="vracer", help="a learned policy: vracer or a .pt file (default: vracer)")
    ap.add_argument("--world", default="retina", help="world spec (default: retina)")
    ap.add_argument("--level", type=float, default=10.0, help="noise level D / D_sim (default: 10)")
    ap.add_argument("--trials", type=int, default=500, help="trials (default: 500)")
    ap.add_argument("--load", type=int, default=1, help="training runs beside it (default: 1)")
    ap.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch thread counts (default: 2 1)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output (default: bench/results/eval_threads.json)")
    args = ap.parse_args(argv)
    flow = get_world(args.world)
    cfg = EvalConfig(noise_levels=(args.level,), trials=args.trials, optimality=False, trajectories=0)
    tmp = tempfile.TemporaryDirectory()
    busy = [subprocess.Popen(training_run(f"{tmp.name}/{k}"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for k in range(args.load)]
    time.sleep(LOAD_START_S if busy else 0.0)
    runs = {}
    try:
        for n in args.threads:
            torch.set_num_threads(n)
            t0 = time.perf_counter()
            res, _ = evaluate(flow, args.policy, cfg, progress=False)
            runs[str(n)] = {"wall_s": time.perf_counter() - t0, "success_rate": res["levels"][0]["success_rate"]}
            print(f"{n} torch threads: {runs[str(n)]['wall_s']:.1f} s, success {runs[str(n)]['success_rate']:.3f}",
                  flush=True)
    finally:
        for p in busy:
            p.kill()
            p.wait()
        tmp.cleanup()
    walls = [r["wall_s"] for r in runs.values()]
    out = {"policy": args.policy, "world": flow.name, "noise_level": args.level, "trials": args.trials,
           "load_processes": args.load, "runs": runs, "slowest_over_fastest": max(walls) / min(walls)}
    print(f"-> {write_result('eval_threads', out, args.out)}")
    return out


if __name__ == "__main__":
    main()
