"""A crop of a network: the region around its target, as a world of its own with its own closed, periodic flow.

    crop = crop_world(parent, lower=(40, 25, 0), upper=(118, 75, 24), start=entry)   # parent coordinates

The paper's DPD transfer run starts the ABF at the inlet of a region that holds the last bifurcations before the
target; simulating only that region is what makes the run affordable. A region cut from a network is open where
vessels cross its faces (its "openings"), while the DPD world, like the paper's, needs a closed periodic domain.
So the crop is padded beyond its high-x (and, where vessels leave through y faces, high-y) faces, and each opening
is joined by a tube ("route") through that padding to one manifold, the padded strip beyond x: routes of openings
that take flow in reach it through the periodic seam in x (from below), routes of openings that let flow out reach
it from above, so every path from an inflow to an outflow winds once through the seam and the solver's uniform
body force along x drives it, exactly as the parent's seam drives the parent.

The crop's Stokes flow is solved on that closed domain (``abf_ros.flow.solve_stokes``), its boundary conditions
taken from the parent's flow: the flux through each opening is the parent's (each route's radius is tuned,
Poiseuille-wise, over a few solves until the split matches) and the velocity is scaled so that the flux through
the inlet opening is the parent's, so speeds stay in the parent's U_in units. The crop keeps the parent's
coordinates (its grid origin is the region's lower corner), so a policy of the parent reads positions unchanged;
``meta["crop"]`` records the parent, the region, every opening's fluxes and the split's remaining error.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from abf_ros.errors import ConfigError, GeometryError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.tubes import Tubes, sdf_on_grid
from abf_ros.geometry.world import CapillaryFlow

#: Openings smaller than this many face samples are the region's face grazing a wall, not a vessel.
MIN_OPENING_SAMPLES = 3


@dataclass(frozen=True)
class Opening:
    """Where a vessel crosses a face of the region."""

    axis: int
    """The face's normal axis (0, 1, 2)."""
    side: int
    """-1: the low face, +1: the high face."""
    centre: tuple[float, float, float]
    """The deepest lumen sample of the opening (parent coordinates)."""
    radius: float
    """-sdf there: the vessel's radius at the face."""
    samples: int
    """Face samples in the lumen."""
    parent_flux: float
    """The parent's volume flux out of the region through the opening (negative: flow comes in), U_in length^2."""


