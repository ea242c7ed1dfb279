"""Where episodes begin, as in the paper's supplementary ("Initial positions of the swimmers during training").

Seeds: 400 Brownian particles are released at the target into the reversed flow -u, with the swimmer's D, for
T_max; 20 points of their trajectories are picked by farthest-point sampling. They lie along the vessels that
lead to the target, where a swimmer must learn to come from. A start is then Gaussian (sigma = 8.7) around a
mean that is the network inlet with probability 20 % and otherwise one of the seeds (uniformly), resampled until
it lies inside a vessel and within 2 sigma of its mean.

Everything is a function of (flow, params, seed): the release uses the batch SDE engine with that seed, and the
sampler draws from its own numpy generator seeded by it, so the n-th start of a run is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abf_ros.errors import ConfigError, GeometryError
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.params import check_settings, setting
from abf_ros.periodic import minimum_image
from abf_ros.sde_params import SDEParams
from sim_node.worlds.sde import SDEWorld


@dataclass(frozen=True)
class StartConfig:
    """The start distribution's parameters; defaults are the supplementary's."""

    num_particles: int = setting(400, "Brownian particles released at the target into the reversed flow", "",
                                 (1, math.inf))
    num_seeds: int = setting(20, "Seeds picked from their trajectories by farthest-point sampling", "", (1, math.inf))
    sigma: float = setting(8.7, "Standard deviation of a start around its mean", "length", (0.0, math.inf),
                           low_open=True)
    inlet_probability: float = setting(0.2, "Probability that a start's mean is the network inlet rather than a "
                                       "seed", "", (0.0, 1.0))
    max_sigmas: float = setting(2.0, "A start farther than this many sigma from its mean is resampled", "",
                                (0.0, math.inf), low_open=True)
    record_every: int = setting(10, "Control steps between the trajectory points that farthest-point sampling "
                                "chooses from", "", (1, math.inf))

    def __post_init__(self) -> None:
        check_settings(self)


def _offsets(flow: CapillaryFlow, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a - b by the nearest periodic image."""
    return minimum_image(a - b, flow.grid.lengths, flow.grid.periodic)


def release_trajectories(flow: CapillaryFlow, params: SDEParams, seed: int, config: StartConfig) -> np.ndarray:
    """Positions (records, particles, 3) of Brownian particles released at the target in the flow -u."""
    reversed_flow = CapillaryFlow(grid=flow.grid, sdf=flow.sdf, velocity=-flow.velocity, inlet=flow.inlet,
                                  target=flow.target, outlet=flow.outlet, meta={"name": f"{flow.name} (reversed)"})
    release = SDEParams(swim_speed=0.0, noise_D=params.noise_D, dt=params.dt, substeps=params.substeps,
                        target_radius=0.0, t_max=params.t_max)
    n = config.num_particles
    world = SDEWorld(reversed_flow, release, num_walkers=n, seed=seed)
    records = [world.reset(np.broadcast_to(flow.target, (n, 3)))]
    still = np.zeros((n, 3))
    for k in range(1, release.max_steps + 1):
        res = world.step(still)
        if k % config.record_every == 0:
            records.append(res.position)
    return np.asarray(records)


def farthest_points(flow: CapillaryFlow, points: np.ndarray, k: int, anchor: np.ndarray) -> np.ndarray:
    """k of ``points`` (M, 3), each the farthest from ``anchor`` and those chosen before it (Eldar et al. 1997)."""
    dist = np.linalg.norm(_offsets(flow, points, anchor), axis=1)
    chosen = []
    for _ in range(k):
        j = int(np.argmax(dist))
        chosen.append(points[j])
        dist = np.minimum(dist, np.linalg.norm(_offsets(flow, points, points[j]), axis=1))
    return np.asarray(chosen)


class StartSampler:
    """Episode starts for ``flow``: ``sample(n)`` (or call it) gives (n, 3) positions inside the vessels.

    ``params`` gives the swimmer's D, dt and T_max for the release (default: the paper's training values).
    """

    def __init__(self, flow: CapillaryFlow, params: SDEParams | None = None, seed: int = 0,
                 config: StartConfig | None = None) -> None:
        self.flow = flow
        self.params = params or SDEParams()
        self.config = config or StartConfig()
        self.seed = int(seed)
        traj = release_trajectories(flow, self.params, self.seed, self.config)
        self.seeds = farthest_points(flow, traj.reshape(-1, 3), self.config.num_seeds, flow.target)
        """The seed means, shape (num_seeds, 3)."""
        self.rng = np.random.default_rng([self.seed, 0x57A7])

    def _admissible(self, x: np.ndarray, mean: np.ndarray) -> np.ndarray:
        g = self.flow.grid
        in_box = np.all([(x[:, a] >= g.lower[a]) & (x[:, a] <= g.upper[a]) | g.periodic[a] for a in range(3)],
                        axis=0)
        near = np.linalg.norm(x - mean, axis=1) <= self.config.max_sigmas * self.config.sigma
        return in_box & near & (self.flow.sdf_at(g.wrap(x)) < 0)

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """n starts (n, 3); from the sampler's own generator unless ``rng`` is given."""
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ConfigError("n", n, "an integer >= 0")
        rng = self.rng if rng is None else rng
        cfg = self.config
        from_inlet = rng.random(n) < cfg.inlet_probability
        means = np.where(from_inlet[:, None], self.flow.inlet, self.seeds[rng.integers(0, len(self.seeds), n)])
        out = np.empty((n, 3))
        todo = np.arange(n)
        for _ in range(10_000):
            if todo.size == 0:
                return self.flow.grid.wrap(out)
            x = means[todo] + cfg.sigma * rng.standard_normal((todo.size, 3))
            ok = self._admissible(x, means[todo])
            out[todo[ok]] = x[ok]
            todo = todo[~ok]
        raise GeometryError(f"no start inside the vessels within {cfg.max_sigmas} sigma of {means[todo[0]].tolist()}")

    __call__ = sample
