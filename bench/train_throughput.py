"""Experiences and updates per second of ``abf-train`` (V-RACER on the batch SDE engine) on this machine.

Measured in one process, on one world, with the training configuration's network and replay:
  collect   act + SDE step + store, no learning (the baseline: what the environment side costs);
  update    one V-RACER mini-batch update on a full replay memory;
  sweep     one backward Retrace sweep over the whole replay memory;
  train     the training loop itself at the configured updates per experience (with its Retrace sweeps).
Ratios are against ``collect``. Runs nice'd where it can: the machines this runs on are shared.

    python -m bench.train_throughput                          # toy and retina worlds, 64 walkers
    python -m bench.train_throughput --world retina --updates-per-experience 1
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import torch

from abf_app.train import Trainer
from abf_ros.benchmarking import write_result
from policy_node.rl.config import VRacerConfig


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
    args = ap.parse_args(argv)
    try:
        os.nice(5)
    except OSError:
        pass
    runs = [measure(VRacerConfig(world=w, num_walkers=args.num_walkers, torch_threads=args.torch_threads,
                                 updates_per_experience=args.updates_per_experience, eval_interval=0),
                    args.seconds) for w in args.world]
    result = {"torch": torch.__version__, "load_average_at_end": os.getloadavg(), "runs": runs}
    path = write_result("train_throughput", result)
    print(json.dumps(result, indent=2))
    print(f"-> {path}")
    return result


if __name__ == "__main__":
    main()
