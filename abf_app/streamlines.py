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

"The optimal path" and its bifurcations are network geometry (``abf_ros.geometry.routes``): the network's
centreline route from the inlet to the target, the same for every policy drawn. The two bifurcations drawn are the
last two before the target, where the final choices of branch are made.

No ROS here: ``abf-figures`` (``abf_app.figures``) calls ``policy_figures``; ``python -m abf_app.streamlines``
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

from abf_app.geometry_figures import slice_z
from abf_ros.cli import Parser, add_geometry_argument
from abf_ros.errors import AbfError
from abf_ros.geometry.routes import centre_heights, find_bifurcations, target_route
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from abf_ros.units import PAPER_UNITS
from policy_node.policies.base import Policy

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
        prog="python -m abf_app.streamlines",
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
        print(f"abf_app.streamlines: {e}", file=sys.stderr)
        return 2
    for path in (made.bifurcations_png, made.value_png, made.json_path):
        if path is not None:
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
