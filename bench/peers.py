"""Peer benchmark: stable-baselines3 SAC and PPO against V-RACER, the same world, experience budget and noise.

Each method trains from scratch on the same reduced-order SDE (the registered Gymnasium env
``abf_ros/SDENavigation-v0`` for SB3, ``abf_app.train.Trainer`` for V-RACER): the same world, the paper's reward,
start distribution, U, C, delta and T_max, the same noise D and control step dt, and the same budget of env steps
(experiences; SB3's PPO collects whole rollouts, so each method's actual count is recorded). Then each
deterministic policy (SAC's and PPO's mean action, V-RACER's mu(s)) runs abf-eval's trials from the inlet on
evaluation seeds disjoint from training (``abf_app.evaluation.evaluate``: success rate with its Wilson interval,
time to target and T/T* per noise level), beside passive tracers. Writes bench/results/peers.json (machine,
budget, settings, wall and CPU time of each method's training, evaluation time, the success table) and
peers.png (success against noise).

Settings shared by all: D = 0.1 (the paper's training noise), dt = 1 (the retina recipe's training step; at the
paper's 0.1 the same swim takes ten times as many steps), discount 0.99 per step (SB3's default; the retina
recipe's for V-RACER at dt = 1), two hidden layers of 64 (V-RACER's network; SB3's SAC default of 256 runs 2.5x
slower here), one gradient update per experience for the off-policy methods (SAC's default and the paper's for
V-RACER). SB3 sees the position rescaled to [-1, 1] over the grid,
the normalisation V-RACER does inside its network. Everything else is each library's default. Evaluation acts
every 0.1 time units, as abf-eval does.

    python bench/peers.py                                        # toy-bifurcation, 50k env steps each
    python bench/peers.py --geometry retina --budget 1000000 --out bench/results/peers_retina.json   # hours
    python bench/peers.py --budget 300 --trials 16 --levels 1 --out /tmp/peers.json                  # smoke run

Needs the optional extra ``peers`` (stable-baselines3) for sac and ppo; ``--methods vracer`` runs without it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from abf_app.evaluation import EvalConfig, evaluate, plot_success
from abf_app.train import Trainer
from abf_ros.benchmarking import RESULTS, write_result
from abf_ros.cli import Parser, add_geometry_argument, fail
from abf_ros.errors import AbfError
from abf_ros.geometry.catalog import get_world
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from abf_ros.units import D_SIM
from policy_node.rl.config import VRacerConfig

METHODS = ("vracer", "sac", "ppo")
HIDDEN = (64, 64)
"""Hidden layer widths of every method's networks (V-RACER's default)."""


def train_vracer(flow: CapillaryFlow, world: str, args: argparse.Namespace) -> tuple:
    """V-RACER through abf-train's Trainer, on the paper's defaults but for the shared settings."""
    cfg = VRacerConfig(world=world, noise_D=args.noise_D, dt=args.dt, gamma=args.gamma, hidden=HIDDEN,
                       num_walkers=args.walkers, total_experiences=args.budget, seed=args.seed, eval_interval=0,
                       checkpoint_interval=max(args.budget, 1), log_interval=max(args.budget // 20, 1))
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, tmp, flow=flow)
        clock = _Clock()
        trainer.run(progress=False)
        seconds = clock.read()
    net = trainer.agent.net

    @torch.no_grad()
    def act(x: np.ndarray) -> np.ndarray:
        return net(torch.as_tensor(x, dtype=torch.float32))[1].numpy()

    info = {"library": "abf_app.train (this project)", "env_steps": trainer.experiences,
            "updates": trainer.agent.updates, "episodes": trainer.episodes, **seconds,
            "settings": cfg.to_dict()}
    return act, info


def train_sb3(method: str, flow: CapillaryFlow, params: SDEParams, args: argparse.Namespace) -> tuple:
    """SB3's SAC or PPO on the registered single env, their defaults but for the shared settings."""
    import gymnasium as gym
    import stable_baselines3 as sb3

    from sim_node.worlds.gym_env import ENV_ID

    one = np.ones(3, dtype=np.float32)
    env = gym.wrappers.RescaleObservation(gym.make(ENV_ID, world=flow, params=params, seed=args.seed), -one, one)
    rescale = env.func
    net = {"net_arch": list(HIDDEN)}
    if method == "sac":
        model = sb3.SAC("MlpPolicy", env, gamma=args.gamma, policy_kwargs=net, seed=args.seed, device="cpu")
    else:  # whole rollouts of n_steps: a smaller budget than SB3's default 2048 shortens them
        n_steps = min(2048, args.budget)
        model = sb3.PPO("MlpPolicy", env, gamma=args.gamma, n_steps=n_steps, batch_size=min(64, n_steps),
                        policy_kwargs=net, seed=args.seed, device="cpu")
    clock = _Clock()
    model.learn(total_timesteps=args.budget)
    seconds = clock.read()

    @torch.no_grad()
    def act(x: np.ndarray) -> np.ndarray:  # model.predict's path without its per-call checks (10x faster here)
        a = model.policy._predict(torch.as_tensor(rescale(x), dtype=torch.float32), deterministic=True)
        return np.clip(a.numpy(), -1.0, 1.0)

    # SB3 counts PPO's epochs; each is ceil(rollout / batch) mini-batch steps.
    steps_per_count = 1 if method == "sac" else -(-model.n_steps // model.batch_size)
    info = {"library": f"stable-baselines3 {sb3.__version__}", "env_steps": int(model.num_timesteps),
            "updates": int(model._n_updates) * steps_per_count, **seconds,
            "settings": {k: _plain(getattr(model, k)) for k in SB3_SETTINGS[method]}
            | {"net_arch": list(HIDDEN), "observation": "position rescaled to [-1, 1] over the grid"}}
    return act, info


class _Clock:
    """Wall and CPU time of this process since construction: on a shared machine the CPU time is the steadier one
    (the wall time also counts the other processes' turns)."""

    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def read(self) -> dict:
        return {"train_seconds": time.perf_counter() - self.wall, "train_cpu_seconds": time.process_time() - self.cpu}


SB3_SETTINGS = {
    "sac": ("learning_rate", "gamma", "batch_size", "buffer_size", "learning_starts", "tau", "train_freq",
            "gradient_steps", "ent_coef", "target_entropy"),
    "ppo": ("learning_rate", "gamma", "n_steps", "batch_size", "n_epochs", "gae_lambda", "clip_range", "ent_coef",
            "vf_coef", "max_grad_norm"),
}
"""The hyper-parameters recorded for each SB3 method (SB3's defaults but for gamma, net_arch and PPO's n_steps)."""


def _plain(value):
    """A hyper-parameter as JSON: numbers and strings as they are, schedules and tuples by their repr."""
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    if isinstance(value, np.generic):
        return value.item()
    if callable(value):  # SB3 turns a constant learning rate or clip range into a schedule
        return float(value(1.0))
    return repr(value)


def table(results: dict) -> list[dict]:
    """One row per method: success rate and mean time to target per noise level, and the wall times."""
    rows = []
    for name, r in results.items():
        e = r["evaluation"]
        rows.append({"method": name, "env_steps": r.get("env_steps"), "train_seconds": r.get("train_seconds"),
                     "train_cpu_seconds": r.get("train_cpu_seconds"),
                     "eval_seconds": e["seconds"]["total"],
                     "success_rate": {f"{lv['noise_level']:g}": lv["success_rate"] for lv in e["levels"]},
                     "time_to_target": {f"{lv['noise_level']:g}": lv["time_to_target"]["mean"]
                                        for lv in e["levels"]}})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = Parser(prog="bench/peers.py", description=__doc__.split("\n\n")[0],
                epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    add_geometry_argument(ap, default="toy-bifurcation",
                          help="network: toy-bifurcation, retina-small, retina or a saved .npz (default: %(default)s)")
    ap.add_argument("--budget", type=int, default=50_000, help="env steps (experiences) per method")
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS), help="which methods train")
    ap.add_argument("--noise-D", type=float, default=0.1, help="training noise D of eq. sde:rl (paper: 0.1)")
    ap.add_argument("--dt", type=float, default=1.0, help="training control step, time units (default: 1)")
    ap.add_argument("--gamma", type=float, default=0.99, help="discount per control step, every method")
    ap.add_argument("--walkers", type=int, default=64, help="V-RACER's parallel swimmers (its experiences count "
                    "toward the same budget)")
    ap.add_argument("--seed", type=int, default=0, help="training seed of every method (default: 0)")
    ap.add_argument("--trials", type=int, default=1000, help="evaluation episodes per noise level")
    ap.add_argument("--levels", type=float, nargs="+", default=list(EvalConfig().noise_levels), metavar="D",
                    help="evaluation noise levels D / D_sim")
    ap.add_argument("--eval-seed", type=int, default=0, help="abf-eval's evaluation seed (default: 0)")
    ap.add_argument("--eval-t-max", type=float, default=SDEParams().t_max,
                    help="evaluation episodes' T_max (the paper's by default; shorter for a smoke run)")
    ap.add_argument("--out", type=Path, default=RESULTS / "peers.json",
                    help="the JSON; the figure goes beside it as <stem>.png")
    args = ap.parse_args(argv)
    if args.budget < 1:
        fail(ap.prog, f"--budget must be >= 1, got {args.budget}")
    try:
        os.nice(5)
    except OSError:
        pass
    torch.set_num_threads(1)
    try:
        flow = get_world(args.geometry)
        params = SDEParams(noise_D=args.noise_D, dt=args.dt)
        ecfg = EvalConfig(noise_levels=tuple(args.levels), trials=args.trials, seed=args.eval_seed, trajectories=0,
                          sde=SDEParams(t_max=args.eval_t_max))
        results: dict = {"passive": {}}
        results["passive"]["evaluation"] = evaluate(flow, "passive", ecfg, progress=False)[0]
        for method in args.methods:
            print(f"{method}: training {args.budget} env steps on {flow.name}", file=sys.stderr)
            if method == "vracer":
                act, info = train_vracer(flow, args.geometry, args)
            else:
                act, info = train_sb3(method, flow, params, args)
            info["evaluation"] = evaluate(flow, method, ecfg, progress=False, policy=act)[0]
            results[method] = info
            row = table({method: info})[0]
            print(f"{method}: {info['train_seconds']:.0f} s, success "
                  + " ".join(f"{k} D_sim {100 * v:.1f}%" for k, v in row["success_rate"].items()), file=sys.stderr)
    except AbfError as e:
        fail(ap.prog, e)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure = plot_success([r["evaluation"] for r in results.values()], args.out.with_suffix(".png"))
    data = {"world": flow.name, "budget_env_steps": args.budget, "seed": args.seed,
            "training": {"sde": asdict(params), "gamma": args.gamma, "hidden": list(HIDDEN)},
            "evaluation": {f.name: getattr(ecfg, f.name) for f in fields(ecfg) if f.name != "sde"}
            | {"sde": asdict(ecfg.sde), "d_sim": D_SIM},
            "table": table(results), "methods": results, "figure": str(figure),
            "load_average_at_end": list(os.getloadavg())}
    print(f"wrote {write_result('peers', data, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
