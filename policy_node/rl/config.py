"""The hyper-parameters of a V-RACER training run, in one place, with the paper's values as defaults.

Sources: the paper's supplementary ("Hyper-parameters in the reinforcement learning setup") for the values it
states; Novati & Koumoutsakos, "Remember and Forget for Experience Replay" (ICML 2019) for the meaning of the
ReF-ER parameters. Fields the paper does not state are marked "not in the paper" and say why they exist.
"""

from __future__ import annotations

import ast
import inspect
from dataclasses import asdict, dataclass, fields
from functools import cache

from abf_ros.errors import ConfigError, check_range
from sim_node.worlds.sde import SDEParams
from sim_node.worlds.starts import StartConfig

SHAPINGS = ("euclidean", "lumen")
TIME_LIMITS = ("bootstrap", "terminal")


@dataclass(frozen=True)
class VRacerConfig:
    """Everything that determines a training run (with the seed, the run is reproducible from this alone)."""

    # -- the environment (eq. sde:rl and eq. rl:reward) ----------------------------------------------------
    world: str = "retina"
    """The capillary network: a catalog name ("retina", "toy-bifurcation") or a capillary-flow .npz path."""
    swim_speed: float = 0.2
    """U: self-propulsion speed, units of the mean inlet velocity (paper: 0.2)."""
    noise_D: float = 0.1
    """D of eq. sde:rl (sqrt(D) xi) during training (paper: 0.1, about 8 D_sim)."""
    time_penalty: float = 1.0
    """C in r_t = -C dt + |x_{t-1} - x_T| - |x_t - x_T| (paper: C = U_in = 1)."""
    shaping: str = "euclidean"
    """The distance d in the reward's shaping term d(x_{t-1}) - d(x_t): "euclidean", |x - x_T| (paper), or "lumen",
    the shortest distance to the target ball through the vessels (not in the paper). Both are potential-based
    shaping (Ng et al. 1999: the optimal policy is the same), but the Euclidean one also rewards drifting down a
    neighbouring vessel that passes close to the target, which the lumen distance counts as far away."""
    target_radius: float = 5.0
    """delta: success once the swimmer is this close to the target (paper: 5)."""
    t_max: float = 500.0
    """T_max: episode time limit (paper: 500); what an episode cut here means is ``time_limit``."""
    time_limit: str = "bootstrap"
    """An episode cut at T_max: "bootstrap", truncated, its return continued by V(s_T) (the position alone does not
    tell how much time is left), or "terminal", ended there with nothing after (not in the paper). Terminal makes
    the time limit part of the task, as the success table measures it, and bounds V at gamma = 1: a branch the
    target cannot be reached from then costs C (T_max - t) plus the shaping's loss instead of an estimate of V
    that bootstraps from itself."""
    inlet_probability: float = 0.2
    """Share of training episodes that start around the network inlet, the rest around the supplementary's seeds
    along the vessels to the target (paper: 0.2). The success table starts every trial at the inlet, so a larger
    share spends more of the training on the upstream bifurcations."""
    dt: float = 0.1
    """Control step: one action, one experience, every dt (paper: 0.1)."""
    substeps: int = 10
    """Euler-Maruyama substeps per control step of the SDE engine (not in the paper: an integrator setting)."""

    init_policy: str = ""
    """A learned-policy file whose network weights start this run (fine-tuning a policy for another objective or
    noise level; "": random initialisation). It must have been trained on this world with this network (hidden,
    position_octaves, shortest_period, mean_bound, sigma_max); only the weights are taken, not the replay."""

    # -- V-RACER and ReF-ER --------------------------------------------------------------------------------
    gamma: float = 1.0
    """Discount factor per control step (paper: 1). Below 1 bounds V: with gamma = 1 an episode cut at T_max is
    bootstrapped from V(s_T), and where the target cannot be reached at all (swept down the wrong branch), the
    true value is unbounded below while the network's estimate lags far above it, so failing looks cheap and the
    learned policy from the inlet takes the wrong branch. 0.99 at dt = 1 (a horizon of about 100 time units)
    trains the retina policy's first stage from scratch; gamma = 1 with time_limit = "terminal" learns too, about
    3x slower. The second stage starts from the first (init_policy) with 0.998: with C = 1 the return is then, up
    to a constant, 500 E[gamma^T 1_success], so one more arrival in a hundred pays for 5 time units of detour,
    and the policy learns to hedge at the bifurcations (see policy_node/data/README.md)."""
    learning_rate: float = 1e-4
    """Adam learning rate, also the step eta of the beta update (paper: 1e-4)."""
    batch_size: int = 128
    """Mini-batch size of each update (paper: 128)."""
    updates_per_experience: float = 1.0
    """Gradient updates per new experience (paper: 1). Below 1 trades sample efficiency for wall time."""
    replay_size: int = 131072
    """Capacity of the FIFO replay memory, in experiences (paper: 131072)."""
    beta: float = 0.3
    """Initial ReF-ER beta: weight of the policy gradient against the KL penalty (paper: 0.3)."""
    c_max: float = 4.0
    """ReF-ER cut-off: a sample is near-policy iff 1/c_max < rho < c_max (paper: 4)."""
    far_policy_tolerance: float = 0.1
    """ReF-ER D: the largest fraction of far-policy samples in the replay before beta shrinks (paper: 0.1)."""
    annealing: float = 0.0
    """ReF-ER A: c_max and eta are annealed as 1/(1 + A t), t the number of updates (paper: 0, none)."""
    initial_sigma: float = 0.1
    """Initial exploration noise: the policy's standard deviation per action component (paper: 0.1)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the one network that outputs V, mu and sigma, tanh between (paper: 64, 64)."""
    position_octaves: int = 0
    """Octaves of periodic position features sin/cos(2 pi x / P), P = L / 2^j per axis, fed to the network beside the
    normalised position (not in the paper, which feeds the position alone: 0). See policy_node.rl.network."""
    shortest_period: float = 16.0
    """The shortest feature period P kept, simulation length units (used with position_octaves > 0)."""
    mean_bound: float = 0.0
    """b > 0 bounds the policy mean, mu = b tanh(.) per component (not in the paper: 0, unbounded; see
    policy_node.rl.network for why a bound helps when the environment normalises the direction)."""
    sigma_max: float = 0.0
    """c > 0 caps the policy's standard deviation, sigma = floor + (c - floor) sigmoid(.) (not in the paper: 0,
    uncapped; see policy_node.rl.network). Must exceed initial_sigma."""
    reward_scale: float = 10.0
    """Rewards are divided by this before learning so values stay O(1..10) for a tanh network (not in the paper;
    Korali rescales rewards internally). A policy's V(s) is reported back in reward units."""
    retrace_interval: int = 256
    """Updates between two backward Retrace sweeps over the whole replay (not in the paper: Korali refreshes the
    targets of sampled episodes after each update; one vectorised sweep is much cheaper on a CPU)."""

    # -- the run -------------------------------------------------------------------------------------------
    num_walkers: int = 256
    """Swimmers simulated in parallel by the batch SDE engine; each is one stream of episodes."""
    total_experiences: int = 5_000_000
    """Length of the run in experiences (paper: about 10000 episodes of about 500 experiences)."""
    seed: int = 0
    """Seeds the network initialisation, the exploration noise, the mini-batches and the SDE noise."""
    device: str = "cpu"
    """Where the SDE engine runs ('cpu' or 'cuda:0'); the small network always trains on the CPU."""
    torch_threads: int = 1
    """Threads torch and numpy's BLAS may use; the machines this runs on are shared, and a 64-wide network gains
    little."""
    eval_interval: int = 250_000
    """Experiences between two evaluations of the deterministic policy mu(s) (0: never)."""
    eval_walkers: int = 128
    """Episodes per evaluation, on SDE seeds disjoint from training."""
    checkpoint_interval: int = 500_000
    """Experiences between two checkpoints (resume starts from the latest)."""
    log_interval: int = 25_000
    """Experiences between two lines of the metrics log."""

    def __post_init__(self) -> None:
        self.sde_params()  # validates the environment fields
        self.start_config()  # and the start distribution's
        if self.shaping not in SHAPINGS:
            raise ConfigError("shaping", self.shaping, f"one of {', '.join(SHAPINGS)}")
        if self.time_limit not in TIME_LIMITS:
            raise ConfigError("time_limit", self.time_limit, f"one of {', '.join(TIME_LIMITS)}")
        check_range("gamma", self.gamma, 0.0, 1.0)
        check_range("learning_rate", self.learning_rate, 0.0, 1.0, lo_open=True)
        check_range("updates_per_experience", self.updates_per_experience, 0.0, 64.0, lo_open=True)
        check_range("beta", self.beta, 0.0, 1.0)
        check_range("c_max", self.c_max, 1.0, 1e6, lo_open=True)
        check_range("far_policy_tolerance", self.far_policy_tolerance, 0.0, 1.0, lo_open=True)
        check_range("annealing", self.annealing, 0.0, 1.0)
        check_range("initial_sigma", self.initial_sigma, 0.0, 100.0, lo_open=True)
        check_range("reward_scale", self.reward_scale, 0.0, 1e9, lo_open=True)
        check_range("shortest_period", self.shortest_period, 0.0, None, lo_open=True)
        check_range("mean_bound", self.mean_bound, 0.0, 1e3)
        check_range("sigma_max", self.sigma_max, 0.0, 1e3)
        if 0.0 < self.sigma_max <= self.initial_sigma:
            raise ConfigError("sigma_max", self.sigma_max, f"0 (no cap) or above initial_sigma = {self.initial_sigma}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError("hidden", self.hidden, "one or more positive layer widths")
        for name, lo in (("batch_size", 1), ("position_octaves", 0), ("replay_size", 1), ("retrace_interval", 1),
                         ("num_walkers", 1),
                         ("total_experiences", 1), ("torch_threads", 1), ("eval_interval", 0),
                         ("eval_walkers", 1), ("checkpoint_interval", 1), ("log_interval", 1), ("seed", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ConfigError(name, v, f"an integer >= {lo}")
        if self.replay_size < 2 * self.num_walkers:
            raise ConfigError("replay_size", self.replay_size, f"at least 2 * num_walkers = {2 * self.num_walkers}")
        if self.batch_size > self.replay_size:
            raise ConfigError("batch_size", self.batch_size, f"at most replay_size = {self.replay_size}")

    def sde_params(self) -> SDEParams:
        """The SDE engine's parameters for this run."""
        return SDEParams(swim_speed=self.swim_speed, noise_D=self.noise_D, dt=self.dt, substeps=self.substeps,
                         target_radius=self.target_radius, t_max=self.t_max, time_penalty=self.time_penalty)

    def start_config(self) -> StartConfig:
        """The training start distribution's parameters for this run (the supplementary's, but for the inlet share)."""
        return StartConfig(inlet_probability=self.inlet_probability)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> VRacerConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError("config", unknown, f"fields of {cls.__name__}")
        return cls(**{k: tuple(v) if k == "hidden" else v for k, v in d.items()})


@cache
def field_docs(cls: type = VRacerConfig) -> dict[str, str]:
    """The docstring under each field of a dataclass, so command-line help and the code say the same thing."""
    docs: dict[str, str] = {}
    body = ast.parse(inspect.getsource(cls)).body[0].body
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr) \
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs
