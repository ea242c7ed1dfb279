"""``abf-train``: learn a navigation policy with V-RACER on the batch SDE engine.

Many walkers run in parallel, each an independent stream of episodes; after every control step their experiences
enter the replay memory and the learner owes ``updates_per_experience`` gradient steps per new experience. A run
writes into its output folder:
  metrics.jsonl     one JSON object per log line (charts/..., losses/..., eval/...), keyed by global_step
  checkpoint.pt     everything needed to resume bit-for-bit (network, Adam, beta, replay, RNGs, walkers), as
                    tensors and plain containers only: --resume reads it with weights_only=True, never pickle
  best.pt, final.pt learned-policy files (see policy_node.rl.policy), best by deterministic evaluation
  config.json       the VRacerConfig
  training.png      the training curves
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import time
from collections import deque
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from abf_app.evaluation import policy_options, run_episodes
from abf_ros.cli import Parser, add_geometry_argument
from abf_ros.errors import AbfError, ConfigError
from abf_ros.files import write_aside
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.parallel import LaunchPool, resolve_threads, usable_cpus
from abf_ros.progress import progress as progress_bar
from abf_ros.sde_params import SDEParams
from policy_node.policies.base import load_policy
from policy_node.rl.config import SHAPINGS, TIME_LIMITS, VRacerConfig, field_docs
from policy_node.rl.imitation import clone_directions
from policy_node.rl.policy import initial_weights, load_weights_only, read_policy_file, save_policy, world_identity
from policy_node.rl.vracer import CONTINUES, TERMINAL, TRUNCATED, VRacer
from sim_node.worlds.sde import SDEWorld
from sim_node.worlds.starts import StartConfig, StartSampler

EVAL_ID_OFFSET = 1 << 40
"""Evaluation episodes draw SDE noise from walker ids at and above this; training episodes use ids below it."""
LEARNING_STARTS_BATCHES = 8
"""Updates begin once the replay holds this many mini-batches (and a Retrace sweep has run)."""
QUIET_STREAM, IMITATION_STREAM = 0x9E17, 0x1A17
"""Second seed words of the generators that pick the quiet (D = 0) training episodes and jitter the cloned states."""
IMITATION_WALKERS = ((1.0, 300), (0.25, 200), (0.0, 1))
"""(share of noise_D, episodes) whose visited positions the behaviour cloning learns from (with imitate)."""
IMITATION_JITTER = 0.7
"""Standard deviation (length units) of the offsets added to those positions, so the clone sees their surroundings."""
SUCCESS_WINDOW = 200
"""Training success rate and return are averaged over this many most recent episodes."""
RESUMABLE_CHANGES = frozenset({"total_experiences", "device", "torch_threads", "eval_interval", "checkpoint_interval",
                               "log_interval"})
"""Config fields a resumed run may change: how long and where it runs, not what it learns (a run may move from a
laptop's CPU to a GPU machine and back; its walkers' state is kept on the host in checkpoints)."""


def load_world(spec: str) -> CapillaryFlow:
    """A world by catalog name or .npz path (see abf_ros.geometry.catalog.get_world)."""
    from abf_ros.geometry.catalog import get_world

    return get_world(spec)


def shaping_potential(config: VRacerConfig, flow: CapillaryFlow) -> np.ndarray | None:
    """The SDE engine's shaping distance field for ``config.shaping`` (None: Euclidean, computed in the kernel)."""
    if config.shaping == "euclidean":
        return None
    from policy_node.policies.optimal import solve_travel_time

    # U = 1 without flow: the travel time is the distance through the lumen (cached like every T*).
    return solve_travel_time(flow, 1.0, target_radius=config.target_radius, with_flow=False).filled()


