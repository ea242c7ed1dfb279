"""Grid sampling in Warp: one ``Grid`` struct for the device and the ``@wp.func`` samplers every kernel shares.

The SDE world, the time-optimal and success-optimal solvers and the DPD walls, bodies and force fields all read
fields on the same kind of grid as ``abf_ros.geometry.grid.Grid`` describes on the host (samples at
``lower + i h``; a periodic axis wraps, a bounded one clamps to its outer samples). ``warp_grid`` packs that grid
into ``Grid``, so a kernel takes one argument instead of the five of (lower, length, h, shape, periodic). No
simulator here: the policies that sample a field on a hardware host import this module, not the SDE world.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from abf_ros.geometry import grid as host
from abf_ros.periodic import minimum_image_wp

wp.set_module_options({"enable_backward": False})  # nothing here is differentiated


@wp.struct
class Grid:
    """A uniform grid as kernels see it, in simulation length units (``warp_grid`` builds it)."""

    lower: wp.vec3
    """Position of sample (0, 0, 0)."""
    length: wp.vec3
    """Domain length per axis: n h along a periodic axis, (n - 1) h along a bounded one."""
    h: float
    """Distance between neighbouring samples."""
    shape: wp.vec3i
    """Number of samples along x, y, z."""
    periodic: wp.vec3i
    """1 where the axis wraps around, 0 where it is bounded."""


def warp_grid(grid: host.Grid) -> Grid:
    """The device form of a host grid (float32 positions and spacing)."""
    g = Grid()
    g.lower = wp.vec3(*grid.lower)
    g.length = wp.vec3(*grid.lengths)
    g.h = float(grid.spacing)
    g.shape = wp.vec3i(*grid.shape)
    g.periodic = wp.vec3i(*(int(p) for p in grid.periodic))
    return g


@wp.func
def stencil_axis(x: float, lower: float, h: float, n: int, periodic: int):
    """Along one axis: the two sample indices around x (wrapped or clamped) and the weight of the upper one."""
    s = (x - lower) / h
    if periodic != 0:
        fl = wp.floor(s)
        i0 = int(fl) % n
        if i0 < 0:
            i0 += n
        i1 = i0 + 1
        if i1 == n:
            i1 = 0
        return i0, i1, s - fl
    s = wp.clamp(s, 0.0, float(n - 1))
    i0 = wp.min(int(s), n - 2)
    return i0, i0 + 1, s - float(i0)


@wp.func
def sample(grid: Grid, field: wp.array3d(dtype=Any), x: wp.vec3):
    """Trilinear value at x of a field on ``grid``: the SDF (float), the velocity (vec3) or a packed vec4 (one
    generic body; Warp specialises it per dtype)."""
    x0, x1, fx = stencil_axis(x[0], grid.lower[0], grid.h, grid.shape[0], grid.periodic[0])
    y0, y1, fy = stencil_axis(x[1], grid.lower[1], grid.h, grid.shape[1], grid.periodic[1])
    z0, z1, fz = stencil_axis(x[2], grid.lower[2], grid.h, grid.shape[2], grid.periodic[2])
    gx = 1.0 - fx
    gy = 1.0 - fy
    gz = 1.0 - fz
    return (gx * (gy * (gz * field[x0, y0, z0] + fz * field[x0, y0, z1])
                  + fy * (gz * field[x0, y1, z0] + fz * field[x0, y1, z1]))
            + fx * (gy * (gz * field[x1, y0, z0] + fz * field[x1, y0, z1])
                    + fy * (gz * field[x1, y1, z0] + fz * field[x1, y1, z1])))


@wp.func
def wrap_position(grid: Grid, x: wp.vec3) -> wp.vec3:
    """x mapped into the primary image along each periodic axis (bounded axes unchanged)."""
    y = x
    for a in range(3):
        if grid.periodic[a] != 0:
            r = wp.mod(x[a] - grid.lower[a], grid.length[a])
            if r < 0.0:
                r += grid.length[a]
            y[a] = grid.lower[a] + r
    return y


@wp.func
def in_domain(grid: Grid, x: wp.vec3) -> bool:
    """Inside the grid's box along every bounded axis (beyond it the clamped SDF would read as fluid)."""
    for a in range(3):
        if grid.periodic[a] == 0 and (x[a] < grid.lower[a] or x[a] > grid.lower[a] + grid.length[a]):
            return False
    return True


@wp.func
def offset_to(grid: Grid, x: wp.vec3, target: wp.vec3) -> wp.vec3:
    """x - target, by the nearest periodic image."""
    return minimum_image_wp(x - target, grid.length, grid.periodic)
