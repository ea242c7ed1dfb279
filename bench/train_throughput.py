"""Experiences and updates per second of ``abf-train`` (V-RACER on the batch SDE engine) on this machine.

Measured in one process, on one world, with the training configuration's network and replay:
  collect   act + SDE step + store, no learning (the baseline: what the environment side costs);
  update    one V-RACER mini-batch update on a full replay memory;
  sweep     one backward Retrace sweep over the whole replay memory;
  train     the training loop itself at the configured updates per experience (with its Retrace sweeps).
Ratios are against ``collect``. Runs nice'd where it can: the machines this runs on are shared.

With ``--recipe`` it measures the shipped retina recipe instead (policy_node/data/retina-vracer-stage1.json for
3.5M experiences, then retina-vracer.json for the 1.75M after which its best policy was found): where a control
step's time goes (act, SDE step, store, updates, sweeps), the training rate with the SDE beside the learner
(2 threads) and after it (1), one evaluation, and the wall time projected to each stage's budget from these
rates. ``--baseline-tree`` loads another checkout's trainer and learner (abf_app/train.py and
policy_node/rl/vracer.py; everything else from this tree) and alternates it with this one in the same process,
so a change of the machine's load falls on both alike.

    python -m bench.train_throughput                          # toy and retina worlds, 64 walkers
    python -m bench.train_throughput --world retina --updates-per-experience 1
    python -m bench.train_throughput --recipe --baseline-tree /path/to/main --rounds 5
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from abf_app.train import Trainer, config_from_args
from abf_ros.benchmarking import write_result
from policy_node.rl.config import VRacerConfig

ROOT = Path(__file__).resolve().parents[1]
RECIPE = (("policy_node/data/retina-vracer-stage1.json", 3_500_000),
          ("policy_node/data/retina-vracer.json", 1_750_000))
"""The shipped retina recipe: (configuration, experiences to the shipped policy) per stage (policy_node/data/README)."""


def rate(fn, seconds: float) -> tuple[int, float]:
    """Calls of fn in about ``seconds`` and the elapsed time (after one warm-up call)."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n, time.perf_counter() - t0


def measure(cfg: VRacerConfig, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, tmp)
        memory = trainer.agent.memory
        n, dt = rate(lambda: trainer.step(learn=False), seconds)
        collect = n * cfg.num_walkers / dt
        while memory.filled < memory.rows:  # a full replay, as in a long run
            trainer.step(learn=False)
        trainer.agent.refresh_targets(trainer.x)
        n, dt = rate(trainer.agent.update, seconds)
        update = n / dt
        n, dt = rate(lambda: trainer.agent.refresh_targets(trainer.x), seconds)
        sweep_s = dt / n
        e0, u0, t0 = trainer.experiences, trainer.agent.updates, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            trainer.step()
        dt = time.perf_counter() - t0
        train = {"experiences_per_second": (trainer.experiences - e0) / dt,
                 "updates_per_second": (trainer.agent.updates - u0) / dt}
    out = {"world": trainer.flow.name, "num_walkers": cfg.num_walkers, "batch_size": cfg.batch_size,
           "hidden": list(cfg.hidden), "replay_size": memory.rows * memory.walkers, "torch_threads": cfg.torch_threads,
           "load_average": os.getloadavg(), "collect_experiences_per_second": collect,
           "update_updates_per_second": update, "retrace_sweep_seconds": sweep_s,
           "train_updates_per_experience": cfg.updates_per_experience, "train": train,
           "train_vs_collect": train["experiences_per_second"] / collect,
           "paper_run_hours_at_one_update_per_experience": 5e6 / update / 3600.0}
    print(json.dumps(out))
    return out