def region_indices(parent: CapillaryFlow, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """The parent's sample indices (inclusive) of the region [lower, upper] (parent coordinates), checked to lie
    within the parent's grid."""
    g = parent.grid
    lo = np.ceil((np.asarray(lower, dtype=float) - g.lower) / g.spacing - 1e-9).astype(int)
    hi = np.floor((np.asarray(upper, dtype=float) - g.lower) / g.spacing + 1e-9).astype(int)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ConfigError("region", (lower, upper), "two points of three coordinates")
    if np.any(lo < 0) or np.any(hi > np.asarray(g.shape) - 1) or np.any(hi - lo < 4):
        raise ConfigError("region", (np.round(lower, 3).tolist(), np.round(upper, 3).tolist()),
                          f"a box of at least 4 samples a side within the parent's grid {g.lower.tolist()} - "
                          f"{(g.lower + g.spacing * (np.asarray(g.shape) - 1)).tolist()}")
    return lo, hi


def find_openings(parent: CapillaryFlow, lo: np.ndarray, hi: np.ndarray) -> list[Opening]:
    """The vessels crossing the faces of the region of samples lo..hi (inclusive), with the parent's flux."""
    g = parent.grid
    box = tuple(slice(a, b + 1) for a, b in zip(lo, hi, strict=True))
    sdf, vel = parent.sdf[box], parent.velocity[box]
    points = np.stack(np.meshgrid(*(g.axis(a)[box[a]] for a in range(3)), indexing="ij"), axis=-1)
    found = []
    for axis in range(3):
        for side in (-1, 1):
            k = 0 if side < 0 else sdf.shape[axis] - 1
            face_sdf = np.take(sdf, k, axis=axis)
            labels, count = ndimage.label(face_sdf < 0)
            for lab in range(1, count + 1):
                patch = labels == lab
                if patch.sum() < MIN_OPENING_SAMPLES:
                    continue
                depth = np.where(patch, -face_sdf, -np.inf)
                deepest = np.unravel_index(np.argmax(depth), depth.shape)
                flux = side * float(np.take(vel, k, axis=axis)[..., axis][patch].sum()) * g.spacing**2
                found.append(Opening(axis, side, tuple(float(v) for v in np.take(points, k, axis=axis)[deepest]),
                                     float(depth[deepest]), int(patch.sum()), flux))
    return found


def _box_distance(x: np.ndarray, lower: np.ndarray, upper: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Signed distance to the box [lower, upper] (negative inside), nearest periodic image along ``lengths``."""
    best = None
    for shift in np.ndindex(3, 3, 3):
        s = (np.asarray(shift) - 1) * lengths
        if np.any((s != 0) & (lengths == 0)):
            continue
        q = np.abs(x - s - 0.5 * (lower + upper)) - 0.5 * (upper - lower)
        d = np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
        best = d if best is None else np.minimum(best, d)
    return best


def _route(o: Opening, strip: np.ndarray, lower: np.ndarray, upper: np.ndarray, z_join: float) -> np.ndarray:
    """Polyline from just inside opening ``o`` out into the padding and to the manifold line beyond x (unwrapped
    coordinates: an inflow's route ends below the region, through the seam, an outflow's above it), at z_join."""
    a = np.asarray(o.centre, dtype=float)
    inward = np.zeros(3)
    inward[o.axis] = -o.side
    start = a + inward * min(o.radius, 0.25 * (upper[o.axis] - lower[o.axis]))
    out = a.copy()
    out[o.axis] = upper[o.axis] + strip[o.axis] if o.side > 0 else lower[o.axis] - strip[o.axis]
    inflow = o.parent_flux < 0
    if o.axis == 0 and inflow != (o.side < 0):
        raise GeometryError(f"an opening on the {'high' if o.side > 0 else 'low'}-x face at "
                            f"{np.round(a, 2).tolist()} takes flow {'in' if inflow else 'out'}: choose a region "
                            "whose low-x openings take flow in and whose high-x openings let it out")
    join_x = out[0] if o.axis == 0 else (lower[0] - strip[0] if inflow else upper[0] + strip[0])
    return np.stack([start, out, np.array([join_x, out[1], z_join])])


def _overlapping_lanes(openings: list[Opening]) -> None:
    """GeometryError where an inflow's and an outflow's routes would share the y padding (a bypass of the region)."""
    ys = [o for o in openings if o.axis == 1]
    for i in (o for o in ys if o.parent_flux < 0):
        for k in (o for o in ys if o.parent_flux >= 0):
            if k.centre[0] < i.centre[0]:
                raise GeometryError(f"the y-face inflow at x = {i.centre[0]:.3g} lies downstream of the y-face "
                                    f"outflow at x = {k.centre[0]:.3g}: their routes would join outside the region; "
                                    "move the region's y faces")


@dataclass(frozen=True)
class CropConfig:
    """How the crop's closed domain and flow are made."""

    pad: float = 0.0
    """Width of the padding beyond the high faces (0: twice the widest opening's diameter)."""
    rounds: int = 4
    """Stokes solves that tune the routes' radii to the parent's flux split."""
    min_route_radius: float = 1.0
    """The thinnest a route may become, length units."""


def crop_world(parent: CapillaryFlow, lower, upper, start=None, name: str | None = None,
               config: CropConfig | None = None, parent_ref: str | None = None, route: np.ndarray | None = None,
               progress: bool = False) -> CapillaryFlow:
    """The region [lower, upper] of ``parent`` (parent coordinates) as a closed periodic world (module docstring).

    ``start`` (default: the deepest point of the inlet opening) is the crop's inlet, where its episodes start; the
    inlet opening is the inflow nearest it. The target is the parent's if it lies in the region, else the last
    point of ``route`` (the parent's route to its target, (K, 3)) inside the region, at least two samples from its
    faces. ``parent_ref`` is how the parent is found again (a catalogue name or a file, default its name): the
    crop's policy is the parent's."""
    from abf_ros.flow.stokes import solve_stokes

    cfg = config or CropConfig()
    g = parent.grid
    h = g.spacing
    lo, hi = region_indices(parent, lower, upper)
    lower, upper = g.lower + h * lo, g.lower + h * hi
    openings = find_openings(parent, lo, hi)
    if any(o.axis == 2 for o in openings):
        raise GeometryError("vessels cross the region's z faces: widen the region in z to hold the whole slab")
    inflows = [o for o in openings if o.parent_flux < 0]
    if not inflows or len(inflows) == len(openings):
        raise GeometryError(f"the region has {len(inflows)} inflows among {len(openings)} openings: it needs flow "
                            "in and out (choose one that vessels cross)")
    _overlapping_lanes(openings)
    start = np.asarray(start if start is not None else min(inflows, key=lambda o: o.parent_flux).centre, dtype=float)
    inlet = min(inflows, key=lambda o: float(np.linalg.norm(np.asarray(o.centre) - start)))
    pad = cfg.pad if cfg.pad > 0 else 4.0 * max(o.radius for o in openings)
    pad_n = np.array([int(np.ceil(pad / h)), int(np.ceil(pad / h)) if any(o.axis == 1 for o in openings) else 0, 0])
    n = hi - lo + 1
    grid = Grid(tuple(int(v) for v in n + pad_n), h, tuple(lower.tolist()), (True, True, True))
    strip = 0.5 * h * (pad_n + 1)  # from a high face to the middle of the padding (and, periodically, of the low)
    z_join = float(inlet.centre[2])
    x = grid.points()
    # the region's lumen, open half a sample beyond its faces so that the face samples are fluid
    region_sdf = np.maximum(parent.sdf_at(np.clip(x, g.lower, g.upper)),
                            _box_distance(x, lower - 0.5 * h, upper + 0.5 * h, grid.lengths * (pad_n > 0)))
    routes = [_route(o, strip, lower, upper, z_join) for o in openings]
    ends = np.array([r[-1] for r in routes])
    manifold_x = upper[0] + strip[0]  # every route ends on this line (inflows' ends are its image below)
    manifold = Tubes.polyline(np.array([[manifold_x, ends[:, 1].min(), z_join], [manifold_x, ends[:, 1].max() + h,
                                                                                   z_join]]),
                              max(o.radius for o in openings))
    radii = np.array([o.radius for o in openings])
    target_flux = np.array([o.parent_flux for o in openings])
    k_in = openings.index(inlet)
    history = []
    for round_ in range(max(1, cfg.rounds)):
        tubes = Tubes.concatenate([manifold, *(Tubes.polyline(r, rad) for r, rad in zip(routes, radii,
                                                                                          strict=True))])
        sdf = np.minimum(region_sdf, sdf_on_grid(tubes, grid))
        sol = solve_stokes(grid, sdf, start, progress=progress, normalise=False)
        velocity = sol.cell_velocity()
        flux = _crop_fluxes(grid, sdf, velocity, openings, lower)
        scale = target_flux[k_in] / flux[k_in]
        flux = flux * scale
        history.append(float((np.abs(flux - target_flux) / np.abs(target_flux[k_in])).max()))
        if round_ == cfg.rounds - 1:
            break
        ratio = np.clip(np.divide(target_flux, flux, out=np.ones_like(flux), where=np.abs(flux) > 0), 0.2, 5.0)
        radii = np.clip(radii * ratio**0.25, cfg.min_route_radius, None)
    if not scale > 0:
        raise GeometryError(f"the crop's flow runs backwards through its inlet (scale {scale:.3g})")
    target = _target(parent, lower, upper, route, h)
    meta = {"name": name or f"{parent.name}-crop", "units": parent.meta.get("units", ""),
            "provenance": {"generator": "abf_ros.geometry.crop.crop_world", "parent": parent.name},
            "flow": {"solver": "abf_ros.flow.stokes.solve_stokes", **sol.info, "scale": float(scale),
                     **{k: sol.info[k] * float(scale) for k in ("inlet_mean", "inlet_max", "max_speed", "flux")}},
            "body_force": (sol.body_force * scale).tolist(),
            "crop": {"parent": parent_ref or parent.name, "lower": lower.tolist(), "upper": upper.tolist(),
                     "pad": (pad_n * h).tolist(), "inlet_opening": openings.index(inlet),
                     "openings": [asdict(o) | {"crop_flux": float(f), "route_radius": float(r)}
                                  for o, f, r in zip(openings, flux, radii, strict=True)],
                     "flux_split_error": history, "config": asdict(cfg)}}
    if route is not None:
        meta["target_path"] = _route_inside(np.asarray(route, dtype=float), lower, upper, start, target).tolist()
    return CapillaryFlow(grid=grid, sdf=sdf, velocity=velocity * scale, inlet=start, target=target,
                         pressure=sol.pressure * scale, meta=meta)


def _crop_fluxes(grid: Grid, sdf: np.ndarray, velocity: np.ndarray, openings: list[Opening],
                 lower: np.ndarray) -> np.ndarray:
    """The crop's flux out of the region through each opening (cell velocity summed over its lumen patch)."""
    out = []
    for o in openings:
        k = int(round((o.centre[o.axis] - lower[o.axis]) / grid.spacing))
        face = np.take(velocity[..., o.axis], k, axis=o.axis)
        centre = [int(round((c - lo) / grid.spacing)) for c, lo in zip(o.centre, lower, strict=True)]
        centre.pop(o.axis)
        labels, _ = ndimage.label(np.take(sdf, k, axis=o.axis) < 0)
        patch = labels == labels[tuple(centre)] if labels[tuple(centre)] else np.zeros(face.shape, dtype=bool)
        out.append(o.side * float(face[patch].sum()) * grid.spacing**2)
    return np.asarray(out)


def _target(parent: CapillaryFlow, lower: np.ndarray, upper: np.ndarray, route: np.ndarray | None,
            h: float) -> np.ndarray:
    """The parent's target if the region holds it, else the route's last point inside, two samples from the faces."""
    if np.all(parent.target >= lower) and np.all(parent.target <= upper):
        return parent.target.copy()
    if route is None:
        raise ConfigError("route", None, "the parent's route to its target, since the region does not hold the target")
    inside = np.all((route >= lower + 2 * h) & (route <= upper - 2 * h), axis=1)
    if not inside.any():
        raise GeometryError("the parent's route to its target does not pass through the region")
    return route[np.flatnonzero(inside)[-1]].copy()


def _route_inside(route: np.ndarray, lower: np.ndarray, upper: np.ndarray, start: np.ndarray,
                  target: np.ndarray) -> np.ndarray:
    """The parent's route from its point nearest ``start`` to its point nearest ``target``, with both ends."""
    a = int(np.argmin(np.linalg.norm(route - start, axis=1)))
    b = int(np.argmin(np.linalg.norm(route - target, axis=1)))
    return np.concatenate([start[None], route[a + 1:b], target[None]]) if b > a else np.stack([start, target])


def entry_point(lower, upper, trajectories: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where trajectories (steps, N, 3) from the parent's inlet first enter the box [lower, upper]: the median
    of the entry points, and all of them ((M, 3), M <= N: the trajectories that enter)."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    inside = np.all((trajectories >= lower) & (trajectories <= upper), axis=-1)
    entries = [trajectories[int(np.argmax(inside[:, i])), i] for i in range(inside.shape[1]) if inside[:, i].any()]
    if not entries:
        raise GeometryError("no trajectory from the parent's inlet enters the region")
    entries = np.asarray(entries)
    return np.median(entries, axis=0), entries
