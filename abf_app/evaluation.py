"""``abf-eval``: how good is a policy? The paper's robustness study, plus how far from time-optimal it is.

For each noise level D in {1, 2, 5, 10, 15, 20} x D_sim, ``trials`` episodes of the reduced-order SDE (the
paper: 1000) run from the network inlet (or, with --start sampled, from the training start distribution of the
supplementary), with the evaluation swimming speed U (the paper trains and tests with U = 0.2). Per level we
report the success rate (reached within T_max, with a 95 % Wilson interval), the time to target of the
successful trials (mean and quantiles) and their optimality ratio time / T*(start), where T* is the least travel
time of a swimmer of speed U without noise (``policy_node.policies.optimal``; 1 is the best any policy can do
without noise, up to T*'s grid error of a few %). Figures: success against D / D_sim, and 100 trajectories of
passive tracers (U = 0) against the policy's swimmers at D = D_sim.

Seeds. Evaluation never shares noise or starts with training: its engine seed is EVAL_SEED_BASE + --seed
(EVAL_SEED_BASE = 10**6; training seeds stay below it), level i's trial k uses walker id i * 10**7 + k, and the
sampled starts come from a StartSampler seeded with the same evaluation seed (the same starts at every level,
so the levels are compared on equal terms; its release uses the training D = 0.1).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from abf_ros.cli import Parser, add_geometry_argument
from abf_ros.errors import AbfError, ConfigError, check_range
from abf_ros.geometry.catalog import get_world
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.params import check_settings, setting
from abf_ros.progress import progress as progress_bar
from abf_ros.sde_params import SDEParams
from abf_ros.units import D_SIM, read_calibration, sde_from_calibration
from policy_node.policies.base import POLICY_NAMES, load_policy
from sim_node.worlds.sde import SDEWorld
from sim_node.worlds.starts import StartSampler

EVAL_SEED_BASE = 10**6
"""Evaluation engine and start seeds are EVAL_SEED_BASE + seed; training uses seeds below it."""
LEVEL_ID_STRIDE = 10**7
"""Noise level i's trial k draws its noise from walker id i * LEVEL_ID_STRIDE + k."""
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
PAPER_SUCCESS_BOUNDS = ((1.0, 1.0, 1.0), (1.0, 10.0, 0.98), (10.0, 20.0, 0.85))
"""(from D / D_sim, to D / D_sim, least success) the paper reports: 100% at D_sim, > 98% below 10 D_sim, > 85% up
to 20 D_sim; drawn on the success figure so a reader sees the acceptance bar beside the measurement."""


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run; defaults are the paper's robustness study. Each setting is also abf-eval's flag."""

    noise_levels: tuple[float, ...] = setting((1.0, 2.0, 5.0, 10.0, 15.0, 20.0), "Noise levels D / D_sim, one per "
                                              "level (paper: 1 to 20)")
    trials: int = setting(1000, "Episodes per level (paper: 1000)", "", (1, math.inf))
    swim_speed: float = setting(0.2, "Evaluation swimming speed U of the policy and of T* (the paper trains and "
                                "tests with U = 0.2)", "U_in", (0.0, 100.0))
    seed: int = setting(0, f"Evaluation seed, offset by EVAL_SEED_BASE = {EVAL_SEED_BASE} for the engine and the "
                        "starts so it never collides with training", "", (0, math.inf))
    start: str = setting("inlet", "Where trials start: all at the network inlet, as the paper tests (its '100 "
                         "random seeds' are noise seeds), or sampled from the supplementary's training start "
                         "distribution", choices=("inlet", "sampled"))
    trajectories: int = setting(100, "Trajectories per kind (passive, policy) in the figure at D = D_sim (0: no "
                                "trajectory figure)", "", (0, math.inf))
    optimality: bool = setting(True, "Compute T* (minutes on the retina the first time, then cached) and the "
                               "optimality ratio time / T*")
    device: str = setting("cpu", "Warp device of the SDE engine (cpu or cuda:0)")
    sde: SDEParams = field(default_factory=SDEParams)
    """dt, substeps, target_radius, t_max, C of the episodes (swim_speed and noise_D are set per run)."""

    def __post_init__(self) -> None:
        check_settings(self)
        object.__setattr__(self, "noise_levels", tuple(self.noise_levels))
        if not self.noise_levels:
            raise ConfigError("noise_levels", self.noise_levels, "at least one level")
        for d in self.noise_levels:
            check_range("noise_levels", d, 0.0, 1e5)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sensible at 0 % and 100 %, unlike p +- z sqrt(p q / n))."""
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def _summary(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"mean": None, "quantiles": {f"{q:g}": None for q in QUANTILES}}
    return {"mean": float(values.mean()),
            "quantiles": {f"{q:g}": float(v) for q, v in zip(QUANTILES, np.quantile(values, QUANTILES), strict=True)}}


