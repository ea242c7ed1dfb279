"""The time-optimal baseline: Zermelo's navigation problem in the network's Stokes flow, solved on its grid.

A swimmer that moves with dx/dt = u(x) + U p, |p| = 1, reaches the target ball (radius delta) no sooner than
the least travel time T*(x), the viscosity solution of the stationary Hamilton-Jacobi-Bellman equation

    U |grad T| - u . grad T = 1,    T = 0 in the target ball,

and the control that achieves it is p = -grad T / |grad T|. We solve it by semi-Lagrangian value iteration on the
fluid cells, T(x) = min_p [tau + T(x + tau (u(x) + U p))] with tau = h / |u + U p| (one cell per update), which,
unlike a graph search on a neighbour stencil, can steer at any angle: a weak swimmer (U = 0.2 against flows
near 1) can only cross streamlines at small angles, and a stencil would forbid them. The minimum runs over
26 lattice directions plus the current -grad T; updates sweep in place in the 8 axis orders (fast sweeping,
serial on Warp's CPU backend, so the answer does not depend on the machine). The minimising p of the last sweep
is the policy (trilinear on the grid, then normalised).

With zero flow and U = 1, T* is the geodesic distance through the vessel lumen: the same solver gives the simple
baseline (``policy_node.policies.simple.GeodesicPolicy``). Results are cached by a hash of their inputs in
``$ABF_ROS_CACHE`` (default ``~/.cache/abf-ros``), since the retina takes minutes.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp
from scipy import ndimage

from abf_ros import warp_init
from abf_ros.errors import ConfigError, check_range
from abf_ros.geometry.grid import trilinear
from abf_ros.geometry.sampling import Grid, in_domain, offset_to, sample, stencil_axis, warp_grid, wrap_position
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.periodic import minimum_image
from abf_ros.progress import progress as progress_bar

#: Bump when the solver changes, so cached fields computed by an older one are not reused.
SOLVER_VERSION = 5
#: Edge of the blocks of samples whose changes the sweeps track (see integrate_travel_time).
BLOCK = wp.constant(4)
#: Stands for "not reached (yet)"; finite so that trilinear weights of zero stay zero.
UNREACHED = 1e30


def cache_dir() -> Path:
    """Where computed travel-time fields are kept: $ABF_ROS_CACHE, else ~/.cache/abf-ros."""
    return Path(os.environ.get("ABF_ROS_CACHE", Path.home() / ".cache" / "abf-ros"))


def write_cache(path: Path, **arrays) -> None:
    """Save a computed field under ``path`` whole or not at all (a killed run leaves no truncated cache file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def target_ball(flow: CapillaryFlow, target: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fluid samples inside the target ball (grid.shape bool; the sample nearest the target if the ball holds
    none), with each sample's offset from the target by the nearest periodic image and its length."""
    g = flow.grid
    fluid = flow.sdf < 0
    d = minimum_image(g.points() - target, g.lengths, g.periodic)
    dist = np.linalg.norm(d, axis=-1)
    inside = fluid & (dist < radius)
    if not inside.any():  # the ball is smaller than a cell: seed the sample nearest the target
        inside.flat[np.argmin(np.where(fluid, dist, np.inf))] = True
    return inside, d, dist


@wp.func
def sample_reached(grid: Grid, time: wp.array3d(dtype=float), x: wp.vec3) -> float:
    """Trilinear T at x over the reached corners only (weights renormalised), UNREACHED if they weigh < 1/4.

    Blending with the 1e30 of unreached corners would give huge but finite values that then creep down forever;
    requiring all corners reached stalls the front where it meets walls at an angle.
    """
    x0, x1, fx = stencil_axis(x[0], grid.lower[0], grid.h, grid.shape[0], grid.periodic[0])
    y0, y1, fy = stencil_axis(x[1], grid.lower[1], grid.h, grid.shape[1], grid.periodic[1])
    z0, z1, fz = stencil_axis(x[2], grid.lower[2], grid.h, grid.shape[2], grid.periodic[2])
    acc = wp.float32(0.0)
    wsum = wp.float32(0.0)
    for c in range(8):
        cx = c & 1
        cy = (c >> 1) & 1
        cz = (c >> 2) & 1
        w = wp.where(cx == 1, fx, 1.0 - fx) * wp.where(cy == 1, fy, 1.0 - fy) * wp.where(cz == 1, fz, 1.0 - fz)
        v = time[wp.where(cx == 1, x1, x0), wp.where(cy == 1, y1, y0), wp.where(cz == 1, z1, z0)]
        if v < 1e29:
            acc += w * v
            wsum += w
    if wsum < 0.25:
        return 1e30
    return acc / wsum


@wp.func
def descent_direction(grid: Grid, time: wp.array3d(dtype=float), x: wp.vec3) -> wp.vec3:
    """-grad T / |grad T| at x by central (next to unreached samples, one-sided) differences; zero if unknown."""
    h = grid.h
    t0 = sample_reached(grid, time, x)
    g = wp.vec3(0.0, 0.0, 0.0)
    for a in range(3):
        e = wp.vec3(0.0, 0.0, 0.0)
        e[a] = h
        xl = wrap_position(grid, x - e)
        xh = wrap_position(grid, x + e)
        t_lo = wp.where(in_domain(grid, xl), sample_reached(grid, time, xl), 1e30)
        t_hi = wp.where(in_domain(grid, xh), sample_reached(grid, time, xh), 1e30)
        if t_lo < 1e29 and t_hi < 1e29:
            g[a] = (t_hi - t_lo) / (2.0 * h)
        elif t_hi < 1e29 and t0 < 1e29:
            g[a] = (t_hi - t0) / h
        elif t_lo < 1e29 and t0 < 1e29:
            g[a] = (t0 - t_lo) / h
    gl = wp.length(g)
    if gl == 0.0:
        return g
    return -g / gl


@wp.func
def best_control(x: wp.vec3, u: wp.vec3, time: wp.array3d(dtype=float), velocity: wp.array3d(dtype=wp.vec3),
                 flow_scale: float, sdf: wp.array3d(dtype=float), candidates: wp.array(dtype=wp.vec3), grid: Grid,
                 swim_speed: float, reach: float, target: wp.vec3, target_radius: float) -> wp.vec4:
    """min over p of tau + T(x + tau (u + U p)), and its p, as (T, p_x, p_y, p_z); T = 1e30 if none is admissible.

    p runs over the candidates and -grad T. tau moves ``reach`` cells with the velocity at the move's midpoint
    (second order along the characteristic: a swimmer drifting into faster flow speeds up on the way); a move
    whose foot leaves the vessel is not admissible. (Shorter moves next to walls were tried: with the reached-
    corner renormalisation they leak information and underestimate T by up to 20 %.) Entering the target ball on
    the way ends the move there.
    """
    best = wp.vec4(1e30, 0.0, 0.0, 0.0)
    n = candidates.shape[0]
    d0 = offset_to(grid, x, target)
    for m in range(n + 1):
        p = wp.vec3(0.0, 0.0, 0.0)
        if m < n:
            p = candidates[m]
        else:
            p = descent_direction(grid, time, x)
            if wp.length(p) == 0.0:
                continue
        v = u + swim_speed * p
        speed = wp.length(v)
        if speed < 1e-9:
            continue
        tau = reach * grid.h / speed
        bq = wp.dot(d0, v)
        disc = bq * bq - speed * speed * (wp.dot(d0, d0) - target_radius * target_radius)
        if disc >= 0.0:
            s_hit = (-bq - wp.sqrt(disc)) / (speed * speed)
            if s_hit >= 0.0 and s_hit <= tau:
                if s_hit < best[0]:
                    best = wp.vec4(s_hit, p[0], p[1], p[2])
                continue
        mid = wrap_position(grid, x + 0.5 * tau * v)
        vm = flow_scale * sample(grid, velocity, mid) + swim_speed * p
        foot = wrap_position(grid, x + tau * vm)
        if not in_domain(grid, foot):
            continue
        if sample(grid, sdf, foot) >= 0.0:
            continue
        val = tau + sample_reached(grid, time, foot)
        if val < best[0]:
            best = wp.vec4(val, p[0], p[1], p[2])
    return best


@wp.kernel
def integrate_travel_time(
    order: wp.array(dtype=wp.int32),
    sweep: int,
    time: wp.array3d(dtype=float),
    control: wp.array3d(dtype=wp.vec3),
    last_update: wp.array(dtype=wp.int32),
    block_changed: wp.array3d(dtype=wp.int32),
    change: wp.array(dtype=float),
    velocity: wp.array3d(dtype=wp.vec3),
    sdf: wp.array3d(dtype=float),
    candidates: wp.array(dtype=wp.vec3),
    grid: Grid,
    swim_speed: float,
    flow_scale: float,
    reach: float,
    target: wp.vec3,
    target_radius: float,
    tolerance: float,
):
    """One in-place semi-Lagrangian update of T at each fluid sample listed in ``order`` (sweep number ``sweep``).

    A sample is skipped when no block of BLOCK^3 samples around it (the blocks its update reads) changed by more
    than ``tolerance`` since its own last update: most of a network converges long before the last sweep.
    """
    shape = grid.shape
    m = order[wp.tid()]
    k = m % shape[2]
    j = (m / shape[2]) % shape[1]
    i = m / (shape[2] * shape[1])
    nb = wp.vec3i(block_changed.shape[0], block_changed.shape[1], block_changed.shape[2])
    bi = wp.vec3i(i / BLOCK, j / BLOCK, k / BLOCK)
    fresh = wp.int32(0)
    for c in range(27):
        o = wp.vec3i(c % 3 - 1, (c / 3) % 3 - 1, c / 9 - 1)
        q = wp.vec3i(0, 0, 0)
        inside = wp.int32(1)
        for a in range(3):
            q[a] = bi[a] + o[a]
            if grid.periodic[a] != 0:
                q[a] = (q[a] + nb[a]) % nb[a]
            elif q[a] < 0 or q[a] >= nb[a]:
                inside = 0
        if inside != 0:
            fresh = wp.max(fresh, block_changed[q[0], q[1], q[2]])
    if fresh < last_update[m] and sweep > 8:
        return
    last_update[m] = sweep
    t0 = time[i, j, k]
    x = grid.lower + grid.h * wp.vec3(float(i), float(j), float(k))
    b = best_control(x, flow_scale * velocity[i, j, k], time, velocity, flow_scale, sdf, candidates, grid,
                     swim_speed, reach, target, target_radius)
    if b[0] < t0:
        time[i, j, k] = b[0]
        control[i, j, k] = wp.vec3(b[1], b[2], b[3])
        if t0 - b[0] > tolerance:
            block_changed[bi[0], bi[1], bi[2]] = sweep
            wp.atomic_max(change, 0, wp.min(t0 - b[0], 1e29))


@wp.kernel
def eval_optimal_control(
    x: wp.array(dtype=wp.vec3),
    direction: wp.array(dtype=wp.vec3),
    time: wp.array3d(dtype=float),
    velocity: wp.array3d(dtype=wp.vec3),
    sdf: wp.array3d(dtype=float),
    candidates: wp.array(dtype=wp.vec3),
    grid: Grid,
    swim_speed: float,
    flow_scale: float,
    reach: float,
    target: wp.vec3,
    target_radius: float,
):
    """The policy at arbitrary positions: the same one-step minimisation as the solver, on the converged T."""
    i = wp.tid()
    xi = x[i]
    u = flow_scale * sample(grid, velocity, xi)
    b = best_control(xi, u, time, velocity, flow_scale, sdf, candidates, grid, swim_speed, reach, target,
                     target_radius)
    direction[i] = wp.where(b[0] < 1e29, wp.vec3(b[1], b[2], b[3]), wp.vec3(0.0, 0.0, 0.0))


def _lattice_directions() -> np.ndarray:
    d = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)],
                 dtype=float)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@dataclass
