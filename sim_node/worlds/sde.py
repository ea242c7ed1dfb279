"""The reduced-order world of the paper (eq. sde:rl), for N walkers at once, on CPU or CUDA through Warp.

    dx/dt = u(x) + U p + sqrt(D) xi

u is the Stokes velocity of the capillary network (trilinear on its grid), U the swimming speed, p the unit
swimming direction held for one control step dt, and xi white noise. D enters as eq. sde:rl prints it, so each
Euler-Maruyama substep adds sqrt(D h) N(0, 1) per axis (<|dx|^2> = 3 D t in open fluid). The supplementary's
calibration (a slope against 6t) hints at sqrt(2 D) instead, but the paper's success table was measured with its
equation, and at twice the variance even the time-optimal controller stays far below it (README, Units). A
substep that ends outside the vessel (SDF >= 0, or beyond the grid along a bounded axis) is undone, the
paper's bounce-back. An episode ends when a walker comes closer than target_radius to the target (terminal) or
when its time reaches t_max (truncated).

Every random number a walker draws is a function of (seed, walker id, step) only, so walker k of a batch and a
single walker with id k follow the same trajectory: the ROS sim node is this engine with N = 1.

Layout (Model/State split): ``SDEModel`` is the static part (grid, velocity and SDF packed into one vec4 field so
a substep gathers its 8 trilinear corners once), shared by every world on the same flow and device; the walkers'
state arrays live on the device and one kernel, ``integrate_sde``, advances them by a control step and writes the
reward, the terminal and truncation flags. On the CPU, Warp runs a kernel on one thread, so a large batch is cut
into ``threads`` contiguous chunks launched concurrently (the launch releases the GIL); each walker's arithmetic
is the same whatever the chunking, so results do not depend on it.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import warp as wp

from abf_ros import warp_init
from abf_ros.errors import ConfigError
from abf_ros.geometry.sampling import Grid, in_domain, offset_to, sample, warp_grid, wrap_position
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.parallel import LaunchPool, resolve_threads, split_range
from abf_ros.periodic import minimum_image
from abf_ros.sde_params import SDEParams

wp.set_module_options({"enable_backward": False})  # nothing here is differentiated

#: Below this many walkers per thread, splitting a CPU launch costs more than it saves.
MIN_WALKERS_PER_THREAD = 256




# -- the SDE ------------------------------------------------------------------------------------------------
@wp.func
def box_muller(u1: float, u2: float) -> wp.vec2:
    """Two independent N(0, 1) from two uniforms on [0, 1) (wp.randn keeps only one of them)."""
    r = wp.sqrt(-2.0 * wp.log(u1 + 5.96e-8))
    phi = 6.2831853 * u2
    return wp.vec2(r * wp.cos(phi), r * wp.sin(phi))


@wp.func
def shaping_distance(grid: Grid, x: wp.vec3, target: wp.vec3, potential: wp.array3d(dtype=float),
                     use_potential: int) -> float:
    """The distance in the reward's shaping term: Euclidean to the target, or a distance field sampled at x."""
    if use_potential != 0:
        return sample(grid, potential, x)
    return wp.length(offset_to(grid, x, target))