@dataclass
class Episodes:
    """What ``run_episodes`` returns, per walker (arrays of length N)."""

    reached: np.ndarray
    """True where the walker came within target_radius before T_max (success)."""
    time: np.ndarray
    """Arrival time of the successful walkers, end time (T_max) of the others."""
    returns: np.ndarray
    """The episode's return, the sum of its rewards r_t (eq. rl:reward, with the world's shaping distance)."""
    trajectories: np.ndarray | None
    """The first ``record`` walkers' positions at every step, (steps + 1, record, 3), frozen once their episode
    ended; None without ``record``."""


def run_episodes(world: SDEWorld, policy: Callable[[np.ndarray], np.ndarray], starts: np.ndarray | None = None,
                 record: int = 0, desc: str | None = None) -> Episodes:
    """One episode per walker of ``world`` from ``starts`` (N, 3; default: the inlet) until each ends, the
    direction of every control step asked of ``policy`` (positions (M, 3) -> directions (M, 3)) only for the
    walkers still running. The one episode runner of abf-eval and of abf-train's evaluations."""
    n = world.n
    x = world.reset(starts)
    reached = np.zeros(n, dtype=bool)
    t_end = np.zeros(n)
    returns = np.zeros(n)
    active = np.ones(n, dtype=bool)
    p = np.zeros((n, 3))
    path = [x[:record].copy()] if record else None
    bar = progress_bar(total=world.params.max_steps, desc=desc or "", unit="step", enabled=desc is not None)
    while active.any():
        p[active] = policy(x[active])
        res = world.step(p)
        returns += res.reward
        reached |= res.reached
        ended = res.reached | res.truncated
        t_end[ended] = res.time[ended]
        active &= ~ended
        x = res.position
        if path is not None:
            path.append(x[:record].copy())
        bar.update(1)
    bar.close()
    return Episodes(reached, t_end, returns, None if path is None else np.asarray(path))


def policy_options(spec: str, swim_speed: float, progress: bool) -> dict:
    """The evaluation's U for the controllers solved for one (a learned policy carries its own)."""
    if spec == "optimal-control":
        return {"swim_speed": swim_speed}
    if spec == "max-success":
        return {"swim_speed": swim_speed, "progress": progress}
    return {}


