"""The reduced-order world of the paper (eq. sde:rl), for N walkers at once, on CPU or CUDA through Warp.

    dx/dt = u(x) + U p + sqrt(2 D) xi

u is the Stokes velocity of the capillary network (trilinear on its grid), U the swimming speed, p the unit
swimming direction held for one control step dt, and xi white noise. We read D as the diffusion coefficient the
paper calibrates (the slope of <|dx|^2> against 6t), so each Euler-Maruyama substep adds sqrt(2 D h) N(0, 1) per
axis. A substep that ends outside the vessel (SDF >= 0) is undone, the paper's bounce-back. An episode ends when
a walker comes within target_radius of the target (terminal) or when its time reaches t_max (truncated).

Every random number a walker draws is a function of (seed, walker index, step, substep) only, so walker k of a
batch and a single walker with index k follow the same trajectory: the ROS sim node is this engine with N = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from abf_ros.errors import ConfigError, check_range
from abf_ros.geometry.world import CapillaryFlow

wp.config.quiet = True


@dataclass(frozen=True)
class SDEParams:
    """The reduced-order model's parameters; defaults are the paper's training values (simulation units)."""

    swim_speed: float = 0.2
    """U: self-propulsion speed along p, in units of the mean inlet velocity."""
    noise_D: float = 0.1
    """D: diffusion coefficient (paper: 0.1 for training, about 8.14 D_sim)."""
    dt: float = 0.1
    """Control step: p is held constant over dt (paper: 0.1)."""
    substeps: int = 10
    """Euler-Maruyama substeps per control step."""
    target_radius: float = 5.0
    """delta: an episode succeeds once the walker is this close to the target (paper: 5)."""
    t_max: float = 500.0
    """T_max: episode time limit (paper: 500)."""
    time_penalty: float = 1.0
    """C in the reward r_t = -C dt + |x_{t-1} - x_T| - |x_t - x_T| (paper: C = U_in = 1)."""

    def __post_init__(self) -> None:
        check_range("swim_speed", self.swim_speed, 0.0, 100.0)
        check_range("noise_D", self.noise_D, 0.0, 1e3)
        check_range("dt", self.dt, 0.0, 1e3, lo_open=True)
        if not isinstance(self.substeps, (int, np.integer)) or not 1 <= self.substeps <= 10_000:
            raise ConfigError("substeps", self.substeps, "an integer in [1, 10000]")
        check_range("target_radius", self.target_radius, 0.0, 1e6, lo_open=True)
        check_range("t_max", self.t_max, 0.0, 1e9, lo_open=True)
        check_range("time_penalty", self.time_penalty, 0.0, 1e6)

    @property
    def max_steps(self) -> int:
        return int(np.ceil(self.t_max / self.dt - 1e-9))


@wp.func
def _wrap_index(i: int, n: int, periodic: int) -> int:
    if periodic != 0:
        r = i % n
        if r < 0:
            r += n
        return r
    return wp.clamp(i, 0, n - 1)


@wp.func
def _cell(x: wp.vec3, lower: wp.vec3, h: float, shape: wp.vec3i, periodic: wp.vec3i):
    """Lower corner index and fractional offsets of the trilinear stencil around x."""
    s = (x - lower) / h
    i0 = wp.vec3i(0, 0, 0)
    f = wp.vec3(0.0, 0.0, 0.0)
    for a in range(3):
        sa = s[a]
        if periodic[a] == 0:
            sa = wp.clamp(sa, 0.0, float(shape[a] - 1))
            ia = wp.min(int(wp.floor(sa)), shape[a] - 2)
        else:
            ia = int(wp.floor(sa))
        i0[a] = ia
        f[a] = sa - float(ia)
    return i0, f


@wp.func
def sample_scalar(field: wp.array3d(dtype=float), x: wp.vec3, lower: wp.vec3, h: float, shape: wp.vec3i,
                  periodic: wp.vec3i) -> float:
    i0, f = _cell(x, lower, h, shape, periodic)
    acc = float(0.0)
    for c in range(8):
        cx = c & 1
        cy = (c >> 1) & 1
        cz = (c >> 2) & 1
        w = wp.where(cx == 1, f[0], 1.0 - f[0]) * wp.where(cy == 1, f[1], 1.0 - f[1]) * \
            wp.where(cz == 1, f[2], 1.0 - f[2])
        ix = _wrap_index(i0[0] + cx, shape[0], periodic[0])
        iy = _wrap_index(i0[1] + cy, shape[1], periodic[1])
        iz = _wrap_index(i0[2] + cz, shape[2], periodic[2])
        acc += w * field[ix, iy, iz]
    return acc


@wp.func
def sample_vec3(field: wp.array3d(dtype=wp.vec3), x: wp.vec3, lower: wp.vec3, h: float, shape: wp.vec3i,
                periodic: wp.vec3i) -> wp.vec3:
    i0, f = _cell(x, lower, h, shape, periodic)
    acc = wp.vec3(0.0, 0.0, 0.0)
    for c in range(8):
        cx = c & 1
        cy = (c >> 1) & 1
        cz = (c >> 2) & 1
        w = wp.where(cx == 1, f[0], 1.0 - f[0]) * wp.where(cy == 1, f[1], 1.0 - f[1]) * \
            wp.where(cz == 1, f[2], 1.0 - f[2])
        ix = _wrap_index(i0[0] + cx, shape[0], periodic[0])
        iy = _wrap_index(i0[1] + cy, shape[1], periodic[1])
        iz = _wrap_index(i0[2] + cz, shape[2], periodic[2])
        acc += w * field[ix, iy, iz]
    return acc


@wp.func
def wrap_position(x: wp.vec3, lower: wp.vec3, length: wp.vec3, periodic: wp.vec3i) -> wp.vec3:
    y = x
    for a in range(3):
        if periodic[a] != 0:
            r = wp.mod(x[a] - lower[a], length[a])
            if r < 0.0:
                r += length[a]
            y[a] = lower[a] + r
    return y


@wp.func
def offset_to(x: wp.vec3, target: wp.vec3, length: wp.vec3, periodic: wp.vec3i) -> wp.vec3:
    """x - target, by the nearest periodic image."""
    d = x - target
    for a in range(3):
        if periodic[a] != 0:
            d[a] = d[a] - length[a] * wp.round(d[a] / length[a])
    return d


@wp.kernel
def integrate_sde(
    x: wp.array(dtype=wp.vec3),
    direction: wp.array(dtype=wp.vec3),
    swim_speed: wp.array(dtype=float),
    active: wp.array(dtype=wp.int32),
    walker_seed: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.int32),
    reached: wp.array(dtype=wp.int32),
    sdf: wp.array3d(dtype=float),
    velocity: wp.array3d(dtype=wp.vec3),
    lower: wp.vec3,
    length: wp.vec3,
    h: float,
    shape: wp.vec3i,
    periodic: wp.vec3i,
    target: wp.vec3,
    target_radius: float,
    dt_sub: float,
    substeps: int,
    noise_amp: float,
):
    """Advance each active walker by one control step of ``substeps`` Euler-Maruyama substeps."""
    i = wp.tid()
    if active[i] == 0:
        return
    state = wp.rand_init(walker_seed[i], step[i] * substeps * 3)
    xi = x[i]
    drive = swim_speed[i] * direction[i]
    hit = int(0)
    for _s in range(substeps):
        noise = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state))
        if hit == 0:
            u = sample_vec3(velocity, xi, lower, h, shape, periodic)
            cand = wrap_position(xi + (u + drive) * dt_sub + noise_amp * noise, lower, length, periodic)
            if sample_scalar(sdf, cand, lower, h, shape, periodic) < 0.0:
                xi = cand
            if wp.length(offset_to(xi, target, length, periodic)) <= target_radius:
                hit = 1
    x[i] = xi
    step[i] = step[i] + 1
    reached[i] = hit


def walker_seeds(seed: int, walker_ids: np.ndarray) -> np.ndarray:
    """Per-walker int32 RNG seeds that depend only on (seed, walker id) (a splitmix64 finaliser)."""
    mask = (1 << 64) - 1
    out = []
    for wid in np.asarray(walker_ids, dtype=np.int64).tolist():
        z = (int(seed) * 0x9E3779B97F4A7C15 + (wid + 1) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        out.append((z ^ (z >> 31)) & 0x7FFFFFFF)
    return np.asarray(out, dtype=np.int32)


@dataclass
class StepResult:
    """What one control step returns, per walker (arrays of length N)."""

    position: np.ndarray
    """x_t, shape (N, 3)."""
    reward: np.ndarray
    """r_t = -C dt + |x_{t-1} - x_T| - |x_t - x_T|; zero for walkers that were already done."""
    reached: np.ndarray
    """True where the walker came within target_radius during this step (terminal)."""
    truncated: np.ndarray
    """True where the walker's time reached t_max without reaching (time limit)."""
    time: np.ndarray
    """Episode time after this step."""


