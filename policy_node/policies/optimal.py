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

from abf_ros.errors import ConfigError, check_range
from abf_ros.geometry.grid import Grid, trilinear
from abf_ros.geometry.world import CapillaryFlow
from sim_node.worlds.sde import in_domain, offset_to, sample_scalar, stencil_axis, wrap_position

#: Bump when the solver changes, so cached fields computed by an older one are not reused.
SOLVER_VERSION = 1
#: Stands for "not reached (yet)"; finite so that trilinear weights of zero stay zero.
UNREACHED = 1e30


def cache_dir() -> Path:
    """Where computed travel-time fields are kept: $ABF_ROS_CACHE, else ~/.cache/abf-ros."""
    return Path(os.environ.get("ABF_ROS_CACHE", Path.home() / ".cache" / "abf-ros"))


@wp.func
def sample_reached(time: wp.array3d(dtype=float), x: wp.vec3, lower: wp.vec3, h: float, shape: wp.vec3i,
                   periodic: wp.vec3i) -> float:
    """Trilinear T at x over the reached corners only (weights renormalised), UNREACHED if they weigh < 1/4.

    Blending with the 1e30 of unreached corners would give huge but finite values that then creep down forever;
    requiring all corners reached stalls the front where it meets walls at an angle.
    """
    x0, x1, fx = stencil_axis(x[0], lower[0], h, shape[0], periodic[0])
    y0, y1, fy = stencil_axis(x[1], lower[1], h, shape[1], periodic[1])
    z0, z1, fz = stencil_axis(x[2], lower[2], h, shape[2], periodic[2])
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


@wp.kernel
def integrate_travel_time(
    order: wp.array(dtype=wp.int32),
    time: wp.array3d(dtype=float),
    control: wp.array3d(dtype=wp.vec3),
    change: wp.array(dtype=float),
    velocity: wp.array3d(dtype=wp.vec3),
    sdf: wp.array3d(dtype=float),
    candidates: wp.array(dtype=wp.vec3),
    lower: wp.vec3,
    length: wp.vec3,
    h: float,
    shape: wp.vec3i,
    periodic: wp.vec3i,
    swim_speed: float,
    flow_scale: float,
    reach: float,
    target: wp.vec3,
    target_radius: float,
):
    """One in-place semi-Lagrangian update of T at each fluid cell listed in ``order`` (a sweep)."""
    c = order[wp.tid()]
    k = c % shape[2]
    j = (c / shape[2]) % shape[1]
    i = c / (shape[2] * shape[1])
    t0 = time[i, j, k]
    x = lower + h * wp.vec3(float(i), float(j), float(k))
    u = flow_scale * velocity[i, j, k]
    # -grad T by central (or, next to unreached cells, one-sided) differences: the HJB's own optimal control.
    g = wp.vec3(0.0, 0.0, 0.0)
    idx = wp.vec3i(i, j, k)
    for a in range(3):
        lo_i = idx
        hi_i = idx
        lo_i[a] = idx[a] - 1
        hi_i[a] = idx[a] + 1
        ok_lo = wp.int32(1)
        ok_hi = wp.int32(1)
        if periodic[a] != 0:
            lo_i[a] = (lo_i[a] + shape[a]) % shape[a]
            hi_i[a] = hi_i[a] % shape[a]
        else:
            if lo_i[a] < 0:
                ok_lo = 0
                lo_i[a] = idx[a]
            if hi_i[a] >= shape[a]:
                ok_hi = 0
                hi_i[a] = idx[a]
        t_lo = time[lo_i[0], lo_i[1], lo_i[2]]
        t_hi = time[hi_i[0], hi_i[1], hi_i[2]]
        ok_lo = wp.where(t_lo < 1e29, ok_lo, 0)
        ok_hi = wp.where(t_hi < 1e29, ok_hi, 0)
        if ok_lo != 0 and ok_hi != 0:
            g[a] = (t_hi - t_lo) / (2.0 * h)
        elif ok_hi != 0 and t0 < 1e29:
            g[a] = (t_hi - t0) / h
        elif ok_lo != 0 and t0 < 1e29:
            g[a] = (t0 - t_lo) / h
    best = t0
    best_p = control[i, j, k]
    n = candidates.shape[0]
    for m in range(n + 1):
        p = wp.vec3(0.0, 0.0, 0.0)
        if m < n:
            p = candidates[m]
        else:
            gl = wp.length(g)
            if gl == 0.0:
                continue
            p = -g / gl
        v = u + swim_speed * p
        speed = wp.length(v)
        if speed < 1e-9:
            continue
        tau = reach * h / speed
        # Entering the target ball on the way is the end: the exact sub-step time, not the grid's nearest sample.
        d0 = offset_to(x, target, length, periodic)
        bq = wp.dot(d0, v)
        disc = bq * bq - speed * speed * (wp.dot(d0, d0) - target_radius * target_radius)
        if disc >= 0.0:
            s_hit = (-bq - wp.sqrt(disc)) / (speed * speed)
            if s_hit >= 0.0 and s_hit <= tau:
                if s_hit < best:
                    best = s_hit
                    best_p = p
                continue
        foot = wrap_position(x + tau * v, lower, length, periodic)
        if not in_domain(foot, lower, length, periodic):
            continue
        if sample_scalar(sdf, foot, lower, h, shape, periodic) >= 0.0:
            continue
        val = tau + sample_reached(time, foot, lower, h, shape, periodic)
        if val < best:
            best = val
            best_p = p
    if best < t0:
        time[i, j, k] = best
        control[i, j, k] = best_p
        wp.atomic_max(change, 0, wp.min(t0 - best, 1e29))


