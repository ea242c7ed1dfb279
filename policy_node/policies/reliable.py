"""The success-optimal baseline: the position policy that brings the most noisy swimmers to the target in time.

The time-optimal controller (``policy_node.policies.optimal``) ignores the noise: it steers along the fastest
line, which at a bifurcation runs close to the streamline that parts the branches, and at 20 D_sim the noise
carries about one swimmer in six across it. The best any controller can do is the solution of the stochastic
control problem of eq. sde:rl itself. With V_k(x) the largest chance, discounted by exp(-lambda T) at arrival
time T, of reaching the target ball within k control steps of length dt from x,

    V_k(x) = max_p  exp(-lambda dt) (G V_{k-1})(x + dt (u(x) + U p)),    V = 1 in the target ball,

where G is the heat semigroup of the noise over dt (variance D dt per axis, walls reflecting): the drift moves
the swimmer, then the noise spreads it (a first-order splitting). K = T_max / dt steps give V for the episode's
time limit, and the maximising p at the swimmer's position is the policy (position only, like every policy here:
it uses V_K, as if the whole time limit were still ahead). The small discount lambda breaks the ties where the
chance is nearly 1 by arriving sooner: without it V is flat far from any danger and its maximiser arbitrary.
A move whose end or midpoint lies in the wall keeps the swimmer where it is, as the SDE engine's bounce-back does.

Semi-Lagrangian interpolation adds numerical diffusion (up to about h^2 / (8 dt) per axis), so V underestimates
the success of its own policy; ``abf-eval`` measures that. Results are cached like T*; the retina takes about 13
minutes on one shared CPU core per noise level (463k fluid samples, 500 steps).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import warp as wp
from scipy import ndimage

from abf_ros import warp_init
from abf_ros.errors import ConfigError, check_range
from abf_ros.geometry.grid import trilinear
from abf_ros.geometry.sampling import Grid, sample, warp_grid, wrap_position
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.progress import progress as progress_bar
from abf_ros.units import D_SIM
from policy_node.policies.optimal import cache_dir, target_ball, write_cache

#: Bump when the solver changes, so cached fields computed by an older one are not reused.
SOLVER_VERSION = 1


@wp.func
def unravel(c: int, shape: wp.vec3i) -> wp.vec3i:
    return wp.vec3i(c // (shape[1] * shape[2]), (c // shape[2]) % shape[1], c % shape[2])


@wp.kernel
def integrate_heat(cells: wp.array(dtype=wp.int32), value: wp.array3d(dtype=float),
                   fluid: wp.array3d(dtype=wp.int32), out: wp.array3d(dtype=float), a: float, shape: wp.vec3i):
    """One explicit heat step out = v + a lap(v) on the fluid samples; a wall neighbour counts as v itself."""
    ijk = unravel(cells[wp.tid()], shape)
    i = ijk[0]
    j = ijk[1]
    k = ijk[2]
    vc = value[i, j, k]
    lap = wp.float32(0.0)
    for d in range(6):
        s = 1 - 2 * (d % 2)
        ii = i
        jj = j
        kk = k
        if d < 2:
            ii = (i + s + shape[0]) % shape[0]
        elif d < 4:
            jj = (j + s + shape[1]) % shape[1]
        else:
            kk = (k + s + shape[2]) % shape[2]
        if fluid[ii, jj, kk] != 0:
            lap += value[ii, jj, kk] - vc
    out[i, j, k] = vc + a * lap


@wp.kernel
def eval_wall_fill(walls: wp.array(dtype=wp.int32), nearest: wp.array(dtype=wp.int32),
                   field: wp.array3d(dtype=float), shape: wp.vec3i):
    """Wall samples take their nearest fluid sample's value, so sampling beside a wall blends fluid values only."""
    w = unravel(walls[wp.tid()], shape)
    n = unravel(nearest[wp.tid()], shape)
    field[w[0], w[1], w[2]] = field[n[0], n[1], n[2]]


@wp.func
def best_move(x: wp.vec3, u: wp.vec3, spread: wp.array3d(dtype=float), sdf: wp.array3d(dtype=float),
              candidates: wp.array(dtype=wp.vec3), grid: Grid, swim_speed: float, dt: float) -> wp.vec4:
    """max over p of G V at the end of the drift x + dt (u + U p), and its p: p runs over the candidates and the
    ascent direction of G V where the flow alone would carry the swimmer (best for a short swim, U dt << h)."""
    here = sample(grid, spread, x)
    carried = wrap_position(grid, x + dt * u)
    ascent = wp.vec3(0.0, 0.0, 0.0)
    for a in range(3):
        e = wp.vec3(0.0, 0.0, 0.0)
        e[a] = 0.5 * grid.h
        ascent[a] = (sample(grid, spread, wrap_position(grid, carried + e))
                     - sample(grid, spread, wrap_position(grid, carried - e)))
    best = wp.vec4(-1.0, 0.0, 0.0, 0.0)
    n = candidates.shape[0]
    for q in range(n + 1):
        p = ascent
        if q < n:
            p = candidates[q]
        elif wp.length(ascent) > 0.0:
            p = wp.normalize(ascent)
        else:
            continue
        move = dt * (u + swim_speed * p)
        end = wrap_position(grid, x + move)
        mid = wrap_position(grid, x + 0.5 * move)
        v = here
        if sample(grid, sdf, end) < 0.0 and sample(grid, sdf, mid) < 0.0:
            v = sample(grid, spread, end)
        if v > best[0]:
            best = wp.vec4(v, p[0], p[1], p[2])
    return best