class SDEWorld:
    """N walkers in one capillary flow; state lives on ``device`` ('cpu' or 'cuda:0')."""

    def __init__(self, flow: CapillaryFlow, params: SDEParams | None = None, num_walkers: int = 1,
                 seed: int = 0, device: str | None = None, walker_ids: np.ndarray | None = None) -> None:
        if not isinstance(num_walkers, (int, np.integer)) or num_walkers < 1:
            raise ConfigError("num_walkers", num_walkers, "an integer >= 1")
        self.flow = flow
        self.params = params or SDEParams()
        self.n = int(num_walkers)
        self.seed = int(seed)
        self.device = wp.get_device(device)
        g = flow.grid
        self._lower = wp.vec3(*g.lower)
        self._length = wp.vec3(*g.lengths)
        self._shape = wp.vec3i(*g.shape)
        self._periodic = wp.vec3i(*(int(p) for p in g.periodic))
        self._target = wp.vec3(*flow.target)
        self._sdf = wp.array(flow.sdf, dtype=float, device=self.device)
        self._vel = wp.array(flow.velocity, dtype=wp.vec3, device=self.device)
        ids = np.arange(self.n) if walker_ids is None else np.asarray(walker_ids)
        if ids.shape != (self.n,):
            raise ConfigError("walker_ids", ids.shape, f"shape ({self.n},)")
        self._seeds = wp.array(walker_seeds(self.seed, ids), dtype=wp.int32, device=self.device)
        z = np.zeros(self.n, dtype=np.int32)
        self._x = wp.zeros(self.n, dtype=wp.vec3, device=self.device)
        self._p = wp.zeros(self.n, dtype=wp.vec3, device=self.device)
        self._speed = wp.full(self.n, self.params.swim_speed, dtype=float, device=self.device)
        self._active = wp.array(z, dtype=wp.int32, device=self.device)
        self._step = wp.array(z, dtype=wp.int32, device=self.device)
        self._reached = wp.array(z, dtype=wp.int32, device=self.device)
        self._done = np.ones(self.n, dtype=bool)
        self._dist = np.zeros(self.n)

    # -- queries -------------------------------------------------------------------------------------------
    @property
    def position(self) -> np.ndarray:
        return self._x.numpy().astype(float)

    @property
    def time(self) -> np.ndarray:
        return self._step.numpy() * self.params.dt

    @property
    def done(self) -> np.ndarray:
        return self._done.copy()

    def distance_to_target(self, x: np.ndarray) -> np.ndarray:
        d = np.asarray(x, dtype=float) - self.flow.target
        g = self.flow.grid
        for a in range(3):
            if g.periodic[a]:
                d[..., a] -= g.lengths[a] * np.round(d[..., a] / g.lengths[a])
        return np.linalg.norm(d, axis=-1)

    # -- control -------------------------------------------------------------------------------------------
    def reset(self, x0: np.ndarray | None = None, mask: np.ndarray | None = None) -> np.ndarray:
        """Start new episodes at x0 (N, 3) (default: the inlet) for the walkers in mask (default: all)."""
        mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        x0 = np.broadcast_to(self.flow.inlet if x0 is None else np.asarray(x0, dtype=float), (self.n, 3))
        if not np.all(np.isfinite(x0[mask])):
            raise ConfigError("x0", x0[mask][~np.all(np.isfinite(x0[mask]), axis=1)][0].tolist(), "finite")
        sdf0 = self.flow.sdf_at(x0[mask])
        if np.any(sdf0 >= 0):
            bad = x0[mask][np.argmax(sdf0 >= 0)]
            raise ConfigError("x0", bad.tolist(), "a position inside the vessels (sdf < 0)")
        x = self._x.numpy()
        x[mask] = x0[mask]
        step = self._step.numpy()
        step[mask] = 0
        self._x.assign(x)
        self._step.assign(step)
        self._done[mask] = False
        self._dist = self.distance_to_target(x)
        return x.astype(float)

    def step(self, direction: np.ndarray, swim_speed: np.ndarray | float | None = None) -> StepResult:
        """Hold ``direction`` (N, 3; normalised here, zero means no swimming) for one control step."""
        p = np.asarray(direction, dtype=float).reshape(self.n, 3)
        norm = np.linalg.norm(p, axis=1, keepdims=True)
        p = np.where(norm > 0, p / np.where(norm > 0, norm, 1.0), 0.0)
        if not np.all(np.isfinite(p)):
            raise ConfigError("direction", p[~np.all(np.isfinite(p), axis=1)][0].tolist(), "finite components")
        self._p.assign(p.astype(np.float32))
        if swim_speed is not None:
            self._speed.assign(np.broadcast_to(np.asarray(swim_speed, dtype=np.float32), (self.n,)).copy())
        active = ~self._done
        self._active.assign(active.astype(np.int32))
        prm = self.params
        wp.launch(integrate_sde, dim=self.n, device=self.device, inputs=[
            self._x, self._p, self._speed, self._active, self._seeds, self._step, self._reached,
            self._sdf, self._vel, self._lower, self._length, float(self.flow.grid.spacing), self._shape,
            self._periodic, self._target, float(prm.target_radius), float(prm.dt / prm.substeps),
            int(prm.substeps), float(np.sqrt(2.0 * prm.noise_D * prm.dt / prm.substeps))])
        x = self._x.numpy().astype(float)
        reached = (self._reached.numpy() != 0) & active
        steps = self._step.numpy()
        truncated = active & ~reached & (steps >= prm.max_steps)
        dist = self.distance_to_target(x)
        reward = np.where(active, -prm.time_penalty * prm.dt + self._dist - dist, 0.0)
        self._dist = dist
        self._done |= reached | truncated
        return StepResult(position=x, reward=reward, reached=reached, truncated=truncated,
                          time=steps * prm.dt)