def evaluate(flow: CapillaryFlow, policy_spec: str, config: EvalConfig | None = None,
             progress: bool = True, policy: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[dict, dict]:
    """The evaluation of one policy: (results for JSON, arrays for the figures). ``policy`` (positions (M, 3) ->
    directions (M, 3)), when given, is evaluated under the name ``policy_spec`` instead of loading that spec: how
    a policy from another library (bench/peers.py) gets the same trials."""
    cfg = config or EvalConfig()
    seed = EVAL_SEED_BASE + int(cfg.seed)
    t0 = time.perf_counter()
    if policy is None:
        policy = load_policy(policy_spec, flow, **policy_options(policy_spec, cfg.swim_speed, progress))
    t_policy = time.perf_counter() - t0
    if cfg.start == "sampled":
        starts = StartSampler(flow, cfg.sde, seed=seed).sample(cfg.trials)
    else:
        starts = np.broadcast_to(flow.inlet, (cfg.trials, 3)).copy()
    t_star = None
    if cfg.optimality and cfg.swim_speed > 0:
        if policy_spec == "optimal-control":
            oracle = policy
        else:
            from policy_node.policies.optimal import OptimalControlPolicy

            oracle = OptimalControlPolicy(flow, swim_speed=cfg.swim_speed, progress=progress)
        t_star = oracle.travel_time(starts)
    t_setup = time.perf_counter() - t0
    levels, arrays = [], {"starts": starts}
    bars = progress_bar(cfg.noise_levels, desc=f"{policy_spec}: noise levels", unit="level", enabled=progress,
                        leave=True)
    for i, level in enumerate(bars):
        params = SDEParams(**{**asdict(cfg.sde), "swim_speed": cfg.swim_speed, "noise_D": level * D_SIM})
        record = min(cfg.trajectories, cfg.trials) if level == 1.0 else 0
        ts = time.perf_counter()
        world = SDEWorld(flow, params, num_walkers=cfg.trials, seed=seed, device=cfg.device,
                         walker_ids=i * LEVEL_ID_STRIDE + np.arange(cfg.trials))
        res = run_episodes(world, policy, starts, record, desc=f"D = {level:g} D_sim" if progress else None)
        k = int(res.reached.sum())
        times = res.time[res.reached]
        entry = {"noise_level": float(level), "noise_D": level * D_SIM, "trials": cfg.trials, "successes": k,
                 "success_rate": k / cfg.trials, "success_rate_ci95": wilson_interval(k, cfg.trials),
                 "time_to_target": _summary(times), "seconds": time.perf_counter() - ts}
        if t_star is not None:
            finite = res.reached & np.isfinite(t_star) & (t_star > 0)
            entry["optimality_ratio"] = _summary(res.time[finite] / t_star[finite])
            entry["optimality_ratio"]["trials"] = int(finite.sum())
        levels.append(entry)
        if record:
            arrays["policy_trajectories"] = res.trajectories
    if cfg.trajectories and 1.0 in cfg.noise_levels:
        n = min(cfg.trajectories, cfg.trials)
        passive = load_policy("passive", flow)
        prm = SDEParams(**{**asdict(cfg.sde), "swim_speed": 0.0, "noise_D": D_SIM})
        world = SDEWorld(flow, prm, num_walkers=n, seed=seed, device=cfg.device,
                         walker_ids=LEVEL_ID_STRIDE * len(cfg.noise_levels) + np.arange(n))
        arrays["passive_trajectories"] = run_episodes(world, passive, starts[:n], n).trajectories
    results = {
        "policy": policy_spec, "policy_name": getattr(policy, "name", policy_spec), "world": flow.name,
        "config": {**{k: v for k, v in asdict(cfg).items() if k != "sde"}, "sde": asdict(cfg.sde),
                   "noise_levels": list(cfg.noise_levels)},
        "seeds": {"engine_seed": seed, "start_seed": seed, "convention": "engine and start seed = "
                  f"{EVAL_SEED_BASE} + seed (training < {EVAL_SEED_BASE}); walker id = level * {LEVEL_ID_STRIDE} "
                  "+ trial"},
        "d_sim": D_SIM, "levels": levels,
        "t_star_of_starts": None if t_star is None else _summary(t_star[np.isfinite(t_star)]),
        "unreachable_starts": None if t_star is None else int((~np.isfinite(t_star)).sum()),
        "seconds": {"policy": t_policy, "setup": t_setup, "total": time.perf_counter() - t0},
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "device": cfg.device},
    }
    return results, arrays


def calibrated_config(path: Path, config: EvalConfig) -> tuple[EvalConfig, dict]:
    """``config`` at the U and noise of a DPD calibration record (``bench/dpd_validation.py calibrate``), converted
    by ``abf_ros.units.sde_from_calibration``: its swim speed and one noise level, noise_D / D_sim; and what was
    read, for the results."""
    speed, diffusivity, record = read_calibration(path)
    sde = sde_from_calibration(speed, diffusivity, config.sde)
    source = {"file": str(path), "U_m_s": speed, "D_m2_s": diffusivity, "trials": record["result"].get("trials"),
              "hematocrit": record.get("config", {}).get("hematocrit"), "swim_speed": sde.swim_speed,
              "noise_D": sde.noise_D, "noise_level": sde.noise_D / D_SIM}
    return replace(config, swim_speed=sde.swim_speed, noise_levels=(sde.noise_D / D_SIM,)), source