@wp.kernel
def integrate_success(cells: wp.array(dtype=wp.int32), spread: wp.array3d(dtype=float),
                      out: wp.array3d(dtype=float), velocity: wp.array3d(dtype=wp.vec3),
                      sdf: wp.array3d(dtype=float), candidates: wp.array(dtype=wp.vec3), grid: Grid,
                      swim_speed: float, dt: float, decay: float):
    """One backward step of the dynamic programme at the fluid samples outside the target."""
    ijk = unravel(cells[wp.tid()], grid.shape)
    x = grid.lower + grid.h * wp.vec3(float(ijk[0]), float(ijk[1]), float(ijk[2]))
    best = best_move(x, velocity[ijk[0], ijk[1], ijk[2]], spread, sdf, candidates, grid, swim_speed, dt)
    out[ijk[0], ijk[1], ijk[2]] = decay * best[0]


@wp.kernel
def eval_success_control(xs: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3),
                         spread: wp.array3d(dtype=float), velocity: wp.array3d(dtype=wp.vec3),
                         sdf: wp.array3d(dtype=float), candidates: wp.array(dtype=wp.vec3), grid: Grid,
                         swim_speed: float, dt: float):
    t = wp.tid()
    x = xs[t]
    u = sample(grid, velocity, x)
    best = best_move(x, u, spread, sdf, candidates, grid, swim_speed, dt)
    out[t] = wp.vec3(best[1], best[2], best[3])


def move_args(flow: CapillaryFlow, problem: SuccessProblem, device: str) -> list:
    """The arguments best_move's kernels share after their own: velocity, SDF, candidates, grid, U, dt."""
    return [wp.array(flow.velocity, dtype=wp.vec3, device=device), wp.array(flow.sdf, dtype=float, device=device),
            wp.array(sphere_directions(problem.directions), dtype=wp.vec3, device=device), warp_grid(flow.grid),
            float(problem.swim_speed), float(problem.dt)]


def sphere_directions(n: int) -> np.ndarray:
    """n nearly even unit vectors (a Fibonacci lattice), (n, 3) float32."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)],
                    axis=1).astype(np.float32)


@dataclass(frozen=True)
class SuccessProblem:
    """What the success-optimal controller is solved for; defaults are the paper's test at its highest noise."""

    swim_speed: float = 0.2
    """U, units of the mean inlet velocity (paper: 0.2)."""
    noise_D: float = 20.0 * D_SIM
    """D of eq. sde:rl the policy hedges against (default: 20 D_sim, the success table's hardest row)."""
    target_radius: float = 5.0
    """delta (paper: 5)."""
    t_max: float = 500.0
    """T_max, the time limit the chance counts within (paper: 500)."""
    dt: float = 1.0
    """Control step of the programme, time units: a shorter one adds interpolation diffusion per unit time."""
    discount: float = 0.002
    """lambda, per time unit: 1% more chance of success is worth 1 / (100 lambda) = 5 time units of arrival."""
    directions: int = 26
    """Candidate swimming directions per maximisation (a Fibonacci lattice on the sphere), besides the ascent
    direction of the spread value."""

    def __post_init__(self) -> None:
        check_range("swim_speed", self.swim_speed, 0.0, 100.0, lo_open=True)
        check_range("noise_D", self.noise_D, 0.0, 1e3)
        check_range("target_radius", self.target_radius, 0.0, 1e6, lo_open=True)
        check_range("t_max", self.t_max, 0.0, 1e6, lo_open=True)
        check_range("dt", self.dt, 0.0, self.t_max, lo_open=True)
        check_range("discount", self.discount, 0.0, 10.0)
        if not isinstance(self.directions, (int, np.integer)) or not 6 <= self.directions <= 1000:
            raise ConfigError("directions", self.directions, "an integer in [6, 1000]")