@wp.kernel
def integrate_sde(
    offset: int,
    x: wp.array(dtype=wp.vec3),
    direction: wp.array(dtype=wp.vec3),
    swim_speed: wp.array(dtype=float),
    walker_seed: wp.array(dtype=wp.int32),
    step: wp.array(dtype=wp.int32),
    done: wp.array(dtype=wp.int32),
    distance: wp.array(dtype=float),
    reward: wp.array(dtype=float),
    reached: wp.array(dtype=wp.int32),
    truncated: wp.array(dtype=wp.int32),
    field: wp.array3d(dtype=wp.vec4),
    grid: Grid,
    target: wp.vec3,
    potential: wp.array3d(dtype=float),
    use_potential: int,
    target_radius: float,
    dt_sub: float,
    substeps: int,
    noise_amp: wp.array(dtype=float),
    max_steps: int,
    step_penalty: float,
):
    """Advance each walker that is not done by one control step of ``substeps`` Euler-Maruyama substeps.

    ``field`` packs (u_x, u_y, u_z, sdf); ``noise_amp`` is sqrt(D h) per walker, h = dt / substeps; ``step_penalty``
    is C dt. Done walkers get zero reward and no flags.
    The reward's shaping distance is |x - target| or, with ``use_potential``, the ``potential`` field at x.
    """
    i = wp.tid() + offset
    if done[i] != 0:
        reward[i] = 0.0
        reached[i] = 0
        truncated[i] = 0
        return
    state = wp.rand_init(walker_seed[i], step[i])
    p = direction[i]
    pn = wp.length(p)
    drive = wp.vec3(0.0, 0.0, 0.0)
    if pn > 0.0:  # zero (or NaN) means "do not swim"
        drive = (swim_speed[i] / pn) * p
    xi = x[i]
    here = sample(grid, field, xi)
    r2 = target_radius * target_radius
    amp = noise_amp[i]
    hit = wp.int32(0)
    spare = wp.float32(0.0)
    for s in range(substeps):
        # Three normals per substep from 1.5 Box-Muller pairs: odd substeps use the even one's leftover. The RNG
        # state advances only here in the kernel body (a wp.func would get a copy of it).
        g = box_muller(wp.randf(state), wp.randf(state))
        noise = wp.vec3(g[0], g[1], spare)
        if s % 2 == 0:
            g2 = box_muller(wp.randf(state), wp.randf(state))
            noise = wp.vec3(g[0], g[1], g2[0])
            spare = g2[1]
        if hit == 0:
            u = wp.vec3(here[0], here[1], here[2])
            cand = wrap_position(grid, xi + (u + drive) * dt_sub + amp * noise)
            there = sample(grid, field, cand)
            if there[3] < 0.0 and in_domain(grid, cand):  # else bounce back (stay)
                xi = cand
                here = there
            d = offset_to(grid, xi, target)
            if wp.dot(d, d) < r2:
                hit = 1
    x[i] = xi
    n = step[i] + 1
    step[i] = n
    dist = shaping_distance(grid, xi, target, potential, use_potential)
    reward[i] = -step_penalty + distance[i] - dist
    distance[i] = dist
    reached[i] = hit
    trunc = wp.where(hit == 0 and n >= max_steps, 1, 0)
    truncated[i] = trunc
    done[i] = wp.where(hit != 0 or trunc != 0, 1, 0)


@wp.kernel
def integrate_reset(
    x0: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    step: wp.array(dtype=wp.int32),
    done: wp.array(dtype=wp.int32),
    distance: wp.array(dtype=float),
    grid: Grid,
    target: wp.vec3,
    potential: wp.array3d(dtype=float),
    use_potential: int,
):
    i = wp.tid()
    if mask[i] != 0:
        x[i] = x0[i]
        step[i] = 0
        done[i] = 0
        distance[i] = shaping_distance(grid, x0[i], target, potential, use_potential)