# -- the shipped recipe ----------------------------------------------------------------------------------------
def baseline_trainer(tree: Path) -> type:
    """The Trainer class of another checkout, with that checkout's learner (the rest comes from this tree)."""
    modules = {}
    for name, rel in (("baseline_vracer", "policy_node/rl/vracer.py"), ("baseline_train", "abf_app/train.py")):
        spec = importlib.util.spec_from_file_location(name, tree / rel)
        if spec is None or not (tree / rel).is_file():
            raise SystemExit(f"train_throughput: --baseline-tree {tree} has no {rel}")
        modules[name] = importlib.util.module_from_spec(spec)
        sys.modules[name] = modules[name]
        spec.loader.exec_module(modules[name])
    modules["baseline_train"].VRacer = modules["baseline_vracer"].VRacer
    return modules["baseline_train"].Trainer


def per_call(fn, calls: int) -> float:
    """Median seconds per call of fn over five windows of ``calls`` calls."""
    fn()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def step_parts(trainer) -> dict[str, float]:
    """Milliseconds per call of each part of a control step: act, SDE step, the rest of a step without learning
    (store and episode bookkeeping), one update, one Retrace sweep."""
    agent, world = trainer.agent, trainer.world
    a = agent.act(trainer.x)[0]
    walkers = world.state()  # bare SDE steps end episodes the trainer would not restart: put the walkers back
    sde_ms = 1e3 * per_call(lambda: world.step(a), 10)
    world.load_state(walkers)
    parts = {"act_ms": 1e3 * per_call(lambda: agent.act(trainer.x), 20), "sde_step_ms": sde_ms,
             "update_ms": 1e3 * per_call(agent.update, 50),
             "retrace_sweep_ms": 1e3 * per_call(lambda: agent.refresh_targets(trainer.x), 1)}
    parts["store_ms"] = 1e3 * per_call(lambda: trainer.step(learn=False), 10) - parts["act_ms"] - parts["sde_step_ms"]
    return parts


def measure_stage(path: str, budget: int, rounds: int, steps: int, baseline: type | None, tmp: Path) -> dict:
    """One recipe stage: the step's parts, the training rate of each variant (alternating), one evaluation."""
    _, cfg = config_from_args(["--config", str(ROOT / path)])
    variants = {"two_threads": lambda out: Trainer(cfg, out, threads=2),
                "one_thread": lambda out: Trainer(cfg, out, threads=1)}
    if baseline is not None:
        variants["baseline"] = lambda out: baseline(cfg, out)
    trainers = {}
    for name, make in variants.items():
        trainer = make(tmp / f"{Path(path).stem}-{name}")
        memory = trainer.agent.memory
        while memory.filled < memory.rows:  # a full replay, as in a long run (the update's cost is the same
            trainer.step(learn=False)      # whatever the experiences)
        trainers[name] = trainer
    # The parts of a control step, this tree's learner and the baseline's alternately (medians over rounds).
    timed = {"this": trainers["one_thread"]} | ({"baseline": trainers["baseline"]} if baseline is not None else {})
    samples: dict[str, list[dict]] = {k: [] for k in timed}
    for _ in range(rounds):
        for name, trainer in timed.items():
            samples[name].append(step_parts(trainer))
    parts = {name: {k: statistics.median(p[k] for p in runs) for k in runs[0]} for name, runs in samples.items()}
    per_step = cfg.num_walkers * cfg.updates_per_experience
    for p in parts.values():
        ms = {"act": p["act_ms"], "sde_step": p["sde_step_ms"], "store": p["store_ms"],
              "updates": per_step * p["update_ms"],
              "retrace_sweeps": per_step / cfg.retrace_interval * p["retrace_sweep_ms"]}
        p["share_of_a_sequential_step"] = {k: v / sum(ms.values()) for k, v in ms.items()}
    parts["updates_per_step"] = per_step
    parts["sweeps_per_step"] = per_step / cfg.retrace_interval

    wall: dict[str, list[float]] = {k: [] for k in trainers}
    cpu: dict[str, list[float]] = {k: [] for k in trainers}
    for r in range(rounds):
        for name, tr in trainers.items():
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(steps):
                tr.step()
            wall[name].append(steps * cfg.num_walkers / (time.perf_counter() - t0))
            cpu[name].append((time.process_time() - c0) / (steps * cfg.num_walkers))
        print(f"{Path(path).name} round {r}: " + ", ".join(f"{k} {v[-1]:.0f} exp/s" for k, v in wall.items())
              + f", load {os.getloadavg()[0]:.1f}", flush=True)
    t0 = time.perf_counter()
    trainers["two_threads"].evaluate()
    evaluation_s = time.perf_counter() - t0
    evaluations = budget // cfg.eval_interval if cfg.eval_interval else 0
    variants_out = {}
    for name in trainers:
        experiences_per_s = statistics.median(wall[name])
        variants_out[name] = {
            "experiences_per_second": experiences_per_s, "steps_per_second": experiences_per_s / cfg.num_walkers,
            "updates_per_second": experiences_per_s * cfg.updates_per_experience,
            "cpu_seconds_per_million_experiences": 1e6 * statistics.median(cpu[name]),
            "projected_wall_minutes": (budget / experiences_per_s + evaluations * evaluation_s) / 60.0}
    return {"config": path, "budget_experiences": budget, "num_walkers": cfg.num_walkers,
            "batch_size": cfg.batch_size, "updates_per_experience": cfg.updates_per_experience,
            "replay_size": cfg.replay_size, "eval_walkers": cfg.eval_walkers, "evaluations": evaluations,
            "evaluation_seconds": evaluation_s, "parts": parts, "variants": variants_out,
            "load_average": os.getloadavg()}