def evaluate(act, flow: CapillaryFlow, params: SDEParams, walkers: int, seed: int,
             start: np.ndarray | None = None, potential: np.ndarray | None = None) -> dict:
    """Run ``walkers`` episodes of a deterministic policy ``act(x) -> p_hat`` from ``start`` (default: inlet) on
    evaluation noise ids (``run_episodes``); success rate, mean return (with the shaping ``potential``, see
    SDEWorld) and mean time to target of the successful ones."""
    world = SDEWorld(flow, params, walkers, seed=seed, walker_ids=EVAL_ID_OFFSET + np.arange(walkers),
                     potential=potential)
    res = run_episodes(world, act, start)
    return {"success_rate": float(res.reached.mean()), "return": float(res.returns.mean()),
            "time_to_target": float(res.time[res.reached].mean()) if res.reached.any() else float("nan")}


class Trainer:
    """One training run: the world, the walkers, the learner and the bookkeeping; ``run`` drives it."""

    def __init__(self, config: VRacerConfig, out_dir: str | Path, flow: CapillaryFlow | None = None,
                 threads: int | None = None) -> None:
        """``threads``: 2 runs a control step's SDE integration beside the learner's updates (``step``), 1 (the
        default) one after the other. Results do not depend on it; the speed does: on the shared 2-core machine
        two threads gained ~5% at load 2.4 and lost ~25% at load 3.5-4 (GIL hand-overs wait for the OS to run the
        other thread; bench/train_throughput.py --recipe)."""
        self.config = config
        self.out = Path(out_dir)
        self.flow = flow if flow is not None else load_world(config.world)
        torch.set_num_threads(config.torch_threads)
        threadpool_limits(config.torch_threads, user_api="blas")  # the hand-written update's numpy matmuls
        self.params = config.sde_params()
        n = config.num_walkers
        self.potential = shaping_potential(config, self.flow)
        self.world = SDEWorld(self.flow, self.params, n, seed=config.seed, device=config.device,
                              potential=self.potential)
        g = self.flow.grid
        self.agent = VRacer(config, g.lower + 0.5 * g.lengths, 0.5 * g.lengths)
        self._threads = LaunchPool(1 if threads is None else min(resolve_threads(threads, 2, 1), usable_cpus()))
        if config.init_policy:
            self.agent.net.load_state_dict(initial_weights(config, self.flow))
        # The supplementary's starts: around the inlet (inlet_probability, paper 20 %) or seeds along the vessels
        # leading to the target.
        starts = StartConfig(inlet_probability=config.inlet_probability)
        self.starts = StartSampler(self.flow, self.params, config.seed, starts)
        # SDEWorld draws a walker's noise from (seed, walker id, step): one id per episode (its global number)
        # gives every episode fresh noise.
        self.episode_ids = np.arange(n, dtype=np.int64)
        self.next_episode = n
        self.world.reseed(self.episode_ids)
        # Each episode's noise level: D = 0 with quiet_probability, else noise_D (its own stream, so that runs
        # without quiet episodes draw exactly what they drew before).
        self.noise_rng = np.random.default_rng([config.seed, QUIET_STREAM])
        self.draw_noise(np.ones(n, dtype=bool))
        self.x = self.world.reset(self.starts(n))
        self.ep_return = np.zeros(n)
        self.experiences = 0
        self.owed_updates = 0.0
        self.since_sweep = 0
        self.episodes = 0
        self.recent_success: deque[float] = deque(maxlen=SUCCESS_WINDOW)
        self.recent_return: deque[float] = deque(maxlen=SUCCESS_WINDOW)
        self.best = {"success_rate": -1.0, "return": -np.inf}
        self.last_eval: dict = {}

    # -- one control step of every walker, then the updates it pays for ------------------------------------
    def step(self, learn: bool = True) -> None:
        """One control step of every walker; with ``learn``, the gradient updates it pays for, during the SDE step.

        The updates draw their mini-batches from the experiences stored before this step (the policy acts exactly
        as before; the learner sees each experience one step later), so that with two threads the SDE can
        integrate the step on one while the learner updates on the other (the engine's launch and numpy's
        kernels release the GIL); with one they run in turn, to the same results.
        """
        cfg, agent = self.config, self.agent
        a, mu, sigma, v, s = agent.act(self.x)
        self.world.set_direction(a)
        self._threads.run([self.world.step_device, self.learn] if learn else [self.world.step_device])
        res = self.world.result()
        cut = TERMINAL if cfg.time_limit == "terminal" else TRUNCATED
        ending = np.where(res.reached, TERMINAL, np.where(res.truncated, cut, CONTINUES)).astype(np.int8)
        agent.memory.append(s, a, res.reward / cfg.reward_scale, mu, sigma, ending, res.position, v)
        self.ep_return += res.reward
        done = ending != CONTINUES
        if done.any():
            for k in np.nonzero(done)[0]:
                self.recent_success.append(float(res.reached[k]))
                self.recent_return.append(float(self.ep_return[k]))
            self.episodes += int(done.sum())
            self.ep_return[done] = 0.0
            k = int(done.sum())
            self.episode_ids[done] = self.next_episode + np.arange(k)
            self.next_episode += k
            self.world.reseed(self.episode_ids, mask=done)
            self.draw_noise(done)
            x0 = res.position.copy()
            x0[done] = self.starts(k)
            self.world.reset(x0, mask=done)
        self.x = self.world.position
        self.experiences += cfg.num_walkers

    def learn(self) -> None:
        """The gradient updates one control step pays for (updates_per_experience per walker), with the Retrace
        sweeps they fall due for; none until the replay holds LEARNING_STARTS_BATCHES mini-batches."""
        cfg, agent = self.config, self.agent
        if agent.memory.size < LEARNING_STARTS_BATCHES * cfg.batch_size:
            return
        if agent.updates == 0:
            agent.refresh_targets(self.x)
        self.owed_updates += cfg.num_walkers * cfg.updates_per_experience
        for idx in agent.draw_batches(int(self.owed_updates)):
            agent.update(idx)
            self.owed_updates -= 1.0
            self.since_sweep += 1
            if self.since_sweep >= cfg.retrace_interval:
                agent.refresh_targets(self.x)
                self.since_sweep = 0

    def draw_noise(self, mask: np.ndarray) -> None:
        """The noise level D of the episodes starting in ``mask``: 0 with quiet_probability, else noise_D."""
        p = self.config.quiet_probability
        if p > 0.0:
            quiet = self.noise_rng.random(int(mask.sum())) < p
            d = np.full(self.world.n, self.config.noise_D)
            d[mask] = np.where(quiet, 0.0, self.config.noise_D)
            self.world.set_noise(d, mask)

    def imitate(self) -> float:
        """Behaviour cloning of ``config.imitate`` (policy_node.rl.imitation) at the positions its swimmers visit
        from the inlet; returns the mean cosine between the clone's and the controller's directions."""
        cfg = self.config
        teacher = load_policy(cfg.imitate, self.flow, **policy_options(cfg.imitate, cfg.swim_speed, False))
        rng = np.random.default_rng([cfg.seed, IMITATION_STREAM])
        x = []
        for share, n in IMITATION_WALKERS:
            params = replace(self.params, noise_D=share * cfg.noise_D)
            world = SDEWorld(self.flow, params, n, seed=cfg.seed, walker_ids=EVAL_ID_OFFSET + np.arange(n))
            x.append(run_episodes(world, teacher, record=n).trajectories.reshape(-1, 3))
        x = np.concatenate(x)
        x = x + rng.normal(0.0, IMITATION_JITTER, x.shape)
        x = x[self.flow.sdf_at(x) < 0]
        return clone_directions(self.agent.net, x, teacher(x), cfg.imitation_updates, seed=cfg.seed)

    # -- evaluation, checkpoints, logs ---------------------------------------------------------------------
    def evaluate(self) -> dict:
        net = self.agent.net

        @torch.no_grad()
        def act(x: np.ndarray) -> np.ndarray:
            return net(torch.as_tensor(x, dtype=torch.float32))[1].numpy()

        self.last_eval = evaluate(act, self.flow, self.params, self.config.eval_walkers, self.config.seed,
                                  potential=self.potential)
        if self.config.quiet_probability > 0.0:
            # Without noise the inlet gives one trajectory: one walker tells whether the policy arrives at D = 0,
            # and one that does not is never the best.
            quiet = replace(self.params, noise_D=0.0)
            self.last_eval["quiet_success_rate"] = evaluate(act, self.flow, quiet, 1, self.config.seed,
                                                            potential=self.potential)["success_rate"]
        if _rank(self.last_eval) > _rank(self.best):
            self.best.update(self.last_eval, global_step=self.experiences)
            save_policy(self.out / "best.pt", net, self.config, self.flow, self.metrics_summary(self.best))
        return self.last_eval

    def metrics_summary(self, evaluation: dict) -> dict:
        return {"global_step": self.experiences, "updates": self.agent.updates, "episodes": self.episodes,
                "eval": dict(evaluation), "train_success_rate": _mean(self.recent_success),
                "train_return": _mean(self.recent_return), "beta": self.agent.beta}

    def state_dict(self) -> dict:
        return {"config": self.config.to_dict(), "agent": self.agent.state_dict(),
                "world": self.world.state(), "x": self.x, "ep_return": self.ep_return,
                "episode_ids": self.episode_ids, "next_episode": self.next_episode,
                "experiences": self.experiences, "owed_updates": self.owed_updates, "since_sweep": self.since_sweep,
                "episodes": self.episodes, "recent_success": list(self.recent_success),
                "recent_return": list(self.recent_return), "best": self.best, "last_eval": self.last_eval,
                "starts_rng": self.starts.rng.bit_generator.state, "noise_rng": self.noise_rng.bit_generator.state,
                "torch_rng": torch.get_rng_state()}

    def load_state_dict(self, d: dict) -> None:
        self.agent.load_state_dict(d["agent"])
        self.world.load_state(d["world"])
        self.x, self.ep_return = d["x"], d["ep_return"]
        self.episode_ids, self.next_episode = d["episode_ids"], int(d["next_episode"])
        self.experiences, self.owed_updates = int(d["experiences"]), float(d["owed_updates"])
        self.since_sweep, self.episodes = int(d["since_sweep"]), int(d["episodes"])
        self.recent_success.extend(d["recent_success"])
        self.recent_return.extend(d["recent_return"])
        self.best, self.last_eval = d["best"], d["last_eval"]
        self.starts.rng.bit_generator.state = d["starts_rng"]
        if "noise_rng" in d:  # checkpoints from before per-episode noise levels
            self.noise_rng.bit_generator.state = d["noise_rng"]
        torch.set_rng_state(d["torch_rng"])

    def save_checkpoint(self) -> Path:
        return write_aside(self.out / "checkpoint.pt", lambda f: torch.save(_to_tensors(self.state_dict()), f))

    def resume(self) -> None:
        path = self.out / "checkpoint.pt"
        if not path.is_file():
            raise ConfigError("resume", str(path), "an existing checkpoint in the output folder")
        d = _from_tensors(load_weights_only(path, "resume", "an abf-train checkpoint"))
        saved = VRacerConfig.from_dict(d["config"])
        diff = {f.name for f in fields(saved) if getattr(saved, f.name) != getattr(self.config, f.name)}
        if diff - RESUMABLE_CHANGES:
            allowed = ", ".join(sorted(RESUMABLE_CHANGES))
            raise ConfigError("resume", sorted(diff - RESUMABLE_CHANGES),
                              f"the checkpoint's configuration (only {allowed} may change)")
        self.load_state_dict(d)

    def run(self, max_seconds: float | None = None, progress: bool = True) -> dict:
        """Train until total_experiences (or max_seconds of wall time); returns the final metrics."""
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        log = open(self.out / "metrics.jsonl", "a")
        if cfg.eval_interval and "passive" not in self.best:  # the baseline a learned policy must beat
            self.best["passive"] = evaluate(np.zeros_like, self.flow, self.params, cfg.eval_walkers, cfg.seed,
                                            potential=self.potential)
            _write_row(log, {"global_step": self.experiences,
                             **{f"eval/passive_{k}": v for k, v in self.best["passive"].items()}})
        if cfg.imitate and self.agent.updates == 0:  # before V-RACER's first update, never again on resume
            cosine = self.imitate()
            _write_row(log, {"global_step": self.experiences, "imitation/mean_cosine": cosine})
            if cfg.eval_interval:  # the clone itself may be the best policy of the run
                self.evaluate()
        t0 = time.perf_counter()
        mark = {"t": t0, "exp": self.experiences, "upd": self.agent.updates}
        next_log = _next_multiple(self.experiences, cfg.log_interval)
        next_ckpt = _next_multiple(self.experiences, cfg.checkpoint_interval)
        next_eval = _next_multiple(self.experiences, cfg.eval_interval) if cfg.eval_interval else None
        bar = progress_bar(total=cfg.total_experiences, initial=self.experiences, unit="exp", unit_scale=True,
                           enabled=progress, desc=f"V-RACER {cfg.world}", leave=True)
        interrupted = False
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            while self.experiences < cfg.total_experiences:
                if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                    break
                before = self.experiences
                self.step()
                bar.update(self.experiences - before)
                if next_eval is not None and self.experiences >= next_eval:
                    self.evaluate()
                    next_eval += cfg.eval_interval
                if self.experiences >= next_log:
                    now = time.perf_counter()
                    row = self._log_row(now - mark["t"], self.experiences - mark["exp"],
                                        self.agent.updates - mark["upd"])
                    _write_row(log, row)
                    bar.set_postfix(success=f"{row['charts/success_rate']:.2f}", beta=f"{self.agent.beta:.2f}")
                    mark = {"t": now, "exp": self.experiences, "upd": self.agent.updates}
                    next_log += cfg.log_interval
                if self.experiences >= next_ckpt:
                    self.save_checkpoint()
                    next_ckpt += cfg.checkpoint_interval
        except KeyboardInterrupt:
            interrupted = True
        finally:
            signal.signal(signal.SIGTERM, previous)
            bar.close()
        self.save_checkpoint()
        final_eval = self.evaluate() if cfg.eval_interval else {}
        _write_row(log, {"global_step": self.experiences, **{f"eval/{k}": v for k, v in final_eval.items()},
                         "charts/wall_seconds": time.perf_counter() - t0})
        log.close()
        summary = self.metrics_summary(final_eval)
        summary.update(best=self.best, wall_seconds=time.perf_counter() - t0, interrupted=interrupted)
        save_policy(self.out / "final.pt", self.agent.net, cfg, self.flow, summary)
        (self.out / "metrics.json").write_text(json.dumps(_strict(summary), indent=2) + "\n")
        plot_training(self.out / "metrics.jsonl", self.out / "training.png", title=f"V-RACER on {cfg.world}")
        return summary

    def _log_row(self, seconds: float, experiences: int, updates: int) -> dict:
        a = self.agent
        row = {"global_step": self.experiences, "updates": a.updates, "episodes": self.episodes,
               "charts/episodic_return": _mean(self.recent_return), "charts/success_rate": _mean(self.recent_success),
               "charts/beta": a.beta, "charts/far_policy_fraction": a.far_fraction, "charts/c_max": a.c_max,
               "charts/learning_rate": a.eta, "charts/experiences_per_second": experiences / max(seconds, 1e-9),
               "charts/updates_per_second": updates / max(seconds, 1e-9)}
        row.update({f"losses/{k}": v for k, v in a.losses().items()})
        row.update({f"eval/{k}": v for k, v in self.last_eval.items()})
        return row