def walker_seeds(seed: int, walker_ids: np.ndarray) -> np.ndarray:
    """Per-walker int32 RNG seeds that depend only on (seed, walker id) (a splitmix64 finaliser)."""
    mask = (1 << 64) - 1
    out = []
    for wid in np.asarray(walker_ids, dtype=np.int64).reshape(-1).tolist():
        z = (int(seed) * 0x9E3779B97F4A7C15 + (wid + 1) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        out.append((z ^ (z >> 31)) & 0x7FFFFFFF)
    return np.asarray(out, dtype=np.int32)


class SDEModel:
    """The static part of a world: the grid and the packed (u, sdf) field on one device."""

    def __init__(self, flow: CapillaryFlow, device: wp.context.Device) -> None:
        self.device = device
        self.grid = warp_grid(flow.grid)
        packed = np.concatenate([flow.velocity, flow.sdf[..., None]], axis=-1).astype(np.float32)
        self.field = wp.array(packed, dtype=wp.vec4, device=device)

    _cache: dict[tuple[int, str], tuple[weakref.ref, SDEModel]] = {}

    @classmethod
    def of(cls, flow: CapillaryFlow, device: wp.context.Device) -> SDEModel:
        """The model of ``flow`` on ``device``, built once: the ROS node makes a world per episode."""
        key = (id(flow), str(device))
        hit = cls._cache.get(key)
        if hit is not None and hit[0]() is flow:
            return hit[1]
        model = cls(flow, device)
        cls._cache[key] = (weakref.ref(flow, lambda _r, k=key: cls._cache.pop(k, None)), model)
        return model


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


@dataclass
class DeviceStepResult:
    """``step_device``'s answer: Warp arrays on the world's device, views of its state (valid until the next step).

    ``wp.to_torch`` turns each into a torch tensor without a copy.
    """

    position: wp.array
    """x_t, (N,) vec3 (float32)."""
    reward: wp.array
    """r_t, (N,) float32."""
    reached: wp.array
    """(N,) int32, 1 where terminal this step."""
    truncated: wp.array
    """(N,) int32, 1 where truncated this step."""
    step: wp.array
    """(N,) int32, control steps since the episode's start (time = step * dt)."""


#: The arrays ``SDEWorld.step`` writes or reads on the host every step.
HOST_VIEWS = ("_x", "_p", "_speed", "_step", "_reward", "_reached", "_truncated")


class SDEWorld:
    """N walkers in one capillary flow; state lives on ``device`` ('cpu' or 'cuda:0').

    ``threads`` (CPU only) splits each step's launch over that many threads; by default as many as this process
    has CPUs, but no more than one per MIN_WALKERS_PER_THREAD walkers (so N = 1 stays one plain launch).
    ``potential`` (grid.shape, optional) replaces |x - x_T| in the reward's shaping term by a distance field
    sampled trilinearly, e.g. the distance to the target through the lumen.
    """

    def __init__(self, flow: CapillaryFlow, params: SDEParams | None = None, num_walkers: int = 1,
                 seed: int = 0, device: str | None = None, walker_ids: np.ndarray | None = None,
                 threads: int | None = None, potential: np.ndarray | None = None) -> None:
        if not isinstance(num_walkers, (int, np.integer)) or num_walkers < 1:
            raise ConfigError("num_walkers", num_walkers, "an integer >= 1")
        self.flow = flow
        self.params = params or SDEParams()
        self.n = int(num_walkers)
        self.seed = int(seed)
        warp_init.init(device)
        self.device = wp.get_device(device)
        self.model = SDEModel.of(flow, self.device)
        ids = np.arange(self.n) if walker_ids is None else np.asarray(walker_ids)
        if ids.shape != (self.n,):
            raise ConfigError("walker_ids", ids.shape, f"shape ({self.n},)")
        dev = self.device
        self._seeds = wp.array(walker_seeds(self.seed, ids), dtype=wp.int32, device=dev)
        self._x = wp.zeros(self.n, dtype=wp.vec3, device=dev)
        self._p = wp.zeros(self.n, dtype=wp.vec3, device=dev)
        self._speed = wp.full(self.n, self.params.swim_speed, dtype=float, device=dev)
        self._noise_amp = wp.full(self.n, self._amplitude(self.params.noise_D), dtype=float, device=dev)
        self._step = wp.zeros(self.n, dtype=wp.int32, device=dev)
        self._done_flags = wp.ones(self.n, dtype=wp.int32, device=dev)
        self._distance = wp.zeros(self.n, dtype=float, device=dev)
        self._reward = wp.zeros(self.n, dtype=float, device=dev)
        self._reached = wp.zeros(self.n, dtype=wp.int32, device=dev)
        self._truncated = wp.zeros(self.n, dtype=wp.int32, device=dev)
        self._x0 = wp.zeros(self.n, dtype=wp.vec3, device=dev)
        self._mask = wp.zeros(self.n, dtype=wp.int32, device=dev)
        if potential is not None and np.shape(potential) != tuple(flow.grid.shape):
            raise ConfigError("potential", np.shape(potential), f"an array of the grid's shape {flow.grid.shape}")
        self._use_potential = int(potential is not None)
        self._potential = wp.array(np.zeros((1, 1, 1)) if potential is None else np.asarray(potential), dtype=float,
                                   device=dev)
        threads = resolve_threads(threads, self.n, MIN_WALKERS_PER_THREAD)
        self.threads = threads if dev.is_cpu else 1
        self._launches = self._record_launches()
        self._pool = LaunchPool(self.threads)
        self._views = {name: getattr(self, name).numpy() for name in HOST_VIEWS} if dev.is_cpu else None
        """On the CPU, numpy views of the arrays a step reads and writes, made once: a loop of one walker spent
        most of its step making array wrappers (213 us a step against 26 us for the launch)."""

    def _host(self, name: str) -> np.ndarray:
        """Array ``name`` on the host: the CPU's view (do not keep it across steps), or a copy from the device."""
        return self._views[name] if self._views is not None else getattr(self, name).numpy()

    def _write(self, name: str, value: np.ndarray) -> None:
        if self._views is not None:
            self._views[name][...] = value
        else:
            getattr(self, name).assign(value)

    def _record_launches(self) -> list:
        m, prm = self.model, self.params
        launches = []
        for a, b in split_range(self.n, self.threads):
            launches.append(wp.launch(integrate_sde, dim=b - a, device=self.device, record_cmd=True, inputs=[
                int(a), self._x, self._p, self._speed, self._seeds, self._step, self._done_flags, self._distance,
                self._reward, self._reached, self._truncated, m.field, m.grid, wp.vec3(*self.flow.target),
                self._potential, self._use_potential,
                float(prm.target_radius), float(prm.dt / prm.substeps), int(prm.substeps),
                self._noise_amp, int(prm.max_steps),
                float(prm.time_penalty * prm.dt)]))
        return launches

    def _amplitude(self, noise_D: np.ndarray | float) -> np.ndarray:
        """sqrt(D h), the noise amplitude of one Euler-Maruyama substep h = dt / substeps, as float32."""
        prm = self.params
        return np.float32(np.sqrt(np.asarray(noise_D, dtype=float) * prm.dt / prm.substeps))

    # -- queries -------------------------------------------------------------------------------------------
    @property
    def position(self) -> np.ndarray:
        return self._host("_x").astype(float)

    @property
    def time(self) -> np.ndarray:
        return self._step.numpy() * self.params.dt

    @property
    def done(self) -> np.ndarray:
        return self._done_flags.numpy() != 0

    def distance_to_target(self, x: np.ndarray) -> np.ndarray:
        g = self.flow.grid
        return np.linalg.norm(minimum_image(np.asarray(x, dtype=float) - self.flow.target, g.lengths, g.periodic),
                              axis=-1)

    # -- control -------------------------------------------------------------------------------------------
    def reset(self, x0: np.ndarray | None = None, mask: np.ndarray | None = None) -> np.ndarray:
        """Start new episodes at x0 (N, 3) (default: the inlet) for the walkers in mask (default: all)."""
        mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(self.n)
        x0 = np.broadcast_to(self.flow.inlet if x0 is None else np.asarray(x0, dtype=float), (self.n, 3))
        if not np.all(np.isfinite(x0[mask])):
            raise ConfigError("x0", x0[mask][~np.all(np.isfinite(x0[mask]), axis=1)][0].tolist(), "finite")
        sdf0 = self.flow.sdf_at(x0[mask])
        if np.any(sdf0 >= 0):
            bad = x0[mask][np.argmax(sdf0 >= 0)]
            raise ConfigError("x0", bad.tolist(), "a position inside the vessels (sdf < 0)")
        self._x0.assign(np.ascontiguousarray(x0, dtype=np.float32))
        self._mask.assign(mask.astype(np.int32))
        m = self.model
        wp.launch(integrate_reset, dim=self.n, device=self.device, inputs=[
            self._x0, self._mask, self._x, self._step, self._done_flags, self._distance, m.grid,
            wp.vec3(*self.flow.target), self._potential, self._use_potential])
        return self.position

    def reseed(self, walker_ids: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Give the walkers in mask (default: all) new ids, hence new noise streams (e.g. one id per episode)."""
        mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(self.n)
        ids = np.broadcast_to(np.asarray(walker_ids, dtype=np.int64), (self.n,))
        seeds = self._seeds.numpy().copy()
        seeds[mask] = walker_seeds(self.seed, ids[mask])
        self._seeds.assign(seeds)

    def set_noise(self, noise_D: np.ndarray | float, mask: np.ndarray | None = None) -> None:
        """Give the walkers in mask (default: all) the noise coefficient D (scalar or (N,)) from their next step on:
        one D per episode lets a training run mix noise levels (the world starts at params.noise_D)."""
        mask = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(self.n)
        d = np.broadcast_to(np.asarray(noise_D, dtype=float), (self.n,))
        if not np.all((d[mask] >= 0) & np.isfinite(d[mask])):
            raise ConfigError("noise_D", d[mask][~((d[mask] >= 0) & np.isfinite(d[mask]))][0], "finite and >= 0")
        amp = self._noise_amp.numpy().copy()
        amp[mask] = self._amplitude(d[mask])
        self._noise_amp.assign(amp)

    def state(self) -> dict[str, np.ndarray]:
        """Everything that evolves, as host arrays: with ``load_state`` a run resumes bit for bit."""
        return {"x": self._x.numpy().copy(), "step": self._step.numpy().copy(), "seeds": self._seeds.numpy().copy(),
                "done": self._done_flags.numpy().copy(), "distance": self._distance.numpy().copy(),
                "swim_speed": self._speed.numpy().copy(), "noise_amp": self._noise_amp.numpy().copy()}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        for key, arr, dtype in (("x", self._x, np.float32), ("step", self._step, np.int32),
                                ("seeds", self._seeds, np.int32), ("done", self._done_flags, np.int32),
                                ("distance", self._distance, np.float32), ("swim_speed", self._speed, np.float32),
                ("noise_amp", self._noise_amp, np.float32)):
            if key in state:  # checkpoints from before per-walker noise keep params.noise_D
                arr.assign(np.ascontiguousarray(state[key], dtype=dtype))

    def _launch(self) -> None:
        self._pool.run([launch.launch for launch in self._launches])

    def step_device(self, direction: wp.array | None = None,
                    swim_speed: wp.array | None = None) -> DeviceStepResult:
        """One control step without leaving the device: for trainers that keep their tensors there.

        ``direction``: (N,) vec3 or (N, 3) float32 Warp array, or a torch tensor (through ``wp.from_torch``), on
        the world's device; None repeats the last one. Zero or non-finite rows mean "do not swim".
        """
        if direction is not None:
            wp.copy(self._p, self._as_vec3(direction))
        if swim_speed is not None:
            wp.copy(self._speed, self._as_float(swim_speed))
        self._launch()
        return DeviceStepResult(self._x, self._reward, self._reached, self._truncated, self._step)

    def step(self, direction: np.ndarray, swim_speed: np.ndarray | float | None = None) -> StepResult:
        """Hold ``direction`` (N, 3; normalised here, zero means no swimming) for one control step."""
        self.set_direction(direction, swim_speed)
        self._launch()
        return self.result()

    def set_direction(self, direction: np.ndarray, swim_speed: np.ndarray | float | None = None) -> None:
        """The first part of ``step``: the direction (and speed) the next ``step_device()`` holds. With
        ``step_device()`` (the launch alone, which releases the GIL) on another thread and ``result()`` after it,
        a trainer runs other Python work beside the integration with the fewest hand-overs of the GIL."""
        p = np.asarray(direction, dtype=np.float32).reshape(self.n, 3)
        if not np.all(np.isfinite(p)):
            raise ConfigError("direction", p[~np.all(np.isfinite(p), axis=1)][0].tolist(), "finite components")
        self._write("_p", p)
        if swim_speed is not None:
            self._write("_speed", np.broadcast_to(np.asarray(swim_speed, dtype=np.float32), (self.n,)))

    def result(self) -> StepResult:
        """The walkers after the last control step, as host arrays (the last part of ``step``)."""
        return StepResult(position=self._host("_x").astype(float), reward=self._host("_reward").astype(float),
                          reached=self._host("_reached") != 0, truncated=self._host("_truncated") != 0,
                          time=self._host("_step") * self.params.dt)

    def _as_vec3(self, a) -> wp.array:
        if not isinstance(a, wp.array):  # a torch tensor (N, 3)
            return wp.from_torch(a.detach().contiguous().float(), dtype=wp.vec3)
        if a.dtype == wp.vec3 and a.shape == (self.n,):
            return a
        if a.dtype == wp.float32 and a.shape == (self.n, 3) and a.is_contiguous:
            return wp.array(ptr=a.ptr, dtype=wp.vec3, shape=(self.n,), device=a.device, copy=False)
        raise ConfigError("direction", f"{a.dtype.__name__} array of shape {a.shape}",
                          f"({self.n},) vec3 or ({self.n}, 3) float32")

    def _as_float(self, a) -> wp.array:
        return a if isinstance(a, wp.array) else wp.from_torch(a.detach().contiguous().float())