def _lattice_directions() -> np.ndarray:
    d = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)],
                 dtype=float)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@dataclass
class TravelTime:
    """T*(x) and the control that achieves it, on the flow's grid."""

    grid: Grid
    fluid: np.ndarray
    """Which samples lie inside the vessels (sdf < 0), shape grid.shape."""
    time: np.ndarray
    """T* at the grid samples, shape grid.shape; inf where the target cannot be reached (or outside)."""
    control: np.ndarray
    """Unit optimal direction p at the samples, shape grid.shape + (3,); zero where T* is inf."""
    swim_speed: float
    """U the field was solved for."""
    sweeps: int
    """Sweeps the solver needed."""

    def __post_init__(self) -> None:
        # Wall samples take their nearest fluid sample's values, so trilinear sampling next to a wall blends only
        # fluid values; unreached fluid samples keep UNREACHED, so blending with them reads as unreachable.
        self._time_filled = np.where(np.isfinite(self.time), self.time, UNREACHED)
        self._control_filled = self.control
        solid = ~self.fluid
        if solid.any() and not solid.all():
            _, near = ndimage.distance_transform_edt(solid, return_indices=True)
            self._time_filled = self._time_filled[tuple(near)]
            self._control_filled = self.control[tuple(near)]

    def at(self, x: np.ndarray) -> np.ndarray:
        """T*(x) at positions (..., 3), trilinear; inf where the target cannot be reached."""
        t = trilinear(self.grid, self._time_filled, x)
        return np.where(t < 1e29, t, np.inf)

    def direction(self, x: np.ndarray) -> np.ndarray:
        """The optimal unit direction at positions (N, 3) (zero where the target is unreachable)."""
        p = trilinear(self.grid, self._control_filled, np.asarray(x, dtype=float).reshape(-1, 3))
        n = np.linalg.norm(p, axis=1, keepdims=True)
        return np.where(n > 0, p / np.where(n > 0, n, 1.0), 0.0)


def solve_travel_time(flow: CapillaryFlow, swim_speed: float, target: np.ndarray | None = None,
                      target_radius: float = 5.0, with_flow: bool = True, tolerance: float = 1e-4,
                      max_sweeps: int = 2000, reach: float = 2.0, cache: bool = True,
                      progress: bool = False) -> TravelTime:
    """T*(x) of reaching the ball |x - target| < target_radius under dx/dt = u + U p (u = 0 if not with_flow).

    ``tolerance`` (time units) stops the sweeps once no sample improves by more; ``max_sweeps`` bounds them.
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
        with np.load(path) as z:
            return TravelTime(g, flow.sdf < 0, z["time"], z["control"], float(swim_speed), int(z["sweeps"]))

    fluid = flow.sdf < 0
    pts = g.points()
    d = pts - target
    for a in range(3):
        if g.periodic[a]:
            d[..., a] -= g.lengths[a] * np.round(d[..., a] / g.lengths[a])
    dist = np.linalg.norm(d, axis=-1)
    in_target = fluid & (dist < target_radius)
    if not in_target.any():  # the ball is smaller than a cell: seed the sample nearest the target
        in_target.flat[np.argmin(np.where(fluid, dist, np.inf))] = True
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
    args = [time_wp, ctrl_wp, change, vel_wp, sdf_wp, cand_wp, wp.vec3(*g.lower), wp.vec3(*g.lengths),
            float(g.spacing), wp.vec3i(*g.shape), wp.vec3i(*(int(p) for p in g.periodic)), float(swim_speed),
            1.0 if with_flow else 0.0, float(reach), wp.vec3(*target), float(target_radius)]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=max_sweeps, desc=f"travel time (U={swim_speed:g})", unit="sweep", leave=False)
    sweeps = 0
    quiet = 0
    while sweeps < max_sweeps:
        change.zero_()
        wp.launch(integrate_travel_time, dim=len(cells), inputs=[orders[sweeps % 8], *args], device=dev)
        sweeps += 1
        delta = float(change.numpy()[0])
        if bar is not None:
            bar.update(1)
            bar.set_postfix(change=f"{delta:.2g}")
        quiet = quiet + 1 if delta < tolerance else 0
        if quiet >= 8:  # a full round of the 8 orders changed nothing
            break
    if bar is not None:
        bar.close()
    time = time_wp.numpy().astype(np.float64)
    control = ctrl_wp.numpy()
    unreached = ~fluid | (time >= 1e29)
    time[unreached] = np.inf
    control[unreached] = 0.0
    result = TravelTime(g, fluid, time, control, float(swim_speed), sweeps)
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez_compressed(tmp, time=time, control=control, sweeps=sweeps)
        tmp.replace(path)
    return result


class OptimalControlPolicy:
    """The time-optimal policy p = -grad T*/|grad T*| for swimming speed U, and T* itself (``travel_time``)."""

    name = "optimal-control"

    def __init__(self, flow: CapillaryFlow, swim_speed: float = 0.2, target: np.ndarray | None = None,
                 target_radius: float = 5.0, progress: bool = False) -> None:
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
