"""Wall time of the paper's full evaluation (6 noise levels x 1000 trials) per policy; goal <= 5 min on 2 cores.

Runs ``abf_app.evaluation.evaluate`` exactly as ``abf-eval`` does (T* included; its first computation on a
world is reported apart, since it is cached afterwards) and writes bench/results/sde_eval_full.json with the
success rates, so the numbers behind the claim stay next to it.

    python bench/eval_full.py                          # passive and optimal-control on the retina
    python bench/eval_full.py --world toy-bifurcation --policies passive geodesic optimal-control
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from abf_app.evaluation import EvalConfig, evaluate
from abf_ros.benchmarking import describe_machine
from abf_ros.geometry.catalog import get_world
from policy_node.policies.optimal import OptimalControlPolicy

RESULTS = Path(__file__).resolve().parent / "results" / "sde_eval_full.json"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="retina", help="world spec (default: retina)")
    ap.add_argument("--policies", nargs="+", default=["passive", "optimal-control", "vracer"],
                    help="policies to evaluate (default: passive optimal-control vracer)")
    ap.add_argument("--trials", type=int, default=1000, help="trials per level (default: 1000)")
    ap.add_argument("--out", type=Path, default=RESULTS, help=f"JSON output (default: {RESULTS})")
    args = ap.parse_args(argv)
    flow = get_world(args.world)
    cfg = EvalConfig(trials=args.trials)
    t0 = time.perf_counter()
    OptimalControlPolicy(flow, swim_speed=cfg.swim_speed, progress=True)  # T*: computed once, then cached
    t_star_s = time.perf_counter() - t0
    out = {"benchmark": "sde_eval_full", "world": flow.name, "trials_per_level": cfg.trials,
           "noise_levels": list(cfg.noise_levels), "t_star_first_solve_s": t_star_s, "goal_s": 300.0,
           "machine": describe_machine(),
           "policies": {}}
    for spec in args.policies:
        t0 = time.perf_counter()
        res, _ = evaluate(flow, spec, cfg, progress=True)
        wall = time.perf_counter() - t0
        out["policies"][spec] = {"wall_s": wall, "goal_met": wall <= 300.0,
                                 "success_rate": {f"{e['noise_level']:g}": e["success_rate"] for e in res["levels"]},
                                 "mean_optimality_ratio": {f"{e['noise_level']:g}": e.get("optimality_ratio", {})
                                                           .get("mean") for e in res["levels"]}}
        print(json.dumps({spec: out["policies"][spec]}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"-> {args.out}")
    return out


if __name__ == "__main__":
    main()