class TravelTime:
    """T*(x) on the flow's grid, and the policy that achieves it."""

    flow: CapillaryFlow
    """The world it was solved in."""
    time: np.ndarray
    """T* at the grid samples, shape grid.shape; inf where the target cannot be reached (or outside)."""
    control: np.ndarray
    """The minimising unit direction at the samples, shape grid.shape + (3,); zero where T* is inf."""
    swim_speed: float
    """U the field was solved for."""
    with_flow: bool
    """False: the flow was ignored (then T* is the geodesic distance divided by U)."""
    target: np.ndarray
    """Centre of the target ball, (3,)."""
    target_radius: float
    """Radius of the target ball."""
    reach: float
    """Cells a semi-Lagrangian step moves."""
    sweeps: int
    """Sweeps the solver needed."""

    def __post_init__(self) -> None:
        # Wall samples take their nearest fluid sample's values, so trilinear sampling next to a wall blends only
        # fluid values; unreached fluid samples stay unreached.
        fluid = self.flow.sdf < 0
        self._time_filled = np.where(np.isfinite(self.time), self.time, UNREACHED)
        if (~fluid).any() and fluid.any():
            _, near = ndimage.distance_transform_edt(~fluid, return_indices=True)
            self._time_filled = self._time_filled[tuple(near)]
        self._kernel_args = None

    def filled(self) -> np.ndarray:
        """T* on every grid sample, float32: wall samples hold their nearest fluid sample's value and unreachable
        ones the largest reached value, so that any trilinear sampler may blend it (the SDE engine's shaping
        potential, see ``sim_node.worlds.sde.SDEWorld``)."""
        reached = self._time_filled < 1e29
        worst = float(self._time_filled[reached].max()) if reached.any() else 0.0
        return np.where(reached, self._time_filled, worst).astype(np.float32)

    def at(self, x: np.ndarray) -> np.ndarray:
        """T*(x) at positions (..., 3): trilinear over the reachable samples around x (weights renormalised, as
        in the solver), inf where they weigh less than half."""
        g = self.flow.grid
        reached = (self._time_filled < 1e29).astype(np.float64)
        w = trilinear(g, reached, x)
        t = trilinear(g, np.where(reached > 0, self._time_filled, 0.0), x)
        return np.where(w >= 0.5, t / np.maximum(w, 1e-12), np.inf)

    def direction(self, x: np.ndarray) -> np.ndarray:
        """The optimal unit direction at positions (N, 3): the solver's one-step minimisation at x itself (not an
        interpolation of the grid's controls, which blurs the sharp turns at bifurcations); zero if unreachable."""
        x = np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1, 3))
        if self._kernel_args is None:
            warp_init.init()
            t = np.where(np.isfinite(self.time), self.time, UNREACHED).astype(np.float32)
            self._kernel_args = [
                wp.array(t, dtype=float, device="cpu"), wp.array(self.flow.velocity, dtype=wp.vec3, device="cpu"),
                wp.array(self.flow.sdf, dtype=float, device="cpu"),
                wp.array(_lattice_directions(), dtype=wp.vec3, device="cpu"), warp_grid(self.flow.grid),
                float(self.swim_speed), 1.0 if self.with_flow else 0.0, float(self.reach), wp.vec3(*self.target),
                float(self.target_radius)]
        if len(x) == 0:
            return np.zeros((0, 3))
        xs = wp.array(x, dtype=wp.vec3, device="cpu")
        out = wp.zeros(len(x), dtype=wp.vec3, device="cpu")
        wp.launch(eval_optimal_control, dim=len(x), inputs=[xs, out, *self._kernel_args], device="cpu")
        return out.numpy().astype(float)


