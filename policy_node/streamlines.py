"""The paper's policy figures: streamlines of the swimming direction at two bifurcations along the optimal path,
with the background velocity magnitude behind them (Fig. 'rl:policy'), and over the whole network with the
state value in shades of grey and the target as a red disk (Fig. 'rl:policy:value').

The streamlines are those of the in-plane components of p = p_hat / |p_hat|, p_hat = pi(x), masked outside the
lumen (sdf >= 0) and where the policy does not swim (p_hat = 0, e.g. where T* is unreachable): the direction the
agent chooses is parallel to them. Any policy of ``policy_node.policies.load_policy`` can be drawn. They are
sampled en face by default: at each (x, y), at the height of the deepest lumen sample of that grid column, i.e.
on the vessels' centre surface, with the walls drawn where the sdf there (the smallest over the column) is zero.
A plane z = const (the retina's mid-plane is z = 12) is the other choice (``z=``), but the generated retina's
capillaries undulate +-4 in z at radius 3, so a plane cuts them into islands; the arterioles and their
bifurcations lie in the mid-plane, where both views agree. The grey shades are, by what the policy offers: a
learned V-RACER policy's state value V(s) (reward units); for the time-optimal policy, -T* (T* its least travel
time to the target, so that larger is better as for a value); for a policy with neither, the background
velocity magnitude.

"The optimal path" is the network's centreline route from the inlet to the target, ``meta["target_path"]`` where
the world records one (the generated retina does), else the shortest path through the lumen from the inlet to
the target, weighted to keep to the vessels' centrelines (an imported network, the toy world). That route is a
property of the network, not of the policy drawn, so figures of different policies show the same bifurcations.
A bifurcation along it is where the lumen around the route splits: a circle about a route point, of radius 2.5
local lumen radii (-sdf there), crosses the lumen as seen en face (where a tilted side branch shows too) in three
or more arcs instead of the two of a single vessel; each run of such points is one junction, centred at the
middle of the run. The two drawn are the
last two before the target, where the final choices of branch are made.

No ROS here: ``abf-figures`` (``abf_ros.figures``) calls ``policy_figures``; ``python -m policy_node.streamlines``
draws them on their own.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from abf_ros.cli import Parser, add_geometry_argument
from abf_ros.errors import AbfError, GeometryError
from abf_ros.geometry.figures import slice_z
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from abf_ros.units import PAPER_UNITS
from policy_node.policies.base import Policy

#: Radius of the circle about a route point that tells a junction from a single vessel, in local lumen radii.
CIRCLE_RADII = 2.5
#: Half-width of a bifurcation panel, in circle radii.
PANEL_CIRCLES = 2.6
#: Samples per unit length in the bifurcation panels (the whole-network panel uses the grid's own samples).
PANEL_SAMPLES_PER_CELL = 2


@dataclass
class PlaneField:
    """The policy and the flow sampled over x by y (en face or on a plane), arrays (nx, ny) indexed [i_x, i_y]."""

    x: np.ndarray
    y: np.ndarray
    z: float | None
    """The plane's height, None for the en-face view."""
    sdf: np.ndarray
    """Signed distance to the wall (negative in the lumen)."""
    speed: np.ndarray
    """Background velocity magnitude |u|, U_in."""
    direction: np.ndarray
    """In-plane components (p_x, p_y) of p = p_hat / |p_hat|, shape (nx, ny, 2); NaN outside the lumen and where
    the policy does not swim."""
    value: np.ndarray | None
    """The value-like field of ``value_of`` (NaN outside the lumen), None if the policy offers none."""

    @property
    def lumen(self) -> np.ndarray:
        return self.sdf < 0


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


def value_of(policy: Policy) -> tuple[Callable[[np.ndarray], np.ndarray], str] | None:
    """The value-like field a policy offers and its colour-bar label: V(s) of a learned policy, -T* of the
    time-optimal one (larger is better, as for a value), the success-optimal one's chance of arriving, None for a
    policy with none of them."""
    if callable(getattr(policy, "value", None)):
        return policy.value, "state value V(s) (reward units)"
    if callable(getattr(policy, "success_chance", None)):
        return policy.success_chance, "chance of arriving within T_max (discounted by exp(-lambda T))"
    if callable(getattr(policy, "travel_time", None)):
        ms = PAPER_UNITS.time_s * 1e3
        return (lambda x: 0.0 - policy.travel_time(x),  # 0 - T, not -T: no -0 at the target
                f"-T*, minus the least travel time ({ms:g} ms units), in the value's role")
    return None