def plot_success(results: list[dict], path: Path) -> Path:
    """Success rate against D / D_sim, one line per evaluated policy (the paper's robustness figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.6), constrained_layout=True)
    for r in results:
        lv = r["levels"]
        d = np.array([e["noise_level"] for e in lv])
        s = np.array([e["success_rate"] for e in lv])
        ci = np.array([e["success_rate_ci95"] for e in lv])
        ax.errorbar(d, 100 * s, yerr=100 * np.abs(ci.T - s), marker="o", capsize=3, label=r["policy_name"])
    for k, (lo, hi, least) in enumerate(PAPER_SUCCESS_BOUNDS):
        style = {"color": "0.35", "lw": 1.2, "ls": "--", "label": "the paper's bounds" if k == 0 else None}
        if lo == hi:
            ax.plot([lo], [100 * least], marker="_", ms=14, mew=1.5, **style)
        else:
            ax.hlines(100 * least, lo, hi, **style)
    ax.set_xlabel(r"$D / D_\mathrm{sim}$")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(f"{results[0]['world']}: {results[0]['config']['trials']} trials per level, "
                 f"U = {results[0]['config']['swim_speed']:g}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def plot_trajectories(flow: CapillaryFlow, arrays: dict, results: dict, path: Path) -> Path:
    """Passive tracers (blue) against the policy's swimmers (red) at D = D_sim, over the network (x-y view)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = flow.grid
    lumen = (flow.sdf < 0).any(axis=2).T
    fig, ax = plt.subplots(figsize=(6.0, 6.0 * g.lengths[1] / g.lengths[0] + 0.6), constrained_layout=True)
    ax.imshow(lumen, origin="lower", cmap="Greys", alpha=0.25, extent=(g.lower[0], g.upper[0], g.lower[1],
                                                                       g.upper[1]))
    for key, colour, label in (("passive_trajectories", "tab:blue", "passive tracers (U = 0)"),
                               ("policy_trajectories", "tab:red", results["policy_name"])):
        traj = arrays.get(key)
        if traj is None:
            continue
        for k in range(traj.shape[1]):
            xy = traj[:, k, :2]
            jumps = np.flatnonzero(np.any(np.abs(np.diff(xy, axis=0)) > 0.5 * g.lengths[:2], axis=1))
            for seg in np.split(xy, jumps + 1):  # no lines across a periodic wrap
                ax.plot(seg[:, 0], seg[:, 1], color=colour, lw=0.5, alpha=0.5, label=label if k == 0 else None)
                label = None
    ax.add_patch(plt.Circle(flow.target[:2], results["config"]["sde"]["target_radius"], fill=False, color="k",
                            lw=1.5))
    ax.plot(*flow.inlet[:2], "k^", ms=6, label="inlet")
    ax.set_aspect("equal")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.legend(loc="upper right", fontsize=7)
    n = max(arrays[k].shape[1] for k in ("passive_trajectories", "policy_trajectories") if k in arrays)
    ax.set_title(rf"{flow.name}, $D = D_\mathrm{{sim}}$, {n} trials each ({results['config']['start']} starts)",
                 fontsize=9)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def evaluate_policies(flow: CapillaryFlow, specs: list[str], config: EvalConfig, out: Path, figures: bool = True,
                      progress: bool = True, calibration: dict | None = None) -> dict:
    """``evaluate`` each policy in turn on the same trials, print a line per level, and write ``out/results.json``
    (format abf-ros/eval) with the success figure and each policy's trajectory figure; returns what it wrote.
    ``calibration``: the DPD calibration the config came from, kept with each policy's results."""
    all_results = []
    out.mkdir(parents=True, exist_ok=True)
    for spec in specs:
        results, arrays = evaluate(flow, spec, config, progress=progress)
        if calibration is not None:
            results["calibration"] = calibration
        all_results.append(results)
        stem = Path(spec).stem if spec.endswith(".pt") else spec
        if figures and "policy_trajectories" in arrays:
            results["figures"] = {"trajectories": str(plot_trajectories(
                flow, arrays, results, out / f"trajectories_{stem}.png"))}
        for e in results["levels"]:
            ratio = e.get("optimality_ratio", {}).get("mean")
            print(f"{results['policy_name']:>16}  D = {e['noise_level']:>4g} D_sim: success "
                  f"{100 * e['success_rate']:5.1f} %  time {e['time_to_target']['mean'] or float('nan'):7.1f}"
                  f"  T/T* {ratio if ratio is not None else float('nan'):5.2f}")
    written = {"format": "abf-ros/eval", "results": all_results}
    if figures:
        written["success_figure"] = str(plot_success(all_results, out / "success_vs_noise.png"))
    (out / "results.json").write_text(json.dumps(written, indent=2) + "\n")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = Parser(
        prog="abf-eval",
        description="Evaluate navigation policies in the reduced-order SDE world: success rate, time to target "
        "and optimality ratio (time / T*) over noise levels D / D_sim, as in the paper's robustness study.",
        epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("policies", nargs="+", metavar="POLICY",
                    help=f"policy names ({', '.join(POLICY_NAMES)}) or learned-policy files (*.pt)")
    add_geometry_argument(ap, default="retina",
                          help="network: retina, retina-small, toy-bifurcation or a saved .npz (default: retina)")
    for f in fields(EvalConfig):  # a flag per setting, named after it: trials is --trials
        if "description" not in f.metadata:
            continue  # sde: the episodes' model, set in code
        flag, help_text = "--" + f.name.replace("_", "-"), f.metadata["description"] + " (default: %(default)s)"
        if f.name == "noise_levels":
            ap.add_argument(flag, "--levels", type=float, nargs="+", default=list(f.default), metavar="D",
                            help=help_text)
        elif isinstance(f.default, bool):
            ap.add_argument(flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_text)
        else:
            ap.add_argument(flag, type=type(f.default), choices=f.metadata["choices"], default=f.default,
                            help=help_text)
    ap.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                    help="a DPD calibration record (bench/dpd_validation.py calibrate's JSON): evaluate at its U and "
                    "D, converted by abf_ros.units.sde_from_calibration (U / U_in; noise_D = 6 D in simulation "
                    "units); replaces --swim-speed and --noise-levels with its speed and one level")
    ap.add_argument("--out", type=Path, default=Path("eval"),
                    help="output folder for results.json and the figures (default: ./eval)")
    ap.add_argument("--no-figures", action="store_true", help="write only results.json")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="threads of a learned policy's network (default: 1; the 64-wide network gains little "
                    "from more, and several evaluations or a training run beside it then slow each other down "
                    "several times over: bench/eval_threads.py)")
    args = ap.parse_args(argv)
    try:
        if args.torch_threads < 1:
            raise ConfigError("torch_threads", args.torch_threads, "an integer >= 1")
        import torch  # here, so that evaluating only the analytic policies does not load it

        torch.set_num_threads(args.torch_threads)
        cfg = EvalConfig(**{f.name: getattr(args, f.name) for f in fields(EvalConfig) if "description" in f.metadata})
        calibration = None
        if args.calibration is not None:
            cfg, calibration = calibrated_config(args.calibration, cfg)
            print(f"calibration {args.calibration}: U = {cfg.swim_speed:.4g} U_in, noise_D = "
                  f"{calibration['noise_D']:.4g} = {calibration['noise_level']:.4g} D_sim")
        evaluate_policies(get_world(args.geometry), args.policies, cfg, args.out, figures=not args.no_figures,
                          calibration=calibration)
        print(f"wrote {args.out / 'results.json'}")
    except AbfError as e:  # a bad value or an unreadable world: say which, no traceback
        print(f"abf-eval: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