def solve_travel_time(flow: CapillaryFlow, swim_speed: float, target: np.ndarray | None = None,
                      target_radius: float = 5.0, with_flow: bool = True, tolerance: float = 1e-4,
                      max_sweeps: int = 2000, reach: float = 2.0, cache: bool = True,
                      progress: bool = True) -> TravelTime:
    """T*(x) of reaching the ball |x - target| < target_radius under dx/dt = u + U p (u = 0 if not with_flow).

    ``tolerance`` (time units) stops the sweeps once no sample improves by more; ``max_sweeps`` bounds them.
    ``progress``: a bar on a terminal (minutes on the retina's first use, ``abf_ros.progress``).
    """
    check_range("swim_speed", swim_speed, 0.0, 100.0, lo_open=True)
    check_range("target_radius", target_radius, 0.0, 1e6, lo_open=True)
    check_range("tolerance", tolerance, 0.0, None, lo_open=True)
    target = flow.target if target is None else np.asarray(target, dtype=float).reshape(3)
    if flow.sdf_at(target) >= 0:
        raise ConfigError("target", target.tolist(), "a position inside the vessels (sdf < 0)")
    g = flow.grid
    key = hashlib.sha256()
    key.update(json.dumps({"v": SOLVER_VERSION, "grid": g.to_dict(), "U": float(swim_speed), "target":
                           target.tolist(), "delta": float(target_radius), "flow": bool(with_flow),
                           "tol": float(tolerance), "max": int(max_sweeps),
                           "reach": float(reach)}).encode())
    key.update(flow.sdf.tobytes())
    if with_flow:
        key.update(flow.velocity.tobytes())
    path = cache_dir() / f"travel-time-{key.hexdigest()[:24]}.npz"
    if cache and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return TravelTime(flow, z["time"], z["control"], float(swim_speed), with_flow, target,
                              float(target_radius), float(reach), int(z["sweeps"]))

    warp_init.init()
    fluid = flow.sdf < 0
    in_target, d, dist = target_ball(flow, target, target_radius)
    t = np.where(in_target, 0.0, UNREACHED).astype(np.float32)
    t[~fluid] = UNREACHED
    ctrl = np.zeros((*g.shape, 3), dtype=np.float32)
    ctrl[in_target] = (-d[in_target] / np.maximum(dist[in_target, None], 1e-12)).astype(np.float32)
    cells = np.flatnonzero(fluid & ~in_target)
    ijk = np.stack(np.unravel_index(cells, g.shape), axis=1)
    orders = []
    for signs in np.ndindex(2, 2, 2):
        s = np.where(np.array(signs) == 0, 1, -1)
        orders.append(wp.array(cells[np.lexsort((s[2] * ijk[:, 2], s[1] * ijk[:, 1], s[0] * ijk[:, 0]))]
                               .astype(np.int32), dtype=wp.int32, device="cpu"))

    dev = "cpu"
    time_wp = wp.array(t, dtype=float, device=dev)
    ctrl_wp = wp.array(ctrl, dtype=wp.vec3, device=dev)
    vel_wp = wp.array(flow.velocity, dtype=wp.vec3, device=dev)
    sdf_wp = wp.array(flow.sdf, dtype=float, device=dev)
    cand_wp = wp.array(_lattice_directions(), dtype=wp.vec3, device=dev)
    change = wp.zeros(1, dtype=float, device=dev)
    last_update = wp.zeros(int(np.prod(g.shape)), dtype=wp.int32, device=dev)
    block_changed = wp.zeros(tuple(-(-n // BLOCK) for n in g.shape), dtype=wp.int32, device=dev)
    args = [time_wp, ctrl_wp, last_update, block_changed, change, vel_wp, sdf_wp, cand_wp, warp_grid(g),
            float(swim_speed), 1.0 if with_flow else 0.0, float(reach), wp.vec3(*target), float(target_radius),
            float(tolerance)]
    # Converged runs stop well before max_sweeps: the estimate is an upper bound.
    bar = progress_bar(total=max_sweeps, desc=f"travel time T* (U={swim_speed:g}; cached after)", unit="sweep",
                       enabled=progress)
    sweeps = 0
    quiet = 0
    while sweeps < max_sweeps:
        change.zero_()
        sweeps += 1
        wp.launch(integrate_travel_time, dim=len(cells), inputs=[orders[sweeps % 8], sweeps, *args], device=dev)
        delta = float(change.numpy()[0])
        bar.update(1)
        bar.set_postfix(change=f"{delta:.2g}", refresh=False)
        quiet = quiet + 1 if delta < tolerance else 0
        if quiet >= 8:  # a full round of the 8 orders changed nothing
            break
    bar.close()
    time = time_wp.numpy().astype(np.float64)
    control = ctrl_wp.numpy()
    unreached = ~fluid | (time >= 1e29)
    time[unreached] = np.inf
    control[unreached] = 0.0
    result = TravelTime(flow, time, control, float(swim_speed), with_flow, target, float(target_radius),
                        float(reach), sweeps)
    if cache:
        write_cache(path, time=time, control=control, sweeps=sweeps)
    return result


class OptimalControlPolicy:
    """The time-optimal policy p = -grad T*/|grad T*| for swimming speed U, and T* itself (``travel_time``)."""

    name = "optimal-control"

    def __init__(self, flow: CapillaryFlow, swim_speed: float = 0.2, target: np.ndarray | None = None,
                 target_radius: float = 5.0, progress: bool = True) -> None:
        self.flow = flow
        self.swim_speed = check_range("swim_speed", swim_speed, 0.0, 100.0, lo_open=True)
        self.field = solve_travel_time(flow, self.swim_speed, target, target_radius, progress=progress)

    def travel_time(self, x: np.ndarray) -> np.ndarray:
        """T*(x): the least time to the target from positions (..., 3), in simulation time units."""
        return self.field.at(x)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.field.direction(x)


def make_policy(flow: CapillaryFlow, **options) -> OptimalControlPolicy:
    """Factory registered as "optimal-control"; options: swim_speed, target, target_radius, progress."""
    return OptimalControlPolicy(flow, **options)
