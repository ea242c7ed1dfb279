"""Inlet and outlet: the cylinder that joins them through the periodic seam, and the check that the vessels
connect them.

The paper merges its network's SDF with two cylinders, the inlet and the outlet, that meet across the periodic
boundary, so fluid leaving through the outlet re-enters through the inlet and particle simulations need no
inflow or outflow. Here that is one capsule from the outlet to the image of the inlet one period further along
x: the inlet is upstream at low x, the outlet downstream at high x, and the flow runs along +x.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from abf_ros.errors import GeometryError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.tubes import Tubes, sdf_on_grid
from abf_ros.geometry.world import CapillaryFlow


def join_ports(inlet: np.ndarray, outlet: np.ndarray, radius: float, period_x: float) -> Tubes:
    """The capsule of ``radius`` from ``outlet`` to the image of ``inlet`` one period ``period_x`` along +x."""
    inlet, outlet = np.asarray(inlet, dtype=float), np.asarray(outlet, dtype=float)
    if not inlet[0] < outlet[0]:
        raise GeometryError(f"the inlet (x={inlet[0]:g}) must lie upstream of the outlet (x={outlet[0]:g}): "
                            "the flow runs along +x and re-enters through the seam")
    image = inlet + np.array([float(period_x), 0.0, 0.0])
    return Tubes(outlet[None], image[None], np.array([float(radius)]))


def check_connected(grid: Grid, sdf: np.ndarray, inlet: np.ndarray, outlet: np.ndarray) -> None:
    """GeometryError unless inlet and outlet are joined by fluid inside the domain (seams cut), i.e. the flow
    has a path through the network and not only through the periodic join."""
    labels, _ = ndimage.label(sdf < 0)
    cells = []
    for name, p in (("inlet", inlet), ("outlet", outlet)):
        idx = nearest_index(grid, p)
        if labels[idx] == 0:
            raise GeometryError(f"the {name} {np.round(p, 3).tolist()} is not inside a vessel (sdf >= 0 there)")
        cells.append(labels[idx])
    if cells[0] != cells[1]:
        raise GeometryError(f"the inlet {np.round(inlet, 3).tolist()} is not connected to the outlet "
                            f"{np.round(outlet, 3).tolist()} through the vessels: the network is broken (check "
                            "the mesh or mask, or the inlet/outlet points)")


def auto_ports(grid: Grid, sdf: np.ndarray, reach: float = 0.05) -> tuple[np.ndarray, np.ndarray, float]:
    """Inlet, outlet and port radius for a geometry that names none: the deepest fluid sample within ``reach``
    (a fraction of the domain length) of the network's upstream (low-x) end, the same at the downstream end, and
    the smaller of their depths."""
    fluid = sdf < 0
    cols = np.flatnonzero(fluid.any(axis=(1, 2)))
    if cols.size == 0:
        raise GeometryError("the geometry has no fluid sample (sdf < 0 nowhere)")
    m = max(1, int(np.ceil(reach * grid.shape[0])))
    points = []
    for sel in (slice(cols[0], cols[0] + m), slice(max(cols[-1] - m + 1, 0), cols[-1] + 1)):
        part = sdf[sel]
        i, j, k = np.unravel_index(np.argmin(part), part.shape)
        points.append(grid.lower + grid.spacing * np.array([i + sel.start, j, k], dtype=float))
    depth = min(-sdf[nearest_index(grid, p)] for p in points)
    return points[0], points[1], float(max(depth, grid.spacing))


def default_target(grid: Grid, sdf: np.ndarray) -> np.ndarray:
    """For a geometry without one: the well-inside fluid sample nearest the centre of the domain."""
    depth = -sdf
    deep = depth >= min(1.5 * grid.spacing, 0.5 * float(depth.max()))
    pts = np.argwhere(deep)
    centre = (np.asarray(grid.shape) - 1) / 2.0
    best = pts[np.argmin(np.sum((pts - centre) ** 2, axis=1))]
    return grid.lower + grid.spacing * best.astype(float)


def nearest_index(grid: Grid, x: np.ndarray) -> tuple[int, int, int]:
    """Index of the sample nearest to ``x`` (wrapped on periodic axes, clamped on bounded ones)."""
    idx = np.rint((np.asarray(x, dtype=float) - grid.lower) / grid.spacing).astype(int)
    return tuple(int(i % n) if p else int(np.clip(i, 0, n - 1))
                 for i, n, p in zip(idx, grid.shape, grid.periodic, strict=True))


def geometry_world(grid: Grid, sdf: np.ndarray, meta: dict, inlet: np.ndarray | None = None,
                   outlet: np.ndarray | None = None, target: np.ndarray | None = None,
                   port_radius: float | None = None) -> CapillaryFlow:
    """A world without flow from an imported SDF: ports found (or given), joined through the seam, connection
    checked, a target chosen (or given). ``abf_ros.flow.solve_world`` then adds the Stokes flow."""
    auto_in, auto_out, auto_r = auto_ports(grid, sdf)
    inlet = auto_in if inlet is None else np.asarray(inlet, dtype=float)
    outlet = auto_out if outlet is None else np.asarray(outlet, dtype=float)
    radius = auto_r if port_radius is None else float(port_radius)
    if radius <= 0 or not np.isfinite(radius):
        raise GeometryError(f"port_radius={radius!r} must be a positive number")
    join = sdf_on_grid(join_ports(inlet, outlet, radius, grid.lengths[0]), grid)
    sdf = np.minimum(sdf, join)
    check_connected(grid, sdf, inlet, outlet)
    target = default_target(grid, sdf) if target is None else np.asarray(target, dtype=float)
    meta = {"units": "simulation (length: 1 um by default; velocity: U_in)", **meta, "port_radius": radius,
            "flow": None}
    return CapillaryFlow(grid=grid, sdf=sdf, velocity=np.zeros((*grid.shape, 3), dtype=np.float32), inlet=inlet,
                         target=target, outlet=outlet, meta=meta)