def measure_recipe(rounds: int, steps: int, baseline_tree: Path | None) -> dict:
    baseline = baseline_trainer(baseline_tree) if baseline_tree is not None else None
    with tempfile.TemporaryDirectory() as tmp:
        stages = [measure_stage(path, budget, rounds, steps, baseline, Path(tmp)) for path, budget in RECIPE]
    total = {name: sum(s["variants"][name]["projected_wall_minutes"] for s in stages) for name in stages[0]["variants"]}
    out = {"stages": stages, "projected_recipe_wall_minutes": total}
    if baseline is not None:
        out["speedup_vs_baseline"] = {name: total["baseline"] / minutes for name, minutes in total.items()}
        out["baseline_tree"] = str(baseline_tree)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", nargs="+", default=["toy-bifurcation", "retina"],
                    help="catalog names or .npz paths (default: toy-bifurcation retina)")
    ap.add_argument("--num-walkers", type=int, default=64, help="parallel walkers (default: 64)")
    ap.add_argument("--updates-per-experience", type=float, default=0.5,
                    help="updates per experience of the 'train' measurement (paper: 1; default: 0.5, the shipped "
                         "retina run's)")
    ap.add_argument("--torch-threads", type=int, default=1, help="torch threads (default: 1)")
    ap.add_argument("--seconds", type=float, default=5.0, help="timing window per measurement (default: 5)")
    ap.add_argument("--recipe", action="store_true",
                    help="measure the shipped retina recipe's two stages instead of --world (see above)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="with --recipe: alternating timing rounds per variant and stage (default: 3)")
    ap.add_argument("--steps", type=int, default=100,
                    help="with --recipe: control steps of every walker per round (default: 100)")
    ap.add_argument("--baseline-tree", type=Path, default=None,
                    help="with --recipe: another checkout whose trainer to time beside this one's")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON output (default: bench/results/train_throughput.json, or train_recipe.json with "
                         "--recipe)")
    args = ap.parse_args(argv)
    try:
        os.nice(5)
    except OSError:
        pass
    if args.recipe:
        result = {"torch": torch.__version__, "recipe": measure_recipe(args.rounds, args.steps, args.baseline_tree),
                  "load_average_at_end": os.getloadavg()}
        path = write_result("train_recipe", result, args.out)
    else:
        runs = [measure(VRacerConfig(world=w, num_walkers=args.num_walkers, torch_threads=args.torch_threads,
                                     updates_per_experience=args.updates_per_experience, eval_interval=0),
                        args.seconds) for w in args.world]
        result = {"torch": torch.__version__, "load_average_at_end": os.getloadavg(), "runs": runs}
        path = write_result("train_throughput", result, args.out)
    print(json.dumps(result, indent=2))
    print(f"-> {path}")
    return result


if __name__ == "__main__":
    main()
