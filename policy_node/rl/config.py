"""The hyper-parameters of a V-RACER training run, in one place, with the paper's values as defaults.

Sources: the paper's supplementary ("Hyper-parameters in the reinforcement learning setup") for the values it
states; Novati & Koumoutsakos, "Remember and Forget for Experience Replay" (ICML 2019) for the meaning of the
ReF-ER parameters. Fields the paper does not state are marked "not in the paper"; why each exists, and how the
shipped policies set it, is in policy_node/data/README.md ("Training settings"). The environment's fields are
SDEParams' own (``setting_of``), kept flat because a learned-policy file stores this config as a flat dict.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from abf_ros.errors import ConfigError
from abf_ros.params import check_settings, setting, setting_of
from abf_ros.sde_params import SDEParams
from policy_node.policies.base import POLICY_NAMES

SHAPINGS = ("euclidean", "lumen")
TIME_LIMITS = ("bootstrap", "terminal")
SDE_FIELDS = ("swim_speed", "noise_D", "time_penalty", "target_radius", "t_max", "dt", "substeps")
"""The VRacerConfig fields that are SDEParams' (same name, default, description and range)."""


@dataclass(frozen=True)
class VRacerConfig:
    """Everything that determines a training run (with the seed, the run is reproducible from this alone)."""

    # -- the environment (eq. sde:rl and eq. rl:reward) ----------------------------------------------------
    world: str = setting("retina", "The capillary network: a catalog name (retina, toy-bifurcation) or a "
                         "capillary-flow .npz path")
    swim_speed: float = setting_of(SDEParams, "swim_speed")
    noise_D: float = setting_of(SDEParams, "noise_D")
    time_penalty: float = setting_of(SDEParams, "time_penalty")
    shaping: str = setting("euclidean", "The distance d of the reward's shaping term d(x_{t-1}) - d(x_t): "
                           "euclidean |x - x_T| (paper) or lumen, through the vessels", choices=SHAPINGS)
    target_radius: float = setting_of(SDEParams, "target_radius")
    t_max: float = setting_of(SDEParams, "t_max")
    time_limit: str = setting("bootstrap", "An episode cut at T_max: bootstrap, its return continued by V(s_T) "
                              "(paper), or terminal, ended there", choices=TIME_LIMITS)
    inlet_probability: float = setting(0.2, "Share of training episodes that start around the network inlet, the "
                                       "rest around the supplementary's seeds (paper: 0.2)", "", (0.0, 1.0))
    quiet_probability: float = setting(0.0, "Share of training episodes run without noise (D = 0), the rest at "
                                       "noise_D (not in the paper: 0, every episode at noise_D)", "", (0.0, 1.0))
    dt: float = setting_of(SDEParams, "dt")
    substeps: int = setting_of(SDEParams, "substeps")

    init_policy: str = setting("", "A learned-policy file whose network weights start this run (empty: random "
                               "initialisation); same world and network required")
    imitate: str = setting("", "A controller (a policy name, e.g. max-success) whose directions the network's "
                           "mean learns by behaviour cloning before V-RACER starts (not in the paper: empty, none)",
                           choices=("", *POLICY_NAMES))
    imitation_updates: int = setting(15_000, "Adam steps of that behaviour cloning (with imitate)", "",
                                     (1, math.inf))

    # -- V-RACER and ReF-ER --------------------------------------------------------------------------------
    gamma: float = setting(1.0, "Discount factor per control step (paper: 1)", "", (0.0, 1.0))
    learning_rate: float = setting(1e-4, "Adam learning rate, also the step eta of the beta update (paper: 1e-4)",
                                  "", (0.0, 1.0), low_open=True)
    batch_size: int = setting(128, "Mini-batch size of each update (paper: 128)", "", (1, math.inf))
    updates_per_experience: float = setting(1.0, "Gradient updates per new experience (paper: 1); below 1 trades "
                                            "sample efficiency for wall time", "", (0.0, 64.0), low_open=True)
    replay_size: int = setting(131072, "Capacity of the FIFO replay memory, in experiences (paper: 131072)",
                                "", (1, math.inf))
    beta: float = setting(0.3, "Initial ReF-ER beta: weight of the policy gradient against the KL penalty "
                          "(paper: 0.3)", "", (0.0, 1.0))
    c_max: float = setting(4.0, "ReF-ER cut-off: a sample is near-policy iff 1/c_max < rho < c_max (paper: 4)",
                          "", (1.0, 1e6), low_open=True)
    far_policy_tolerance: float = setting(0.1, "ReF-ER D: the largest fraction of far-policy samples in the replay "
                                          "before beta shrinks (paper: 0.1)", "", (0.0, 1.0), low_open=True)
    annealing: float = setting(0.0, "ReF-ER A: c_max and eta are annealed as 1/(1 + A t), t the number of updates "
                               "(paper: 0, none)", "", (0.0, 1.0))
    initial_sigma: float = setting(0.1, "Initial exploration noise: the policy's standard deviation per action "
                                   "component (paper: 0.1)", "", (0.0, 100.0), low_open=True)
    hidden: tuple[int, ...] = setting((64, 64), "Hidden layer widths of the one network that outputs V, mu and "
                                      "sigma, tanh between (paper: 64 64)")
    position_octaves: int = setting(0, "Octaves of periodic position features sin/cos(2 pi x / P), P = L / 2^j, "
                                    "beside the normalised position (not in the paper: 0)", "", (0, math.inf))
    shortest_period: float = setting(16.0, "The shortest feature period P kept (with position_octaves > 0)",
                                     "length", (0.0, math.inf), low_open=True)
    mean_bound: float = setting(0.0, "b > 0 bounds the policy mean, mu = b tanh(.) per component (not in the "
                                "paper: 0, unbounded)", "", (0.0, 1e3))
    sigma_max: float = setting(0.0, "c > 0 caps the policy's standard deviation, sigma = floor + (c - floor) "
                               "sigmoid(.); must exceed initial_sigma (not in the paper: 0, uncapped)", "",
                               (0.0, 1e3))
    reward_scale: float = setting(10.0, "Rewards are divided by this before learning (not in the paper); V(s) is "
                                  "reported in reward units", "", (0.0, 1e9), low_open=True)
    retrace_interval: int = setting(256, "Updates between two backward Retrace sweeps over the whole replay (not "
                                    "in the paper)", "", (1, math.inf))

    # -- the run -------------------------------------------------------------------------------------------
    num_walkers: int = setting(256, "Swimmers simulated in parallel by the batch SDE engine; each is one stream of "
                               "episodes", "", (1, math.inf))
    total_experiences: int = setting(5_000_000, "Length of the run in experiences (paper: about 10000 episodes of "
                                     "about 500 experiences)", "", (1, math.inf))
    seed: int = setting(0, "Seeds the network initialisation, the exploration noise, the mini-batches and the SDE "
                        "noise", "", (0, math.inf))
    device: str = setting("cpu", "Where the SDE engine runs (cpu or cuda:0); the small network always trains on "
                          "the CPU")
    torch_threads: int = setting(1, "Threads torch and numpy's BLAS may use", "", (1, math.inf))
    eval_interval: int = setting(250_000, "Experiences between two evaluations of the deterministic policy mu(s) "
                                 "(0: never)", "", (0, math.inf))
    eval_walkers: int = setting(128, "Episodes per evaluation, on SDE seeds disjoint from training", "",
                                 (1, math.inf))
    checkpoint_interval: int = setting(500_000, "Experiences between two checkpoints (resume starts from the "
                                       "latest)", "", (1, math.inf))
    log_interval: int = setting(25_000, "Experiences between two lines of the metrics log", "",
                                (1, math.inf))

    def __post_init__(self) -> None:
        check_settings(self)
        if 0.0 < self.sigma_max <= self.initial_sigma:
            raise ConfigError("sigma_max", self.sigma_max, f"0 (no cap) or above initial_sigma = {self.initial_sigma}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ConfigError("hidden", self.hidden, "one or more positive layer widths")
        if self.replay_size < 2 * self.num_walkers:
            raise ConfigError("replay_size", self.replay_size, f"at least 2 * num_walkers = {2 * self.num_walkers}")
        if self.batch_size > self.replay_size:
            raise ConfigError("batch_size", self.batch_size, f"at most replay_size = {self.replay_size}")

    def sde_params(self) -> SDEParams:
        """The SDE engine's parameters for this run."""
        return SDEParams(**{name: getattr(self, name) for name in SDE_FIELDS})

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


def field_docs(cls: type = VRacerConfig) -> dict[str, str]:
    """The one-line description of each field, so command-line help and the code say the same thing."""
    return {f.name: f.metadata["description"] for f in fields(cls) if "description" in f.metadata}
