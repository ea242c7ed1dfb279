"""Route and bifurcation finding in a capillary network: network geometry, no policy and no plotting.

"The optimal path" of the paper's policy figures is the network's centreline route from the inlet to the target,
``meta["target_path"]`` where the world records one (the generated retina does), else the shortest path through
the lumen from the inlet to the target, weighted to keep to the vessels' centrelines (an imported network, the toy
world). That route is a property of the network, not of a policy, so figures of different policies show the same
bifurcations. A bifurcation along it is where the lumen around the route splits: a circle about a route point, of
radius CIRCLE_RADII local lumen radii (-sdf there), crosses the lumen as seen en face (at each (x, y) the deepest
lumen sample of its grid column, ``centre_heights``; a tilted side branch shows too) in three or more arcs
instead of the two of a single vessel; each run of such points is one junction, centred at the middle of the run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from abf_ros.errors import GeometryError
from abf_ros.geometry.world import CapillaryFlow

#: Radius of the circle about a route point that tells a junction from a single vessel, in local lumen radii.
CIRCLE_RADII = 2.5


@dataclass(frozen=True)
class Bifurcation:
    """A junction along the route to the target."""

    centre: tuple[float, float, float]
    """Route point in the middle of the junction's run, simulation length units."""
    arc_length: float
    """Distance along the route from the inlet to the centre."""
    lumen_radius: float
    """-sdf at the centre: the radius of the largest ball in the lumen there."""
    branches: int
    """Lumen arcs the detecting circle crosses there (3 for a bifurcation)."""
    circle_radius: float
    """Radius of the detecting circle at the centre."""


def centre_heights(world: CapillaryFlow, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """z of the deepest lumen sample (least sdf) in the grid column nearest each (x, y) (arrays of one shape)."""
    g = world.grid
    deepest = g.axis(2)[np.argmin(world.sdf, axis=2)]
    index = []
    for a, c in ((0, x), (1, y)):
        i = np.rint((np.asarray(c, dtype=float) - g.lower[a]) / g.spacing).astype(np.int64)
        index.append(np.mod(i, g.shape[a]) if g.periodic[a] else np.clip(i, 0, g.shape[a] - 1))
    return deepest[tuple(index)]


def target_route(world: CapillaryFlow) -> tuple[np.ndarray, str]:
    """The centreline route from the inlet to the target, (K, 3), and where it came from."""
    path = world.meta.get("target_path")
    if path is not None and len(path) >= 2:
        return np.asarray(path, dtype=float), "the network's centreline route (meta target_path)"
    return lumen_route(world), "shortest centreline-weighted path through the lumen"


def lumen_route(world: CapillaryFlow) -> np.ndarray:
    """Shortest path through the lumen's grid samples from the inlet to the target, (K, 3).

    Each step between neighbouring samples (26-neighbourhood) costs its length times 1 + h / clearance
    (clearance = -sdf at the two ends, averaged), so the path keeps to the centreline instead of cutting corners
    along the wall, as a centreline route does.
    """
    g = world.grid
    lumen = world.sdf < 0
    n = int(lumen.sum())
    index = np.full(g.shape, -1, dtype=np.int64)
    index[lumen] = np.arange(n)
    clearance = np.maximum(-world.sdf.astype(float), 0.5 * g.spacing)
    rows, cols, weights = [], [], []
    offsets = [o for o in np.ndindex(3, 3, 3) if o > (1, 1, 1)]  # one of each pair of opposite neighbours
    for o in offsets:
        shift = np.array(o) - 1
        nb = index
        nb_clear = clearance
        valid = lumen.copy()
        for a in range(3):
            if shift[a] == 0:
                continue
            nb = np.roll(nb, -shift[a], axis=a)
            nb_clear = np.roll(nb_clear, -shift[a], axis=a)
            if not g.periodic[a]:  # the rolled-in slab wraps around: not a neighbour on a bounded axis
                edge = [slice(None)] * 3
                edge[a] = slice(-1, None) if shift[a] > 0 else slice(0, 1)
                valid[tuple(edge)] = False
        valid &= nb >= 0
        step = g.spacing * float(np.linalg.norm(shift))
        rows.append(index[valid])
        cols.append(nb[valid])
        weights.append(step * (1.0 + 2.0 * g.spacing / (clearance[valid] + nb_clear[valid])))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    points = g.points()[lumen]

    def nearest(p: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(points - p, axis=1)))

    start, end = nearest(world.inlet), nearest(world.target)
    dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
    if not np.isfinite(dist[end]):
        raise GeometryError(f"{world.name}: the target is not connected to the inlet through the lumen")
    chain = [end]
    while chain[-1] != start:
        chain.append(int(pred[chain[-1]]))
    return np.concatenate([world.inlet[None], points[chain[::-1]], world.target[None]])