def centre_heights(world: CapillaryFlow, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """z of the deepest lumen sample (least sdf) in the grid column nearest each (x, y) (arrays of one shape)."""
    g = world.grid
    deepest = g.axis(2)[np.argmin(world.sdf, axis=2)]
    index = []
    for a, c in ((0, x), (1, y)):
        i = np.rint((np.asarray(c, dtype=float) - g.lower[a]) / g.spacing).astype(np.int64)
        index.append(np.mod(i, g.shape[a]) if g.periodic[a] else np.clip(i, 0, g.shape[a] - 1))
    return deepest[tuple(index)]


def sample_plane(world: CapillaryFlow, policy: Policy, z: float | None = None, x: np.ndarray | None = None,
                 y: np.ndarray | None = None, with_value: bool = True) -> PlaneField:
    """The policy's direction p (and its value-like field) and the flow over ``x`` by ``y`` (default: the grid's
    samples), en face (``z`` None, see the module docstring) or on the plane ``z``."""
    if z is None:
        x = world.grid.axis(0) if x is None else np.asarray(x, dtype=float)
        y = world.grid.axis(1) if y is None else np.asarray(y, dtype=float)
        X, Y = np.meshgrid(x, y, indexing="ij")
        pts = np.stack([X, Y, centre_heights(world, X, Y)], axis=-1)
        sdf, vel = world.sdf_at(pts), world.velocity_at(pts)
    else:
        x, y, sdf, vel = slice_z(world, z, x, y)
        pts = np.stack(np.meshgrid(x, y, [z], indexing="ij"), axis=-1)[:, :, 0]
    lumen = sdf < 0
    inside = pts[lumen]
    p_hat = np.asarray(policy(inside), dtype=float).reshape(-1, 3)
    norm = np.linalg.norm(p_hat, axis=1, keepdims=True)
    p = np.where(norm > 0, p_hat / np.where(norm > 0, norm, 1.0), np.nan)
    direction = np.full((*sdf.shape, 2), np.nan)
    direction[lumen] = p[:, :2]
    value = None
    found = value_of(policy) if with_value else None
    if found is not None:
        v = np.asarray(found[0](inside), dtype=float).reshape(-1)
        value = np.full(sdf.shape, np.nan)
        value[lumen] = np.where(np.isfinite(v), v, np.nan)
    return PlaneField(x, y, None if z is None else float(z), sdf, np.linalg.norm(vel, axis=-1), direction, value)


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


def target_radius_of(policy: Policy) -> float:
    """delta of the target ball the policy steers to: the time-optimal solver's or the training run's."""
    field = getattr(policy, "field", None)
    if field is not None and hasattr(field, "target_radius"):
        return float(field.target_radius)
    config = getattr(policy, "config", None)
    if config is not None and hasattr(config, "target_radius"):
        return float(config.target_radius)
    return SDEParams().target_radius  # the environment's delta (paper: 5)


@dataclass
class PolicyFigures:
    """What ``policy_figures`` wrote and the numbers shown."""

    bifurcations_png: Path | None
    """Fig. 'rl:policy' (None if the route has no bifurcation)."""
    value_png: Path
    """Fig. 'rl:policy:value'."""
    json_path: Path
    numbers: dict


def _streamlines(ax, field: PlaneField, color: str, density: float, linewidth: float, minlength: float) -> int:
    """Streamlines of the field's in-plane p on ``ax``; returns how many line segments were drawn. ``minlength``
    (a fraction of the axes, as streamplot takes it) must be small over a whole network, whose narrow capillaries
    cut most streamlines short."""
    px, py = field.direction[..., 0].T, field.direction[..., 1].T
    swims = np.isfinite(px) & np.isfinite(py) & (np.hypot(px, py) > 1e-6)
    if swims.sum() < 4:
        return 0
    u = np.ma.masked_where(~swims, np.nan_to_num(px))
    v = np.ma.masked_where(~swims, np.nan_to_num(py))
    lines = ax.streamplot(field.x, field.y, u, v, color=color, density=density, linewidth=linewidth,
                          arrowsize=0.7, minlength=minlength, zorder=4)
    return len(lines.lines.get_segments())


def _background(ax, field: PlaneField, values: np.ndarray, cmap: str, interpolation: str):
    """``values`` (nx, ny) in the lumen as an image, cut along the wall (the sdf = 0 contour, not the samples'
    staircase) and drawn as a black line; NaN in the lumen (e.g. where T* is unreachable) shows as black, the
    lowest value."""
    import matplotlib.pyplot as plt

    lumen = field.lumen
    filled = np.asarray(values, dtype=float)
    if (~lumen).any() and lumen.any():  # the wall's image pixels take the nearest lumen value; the cut covers them
        _, near = ndimage.distance_transform_edt(~lumen, return_indices=True)
        filled = filled[tuple(near)]
    colours = plt.get_cmap(cmap).with_extremes(bad="black")
    finite = filled[lumen & np.isfinite(filled)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    im = ax.imshow(np.ma.masked_invalid(filled).T, origin="lower", cmap=colours, vmin=lo, vmax=hi,
                   extent=(field.x[0], field.x[-1], field.y[0], field.y[-1]), interpolation=interpolation)
    ax.contourf(field.x, field.y, field.sdf.T, levels=[0.0, np.inf], colors=["white"], zorder=2)
    ax.contour(field.x, field.y, field.sdf.T, levels=[0.0], colors="k", linewidths=0.9, zorder=3)
    ax.set_xlim(field.x[0], field.x[-1])
    ax.set_ylim(field.y[0], field.y[-1])
    return im


def _unit_labels(ax) -> None:
    um = PAPER_UNITS.length_m * 1e6
    unit = "µm" if um == 1 else f"{um:g} µm"
    ax.set(xlabel=f"x ({unit})", ylabel=f"y ({unit})")
    ax.set_aspect("equal")


def policy_figures(world: CapillaryFlow, policy: Policy, out: str | Path, z: float | None = None,
                   name: str | None = None) -> PolicyFigures:
    """Draw Fig. 'rl:policy' (two bifurcation panels, |u| behind) and Fig. 'rl:policy:value' (the network, value
    in grey, target disk) for ``policy`` in ``world`` into ``out``, with a JSON of the numbers shown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = name or str(getattr(policy, "name", type(policy).__name__))
    stem = f"policy_{Path(name).stem}"
    u_in = PAPER_UNITS.velocity_m_s * 1e3
    speed_label = f"background velocity |u| (U_in = {u_in:g} mm/s)"
    route, route_source = target_route(world)
    junctions = find_bifurcations(world, route)
    drawn = junctions[-2:]
    numbers: dict = {"policy": name, "world": world.name, "z": z,
                     "view": "en face (deepest lumen sample of each column)" if z is None else f"plane z = {z:g}",
                     "route": route_source,
                     "route_length": float(np.sum(np.linalg.norm(np.diff(route, axis=0), axis=1))),
                     "bifurcations": [asdict(b) for b in junctions],
                     "bifurcations_drawn": [junctions.index(b) for b in drawn], "target": world.target.tolist(),
                     "target_radius": target_radius_of(policy)}

    bif_png = None
    if drawn:
        h = world.grid.spacing / PANEL_SAMPLES_PER_CELL
        fields = []
        for b in drawn:
            half = PANEL_CIRCLES * b.circle_radius
            xs = b.centre[0] + np.arange(-half, half + 0.5 * h, h)
            ys = b.centre[1] + np.arange(-half, half + 0.5 * h, h)
            fields.append(sample_plane(world, policy, z, xs, ys, with_value=False))
        vmax = max(float(np.max(f.speed[f.lumen], initial=0.0)) for f in fields) or 1.0
        fig, axes = plt.subplots(1, len(fields), figsize=(5.2 * len(fields) + 0.8, 5.0), constrained_layout=True,
                                 squeeze=False)
        panels = []
        for k, (ax, f, b) in enumerate(zip(axes[0], fields, drawn, strict=True)):
            im = _background(ax, f, f.speed, "viridis", "bilinear")
            im.set_clim(0.0, vmax)  # one scale for both panels
            segments = _streamlines(ax, f, "white", 2.2, 0.9, 0.1)
            if np.hypot(*(world.target[:2] - b.centre[:2])) < 1.5 * PANEL_CIRCLES * b.circle_radius:
                ax.add_patch(Circle((world.target[0], world.target[1]), numbers["target_radius"], edgecolor="red",
                                    fill=False, linewidth=1.8, zorder=5))  # outlined: the streamlines end inside
            _unit_labels(ax)
            ax.set_title(f"({'ab'[k]}) bifurcation at ({b.centre[0]:.0f}, {b.centre[1]:.0f})", fontsize=10)
            panels.append({"centre": list(b.centre), "window": [float(f.x[0]), float(f.x[-1]), float(f.y[0]),
                                                                float(f.y[-1])],
                           "max_speed_U_in": float(np.max(f.speed[f.lumen], initial=0.0)),
                           "streamline_segments": segments,
                           "fraction_swimming": float(np.isfinite(f.direction[..., 0][f.lumen]).mean())})
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85, label=speed_label)
        bif_png = out / f"{stem}_bifurcations.png"
        fig.savefig(bif_png, dpi=160, bbox_inches="tight")
        plt.close(fig)
        numbers["bifurcation_panels"] = panels

    f = sample_plane(world, policy, z)
    found = value_of(policy)
    g = world.grid
    width = 9.0
    fig, ax = plt.subplots(figsize=(width, width * (f.y[-1] - f.y[0]) / (f.x[-1] - f.x[0]) + 0.6),
                           constrained_layout=True)
    if f.value is not None and np.isfinite(f.value).any():
        shade, label, cmap = f.value, found[1], "gray"
        numbers["value"] = {"label": label, "min": float(np.nanmin(f.value)), "max": float(np.nanmax(f.value)),
                            "fraction_finite": float(np.isfinite(f.value[f.lumen]).mean())}
    else:
        shade, label, cmap = f.speed, speed_label, "viridis"
        numbers["value"] = None
    im = _background(ax, f, shade, cmap, "nearest")
    segments = _streamlines(ax, f, "deepskyblue" if cmap == "gray" else "white",
                            3.0 * max(1.0, max(g.lengths[:2]) / 300.0), 0.6, 0.015)
    ax.add_patch(Circle((world.target[0], world.target[1]), numbers["target_radius"], color="red", zorder=5))
    _unit_labels(ax)
    fig.colorbar(im, ax=ax, shrink=0.8, label=label)
    value_png = out / f"{stem}_value.png"
    fig.savefig(value_png, dpi=160, bbox_inches="tight")
    plt.close(fig)
    numbers["network"] = {"streamline_segments": segments, "max_speed_U_in": float(np.max(f.speed[f.lumen],
                                                                                          initial=0.0)),
                          "fraction_swimming": float(np.isfinite(f.direction[..., 0][f.lumen]).mean())}
    json_path = out / f"{stem}.json"
    json_path.write_text(json.dumps(numbers, indent=2))
    return PolicyFigures(bif_png, value_png, json_path, numbers)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="python -m policy_node.streamlines",
        description="Draw the paper's policy figures for any policy: streamlines of the swimming direction "
                    "p = p_hat/|p_hat| at the last two bifurcations along the route to the target, over the "
                    "background velocity magnitude (Fig. 'rl:policy'), and over the whole network with the state "
                    "value in grey and the target as a red disk (Fig. 'rl:policy:value'). Writes "
                    "policy_<name>_bifurcations.png, policy_<name>_value.png and policy_<name>.json (the "
                    "bifurcations found, the value range). Also part of abf-figures (--only policy_streamlines).")
    p.add_argument("--policy", default="vracer",
                   help="A registered policy (passive, greedy, geodesic, optimal-control, max-success, vracer) or a "
                        "learned-policy "
                        "file (*.pt); default: vracer, the learned policy shipped for the world (optimal-control "
                        "draws -T* as its value)")
    add_geometry_argument(p, default="retina", help="A network name (retina, retina-small, toy-bifurcation) or a "
                          "saved .npz world (default: retina)")
    p.add_argument("--out", type=Path, default=Path("figures"), help="Folder to write into (default: figures/)")
    p.add_argument("--z", type=float, default=None, help="Draw the plane z = Z (simulation length units; the "
                   "retina's mid-plane is 12) instead of the default en-face view, which samples each (x, y) at the "
                   "vessels' centre (the deepest lumen point of its column) so undulating capillaries stay whole")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from abf_ros.geometry.catalog import get_world
    from policy_node.policies import load_policy

    try:
        world = get_world(args.geometry)
        policy = load_policy(args.policy, world)
        made = policy_figures(world, policy, args.out, z=args.z, name=Path(args.policy).stem)
    except AbfError as e:
        print(f"policy_node.streamlines: {e}", file=sys.stderr)
        return 2
    for path in (made.bifurcations_png, made.value_png, made.json_path):
        if path is not None:
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