_ARRAY, _SCALAR = "__numpy_array__", "__numpy_scalar__"
"""Keys that mark a numpy array or scalar stored as a tensor in a checkpoint."""


def _to_tensors(obj, where: str = "checkpoint"):
    """The checkpoint with every numpy array and scalar as a CPU tensor under a marker key, recursively.

    Why: torch pickles numpy objects by reference to numpy's reconstructors, which weights_only=True refuses;
    a tensor of the same dtype and bytes round-trips exactly, so resume stays bit-for-bit."""
    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)
        if a.dtype.kind not in "biufc":
            raise TypeError(f"{where}: a numpy {a.dtype} cannot be saved without pickle")
        return {_SCALAR if isinstance(obj, np.generic) else _ARRAY: torch.from_numpy(np.array(a, order="C"))}
    if isinstance(obj, dict):
        return {k: _to_tensors(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_tensors(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if obj is None or isinstance(obj, str | int | float | torch.Tensor):
        return obj
    raise TypeError(f"{where}: a {type(obj).__name__} cannot be saved without pickle")


def _from_tensors(obj):
    """Undo ``_to_tensors``: marked tensors back to numpy arrays and scalars of their dtype."""
    if isinstance(obj, dict):
        if len(obj) == 1 and _ARRAY in obj:
            return obj[_ARRAY].numpy()
        if len(obj) == 1 and _SCALAR in obj:
            return obj[_SCALAR].numpy()[()]
        return {k: _from_tensors(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_from_tensors(v) for v in obj)
    return obj


def _strict(obj):
    """obj with NaN and infinities (no episode finished yet, nothing evaluated yet) as None: strict JSON."""
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _write_row(log, row: dict) -> None:
    log.write(json.dumps(_strict(row)) + "\n")
    log.flush()


def _rank(evaluation: dict) -> tuple[float, float, float]:
    """What makes an evaluation the best: arriving without noise (when measured), then success, then return."""
    return evaluation.get("quiet_success_rate", -1.0), evaluation["success_rate"], evaluation["return"]


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _next_multiple(value: int, interval: int) -> int:
    return (value // interval + 1) * interval


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def plot_training(log_path: str | Path, out_path: str | Path, title: str = "V-RACER") -> Path:
    """Training curves from a metrics log: success rates, return, ReF-ER's beta and far-policy fraction, loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    all_rows = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    rows = [r for r in all_rows if "charts/success_rate" in r]

    def series(key):
        pts = [(r["global_step"], r[key]) for r in rows if r.get(key) is not None and r[key] == r[key]]
        return (np.array([p[0] for p in pts]), np.array([p[1] for p in pts])) if pts else (np.array([]),) * 2

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    ax = axes[0, 0]
    ax.plot(*series("charts/success_rate"), label="training episodes (exploring)")
    ax.plot(*series("eval/success_rate"), "o-", label="evaluation, mu(s) from the inlet")
    passive = [r["eval/passive_success_rate"] for r in all_rows if "eval/passive_success_rate" in r]
    if passive:
        ax.axhline(passive[-1], ls="--", color="grey", label="passive tracers from the inlet")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8)
    axes[0, 1].plot(*series("charts/episodic_return"))
    axes[0, 1].set_ylabel("episodic return")
    ax = axes[1, 0]
    ax.plot(*series("charts/beta"), label="beta")
    ax.plot(*series("charts/far_policy_fraction"), label="far-policy fraction")
    ax.set_ylabel("ReF-ER")
    ax.legend(fontsize=8)
    axes[1, 1].semilogy(*series("losses/value_loss"))
    axes[1, 1].set_ylabel("value loss (learning units)")
    for ax in axes[1]:
        ax.set_xlabel("experiences")
    fig.suptitle(title)
    fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=120)
    plt.close(fig)
    return out_path


def ship_policy(run_dir: str | Path, data_dir: str | Path) -> Path:
    """Copy a run's best policy (final if it never evaluated) to ``data_dir/<world>-vracer.pt``, with a JSON
    sidecar (world, configuration, metrics) and the training-curve figure beside it."""
    run_dir, data_dir = Path(run_dir), Path(data_dir)
    source = run_dir / "best.pt" if (run_dir / "best.pt").is_file() else run_dir / "final.pt"
    d = read_policy_file(source)
    stem = f"{Path(d['config']['world']).stem}-vracer"
    data_dir.mkdir(parents=True, exist_ok=True)
    dest = data_dir / f"{stem}.pt"
    shutil.copyfile(source, dest)
    run = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").is_file() else {}
    sidecar = {"policy": dest.name, "source": str(source), "world": d["world"], "config": d["config"],
               "metrics": d["metrics"], "run": run}
    (data_dir / f"{stem}.json").write_text(json.dumps(_strict(sidecar), indent=2) + "\n")
    if (run_dir / "training.png").is_file():
        shutil.copyfile(run_dir / "training.png", data_dir / f"{stem}-training.png")
    return dest


def build_parser(with_defaults: bool = True) -> argparse.ArgumentParser:
    """The command line; ``with_defaults=False`` leaves out every flag not given (to tell given from default)."""
    p = Parser(
        prog="abf-train", argument_default=None if with_defaults else argparse.SUPPRESS,
        description="Learn a navigation policy for the reduced-order ABF model with V-RACER and ReF-ER "
                    "(Novati & Koumoutsakos 2019). Defaults are the paper's hyper-parameters. Writes metrics, "
                    "checkpoints, learned-policy files (best.pt, final.pt) and a training-curve figure into --out.")
    p.add_argument("--config", metavar="JSON", default=None,
                   help="start from the hyper-parameters in this file: a run's config.json or a shipped policy's "
                        "sidecar (policy_node/data/<world>-vracer.json reproduces the shipped policy); flags given "
                        "on the command line override it")
    p.add_argument("--out", default=None, help="output folder (default: runs/<world>-vracer-seed<seed>)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="stop (checkpoint, evaluate, save) after this much wall time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, choices=(1, 2), default=1,
                   help="2: integrate each control step's SDE on a second core beside the learner's updates "
                        "(faster where a core is free, slower where other processes keep both busy); the results "
                        "are the same (default: 1)")
    p.add_argument("--ship", metavar="DIR", default=None,
                   help="at the end, copy the best policy to DIR/<world>-vracer.pt with its config, metrics and "
                        "figure (the shipped default is policy_node/data)")
    docs = field_docs()
    for f in fields(VRacerConfig):
        flag = "--" + f.name.replace("_", "-")
        default = {"default": list(f.default) if f.name == "hidden" else f.default} if with_defaults else {}
        if f.name == "hidden":
            p.add_argument(flag, type=int, nargs="+", help=docs[f.name], **default)
        elif f.name == "world":
            add_geometry_argument(p, dest="world", help=docs[f.name], **default)
        else:
            choices = {"shaping": SHAPINGS, "time_limit": TIME_LIMITS}.get(f.name)
            p.add_argument(flag, type=type(f.default), choices=choices, help=docs[f.name], **default)
    return p


def config_from_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, VRacerConfig]:
    """The parsed flags and the VRacerConfig they give: the paper's defaults, then ``--config``, then the flags
    actually written on the command line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    values = {f.name: getattr(args, f.name) for f in fields(VRacerConfig)}
    if args.config:
        path = Path(args.config)
        if not path.is_file():
            raise ConfigError("config", str(path), "an existing JSON file (a run's config.json or a policy sidecar)")
        try:
            d = json.loads(path.read_text())
        except ValueError as e:
            raise ConfigError("config", str(path), f"a JSON file ({e})") from e
        d = d.get("config", d) if isinstance(d, dict) else d
        if not isinstance(d, dict):
            raise ConfigError("config", str(path), "a JSON object of VRacerConfig fields")
        VRacerConfig.from_dict(d)  # names any unknown field
        # What the command line set explicitly wins: parse once more with every default suppressed.
        given = vars(build_parser(with_defaults=False).parse_args(argv))
        values.update({k: v for k, v in d.items() if k not in given})  # hidden: the config makes it a tuple
    return args, VRacerConfig(**values)


def main(argv: list[str] | None = None) -> int:
    try:
        args, config = config_from_args(argv)
        out = Path(args.out or f"runs/{Path(config.world).stem}-vracer-seed{config.seed}")
        trainer = Trainer(config, out, threads=args.threads)
        if args.resume:
            trainer.resume()
        summary = trainer.run(None if args.max_minutes is None else 60.0 * args.max_minutes,
                              progress=not args.no_progress)
        world = world_identity(trainer.flow)
        print(json.dumps({"out": str(out), "world": {"name": world["name"], "hash": world["hash"]},
                          "experiences": summary["global_step"], "wall_seconds": round(summary["wall_seconds"], 1),
                          "best_eval": _strict(summary["best"])}))
        if args.ship:
            print(f"shipped {ship_policy(out, args.ship)}")
    except AbfError as e:  # a bad value, config file or world: say which, no traceback
        print(f"abf-train: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