def route_progress(route: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Arc length along ``route`` (K, 3) of the route point nearest each position (..., 3): how far along the way
    to the target a swimmer is, whatever its distance from the centreline."""
    a, b = route[:-1], route[1:]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    s0 = np.concatenate([[0.0], np.cumsum(length)])
    p = np.asarray(x, dtype=float)[..., None, :]
    t = np.clip(np.einsum("...kj,kj->...k", p - a, ab) / np.maximum(length**2, 1e-12), 0.0, 1.0)
    k = np.argmin(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1), axis=-1)
    return s0[k] + np.take_along_axis(t, k[..., None], axis=-1)[..., 0] * length[k]


def _resample(route: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` along a polyline and their arc lengths."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s[-1], step)
    return np.stack([np.interp(t, s, route[:, a]) for a in range(3)], axis=1), t


def _arcs(inside: np.ndarray) -> int:
    """Arcs of True on a closed circle of samples, ignoring single-sample specks (sampling noise at a wall)."""
    if inside.all() or not inside.any():
        return int(inside.any())
    k = int(np.argmin(inside))  # start on a False sample so no arc wraps
    ring = np.roll(inside, -k)
    starts = np.flatnonzero(ring[1:] & ~ring[:-1]) + 1
    ends = np.flatnonzero(~ring[1:] & ring[:-1]) + 1
    ends = np.append(ends, len(ring)) if len(ends) < len(starts) else ends
    return int(np.sum(ends - starts >= 2))


def find_bifurcations(world: CapillaryFlow, route: np.ndarray, samples: int = 256) -> list[Bifurcation]:
    """The junctions along ``route`` (inlet to target), in route order (see the module docstring)."""
    h = world.grid.spacing
    pts, s = _resample(route, h)
    radius = np.maximum(-np.asarray(world.sdf_at(pts), dtype=float), h)
    circle = CIRCLE_RADII * radius
    phi = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    probes = pts[:, None, :] + circle[:, None, None] * ring[None]
    probes[..., 2] = centre_heights(world, probes[..., 0], probes[..., 1])  # the lumen as drawn, en face
    inside = np.asarray(world.sdf_at(probes), dtype=float) < 0
    arcs = np.array([_arcs(row) for row in inside])
    split = arcs >= 3
    # A junction's run is about two circle radii long; one shorter than half a circle radius (or than two cells,
    # where that is less: capillaries span few cells) is the circle grazing a neighbouring vessel.
    # Where branches leave at a shallow angle their lumens stay merged for a while, and the count dips back to two
    # inside one junction: runs closer than a circle radius are one junction.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], split.astype(int), [0]])))
    runs: list[list[int]] = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if s[b - 1] - s[a] < min(0.5 * circle[a], 2 * h):
            continue
        if runs and s[a] - s[runs[-1][1] - 1] <= circle[a]:
            runs[-1][1] = b
        else:
            runs.append([a, b])
    found = []
    for a, b in runs:
        m = (a + b - 1) // 2
        found.append(Bifurcation(tuple(float(v) for v in pts[m]), float(s[m]), float(radius[m]),
                                 int(arcs[a:b].max()), float(circle[m])))
    return found
