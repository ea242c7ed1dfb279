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
from abf_ros.geometry.tubes import Tubes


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
        idx = tuple(int(np.clip(i, 0, n - 1)) for i, n in
                    zip(np.rint((np.asarray(p) - grid.lower) / grid.spacing).astype(int), grid.shape, strict=True))
        if labels[idx] == 0:
            raise GeometryError(f"the {name} {np.round(p, 3).tolist()} is not inside a vessel (sdf >= 0 there)")
        cells.append(labels[idx])
    if cells[0] != cells[1]:
        raise GeometryError(f"the inlet {np.round(inlet, 3).tolist()} is not connected to the outlet "
                            f"{np.round(outlet, 3).tolist()} through the vessels: the network is broken (check "
                            "the mesh or mask, or the inlet/outlet points)")