@dataclass
class SuccessField:
    """V_K on the grid and the policy that maximises it."""

    flow: CapillaryFlow
    problem: SuccessProblem
    value: np.ndarray
    """V_K at the grid samples, shape grid.shape; wall samples hold their nearest fluid sample's value."""
    spread: np.ndarray
    """G V_K, the same way filled: the field whose value at the end of the drift the policy maximises."""

    def __post_init__(self) -> None:
        self._kernel_args = None

    def at(self, x: np.ndarray) -> np.ndarray:
        """V_K at positions (..., 3): about the chance of arriving within T_max (discounted by exp(-lambda T))."""
        return trilinear(self.flow.grid, self.value, np.asarray(x, dtype=float))

    def direction(self, x: np.ndarray) -> np.ndarray:
        """The maximising unit direction at positions (N, 3), by the programme's step at x itself."""
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1, 3))
        if len(x) == 0:
            return np.zeros((0, 3))
        if self._kernel_args is None:
            warp_init.init()
            self._kernel_args = [wp.array(self.spread, dtype=float, device="cpu"),
                                 *move_args(self.flow, self.problem, "cpu")]
        out = wp.zeros(len(x), dtype=wp.vec3, device="cpu")
        wp.launch(eval_success_control, dim=len(x), inputs=[wp.array(x, dtype=wp.vec3, device="cpu"), out,
                                                            *self._kernel_args], device="cpu")
        return out.numpy().astype(float)


def solve_success(flow: CapillaryFlow, problem: SuccessProblem | None = None, device: str = "cpu",
                  cache: bool = True, progress: bool = True) -> SuccessField:
    """The dynamic programme of the module docstring for ``problem`` in ``flow`` (cached by its inputs)."""
    pr = problem or SuccessProblem()
    g = flow.grid
    fluid = flow.sdf < 0
    target = target_ball(flow, flow.target, pr.target_radius)[0]
    key = hashlib.sha256(json.dumps({"v": SOLVER_VERSION, "grid": g.to_dict(), "problem": pr.__dict__,
                                     "target": np.asarray(flow.target).tolist()}).encode())
    key.update(flow.sdf.tobytes())
    key.update(flow.velocity.tobytes())
    path = cache_dir() / f"success-{key.hexdigest()[:24]}.npz"
    if cache and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return SuccessField(flow, pr, z["value"], z["spread"])

    warp_init.init(device)
    # Explicit heat steps of variance D dt per axis: a = D dt / (2 n h^2) per substep, stable for 6 a <= 1.
    substeps = max(1, int(np.ceil(6.0 * pr.noise_D * pr.dt / (2.0 * 0.9 * g.spacing ** 2))))
    a = pr.noise_D * pr.dt / (2.0 * substeps * g.spacing ** 2)
    _, near = ndimage.distance_transform_edt(~fluid, return_indices=True)
    nearest = np.ravel_multi_index(tuple(near), g.shape)
    shape = wp.vec3i(*g.shape)

    def cells(mask: np.ndarray) -> wp.array:
        return wp.array(np.flatnonzero(mask).astype(np.int32), dtype=wp.int32, device=device)

    fluid_cells, free_cells, wall_cells = cells(fluid), cells(fluid & ~target), cells(~fluid)
    wall_nearest = wp.array(nearest.ravel()[~fluid.ravel()].astype(np.int32), dtype=wp.int32, device=device)
    fluid_wp = wp.array(fluid.astype(np.int32), dtype=wp.int32, device=device)
    args = [*move_args(flow, pr, device), float(np.exp(-pr.discount * pr.dt))]
    value = wp.array(target.astype(np.float32), dtype=float, device=device)  # 1 in the target, 0 in the walls
    spread = wp.zeros_like(value)
    scratch = wp.zeros_like(value)

    def fill_walls(field: wp.array) -> None:
        wp.launch(eval_wall_fill, dim=wall_cells.shape[0], inputs=[wall_cells, wall_nearest, field, shape],
                  device=device)

    def spread_value() -> None:
        wp.copy(spread, value)
        for _ in range(substeps):
            wp.launch(integrate_heat, dim=fluid_cells.shape[0], inputs=[fluid_cells, spread, fluid_wp, scratch, a,
                                                                         shape], device=device)
            wp.copy(spread, scratch)
        fill_walls(spread)

    steps = int(np.ceil(pr.t_max / pr.dt - 1e-9))
    for _ in progress_bar(range(steps), desc=f"success-optimal control (D={pr.noise_D:g}; cached after)",
                          unit="step", enabled=progress):
        spread_value()
        wp.launch(integrate_success, dim=free_cells.shape[0], inputs=[free_cells, spread, value, *args],
                  device=device)
    spread_value()
    fill_walls(value)
    result = SuccessField(flow, pr, value.numpy(), spread.numpy())
    if cache:
        write_cache(path, value=result.value, spread=result.spread)
    return result


class SuccessOptimalPolicy:
    """The position policy that maximises the chance of arriving within T_max under the noise it was solved for."""

    name = "max-success"

    def __init__(self, flow: CapillaryFlow, progress: bool = True, **problem) -> None:
        self.flow = flow
        self.field = solve_success(flow, SuccessProblem(**problem), progress=progress)

    def success_chance(self, x: np.ndarray) -> np.ndarray:
        """V_K(x): the programme's (discounted, slightly pessimistic) chance of arriving from positions (..., 3)."""
        return self.field.at(x)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.field.direction(x)


def make_policy(flow: CapillaryFlow, **options) -> SuccessOptimalPolicy:
    """Factory registered as "max-success"; options: the fields of SuccessProblem, and progress."""
    return SuccessOptimalPolicy(flow, **options)
