"""`abf-geometry`: make capillary worlds (generate, import), describe them (info) and draw them (figures)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from abf_ros.cli import Parser
from abf_ros.errors import AbfError, GeometryError
from abf_ros.geometry.world import CapillaryFlow

DESCRIPTION = """\
Capillary worlds for abf-ros: a signed distance function (negative inside the vessels) and the Stokes flow
through it, on one periodic grid, in one .npz file that every command and the SDE world can load.

  generate   a procedural retina-like network (seeded), e.g. the default 576 x 528 x 24 one
  import     a vessel mesh (STL/OBJ/PLY) or a 2D vessel mask (PNG/TIFF/NPY) from a fundus segmentation
  crop       the region of a world around its target (its last bifurcations) as a closed world of its own, with
             its Stokes flow under the parent's fluxes and its inlet where the parent's trajectories enter
  info       what a world holds: grid, ports, target, flow statistics, provenance
  figures    the SDF slice with its zero isoline and the x, y velocity slices (PNG)

By default generate and import also solve the Stokes flow (unit mean inlet velocity), so their output is a
usable world in one step; --no-flow writes the geometry only (solve it later with `abf-flow solve`).
"""


def _point(text: str) -> np.ndarray:
    try:
        p = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not three numbers 'x,y,z'") from None
    if p.shape != (3,):
        raise argparse.ArgumentTypeError(f"{text!r} is not three numbers 'x,y,z'")
    return p


def _add_flow_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-flow", action="store_true", help="write the geometry only, without solving Stokes")
    p.add_argument("--unit-max", action="store_true",
                   help="normalise the inlet to unit maximum velocity instead of unit mean (the paper's U_in = 1)")
    p.add_argument("--rtol", type=float, default=1e-8, help="MINRES relative tolerance (default 1e-8)")
    p.add_argument("-o", "--out", type=Path, help="output .npz (default: <name>.npz in the current directory)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


PRESETS = ("retina", "retina-small")
"""The generated networks a spec starts from (the catalogue's names)."""


def add_generator_options(p: argparse.ArgumentParser) -> None:
    """The generator's options over a preset (each None unless given); --spacing and --port-radius included."""
    p.add_argument("--seed", type=int, help="random seed (same seed, same network)")
    p.add_argument("--spacing", type=float, help="grid spacing, simulation units (default 1)")
    p.add_argument("--domain", type=_point, help="box size 'x,y,z' (default 576,528,24)")
    p.add_argument("--generations", type=int, help="bifurcations from inlet to capillaries (default 5)")
    p.add_argument("--port-radius", type=float, help="inlet/outlet radius (default 10: 20 units across)")
    p.add_argument("--capillary-radius", type=float, help="smallest vessel radius (default 3)")
    p.add_argument("--target-generation", type=int, help="generation of the vessel holding the default target")


def generator_spec(preset: str, args: argparse.Namespace, name: str | None = None):
    """The RetinaSpec of ``preset`` with the generator options given in ``args`` (and ``name``, if given)."""
    from abf_ros.geometry.retina import RetinaSpec

    overrides = {k: v for k, v in {
        "seed": args.seed, "spacing": args.spacing, "generations": args.generations,
        "port_radius": args.port_radius, "capillary_radius": args.capillary_radius,
        "target_generation": args.target_generation, "name": name,
        "domain": None if args.domain is None else tuple(args.domain)}.items() if v is not None}
    return RetinaSpec.small(**overrides) if preset == "retina-small" else RetinaSpec(**overrides)


def add_import_options(p: argparse.ArgumentParser) -> None:
    """The mesh, mask and port options of an import (--spacing and --port-radius not included)."""
    p.add_argument("--smoothing-iterations", type=int, default=10, help="mesh: Laplacian passes (default 10)")
    p.add_argument("--keep-fraction", type=float, default=0.1, help="mesh: fraction of faces kept (default 0.1)")
    p.add_argument("--scale", type=float, default=1.0, help="mesh: mesh units -> simulation units (default 1)")
    p.add_argument("--pixel-size", type=float, default=1.0, help="mask: simulation units per pixel (default 1)")
    p.add_argument("--slab", type=float, default=24.0, help="mask: slab thickness along z (default 24)")
    p.add_argument("--threshold", type=float, default=0.5, help="mask: vessel above this fraction of the maximum")
    p.add_argument("--inlet", type=_point, help="point on the inlet axis 'x,y,z' (default: the deepest fluid point "
                   "at the low-x end); the flow runs from inlet (low x) to outlet (high x)")
    p.add_argument("--outlet", type=_point, help="point on the outlet axis 'x,y,z' (default: deepest at high-x end)")
    p.add_argument("--target", type=_point, help="default target 'x,y,z' (default: a deep point near the centre)")


IMPORT_OPTIONS = ("spacing", "smoothing_iterations", "keep_fraction", "scale", "pixel_size", "slab", "threshold",
                  "inlet", "outlet", "target", "port_radius")
"""The ``args`` fields an import reads (what its result depends on, besides the file)."""


def import_geometry(path: Path, args: argparse.Namespace, progress: bool = True) -> CapillaryFlow:
    """A mesh (STL/OBJ/PLY) or mask (PNG/TIFF/NPY/...) file as a world without flow, with the import options in
    ``args`` (``IMPORT_OPTIONS``)."""
    from abf_ros.geometry.mask import MASK_SUFFIXES
    from abf_ros.geometry.mesh import MESH_SUFFIXES

    suffix = path.suffix.lower()
    ports = dict(inlet=args.inlet, outlet=args.outlet, target=args.target, port_radius=args.port_radius)
    if suffix not in MESH_SUFFIXES + MASK_SUFFIXES:
        raise GeometryError(f"{path}: cannot tell a mesh ({', '.join(MESH_SUFFIXES)}) from a mask "
                            f"({', '.join(MASK_SUFFIXES)}) by its suffix {suffix!r}")
    if suffix in MESH_SUFFIXES:
        from abf_ros.geometry.mesh import MeshPreprocess, import_mesh

        cfg = MeshPreprocess(args.smoothing_iterations, args.keep_fraction, args.scale)
        return import_mesh(path, cfg, spacing=1.0 if args.spacing is None else args.spacing, **ports)
    from abf_ros.geometry.mask import MaskImport, import_mask

    cfg = MaskImport(args.pixel_size, args.slab, args.threshold)
    return import_mask(path, cfg, spacing=args.spacing, progress=progress, **ports)


def parser() -> argparse.ArgumentParser:
    ap = Parser(prog="abf-geometry", description=DESCRIPTION)
    sub = ap.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="a procedural retina-like network",
                       description="Generate a seeded retina-like network: an inlet arteriole branching over "
                                   "several generations (Murray's law) into capillaries that merge back into an "
                                   "outlet venule, in a thin periodic slab.")
    g.add_argument("--preset", choices=PRESETS, default="retina",
                   help="starting point: 'retina' (576 x 528 x 24, 32 capillaries) or 'retina-small' "
                        "(192 x 176 x 24, 8 capillaries); the options below override it")
    add_generator_options(g)
    _add_flow_options(g)

    im = sub.add_parser("import", help="a vessel mesh or a 2D vessel mask",
                        description="Import a user's geometry. Meshes (.stl .obj .ply) must be watertight and not "
                                    "self-intersecting; they are Laplacian-smoothed and decimated as in the paper. "
                                    "Masks (.png .jpg .tif .bmp .npy) become tubes along their skeleton, with "
                                    "radii from the distance transform, in a slab.")
    im.add_argument("path", type=Path, help="mesh or mask file")
    im.add_argument("--spacing", type=float, help="grid spacing (default: 1 for meshes, the pixel size for masks)")
    add_import_options(im)
    im.add_argument("--port-radius", type=float,
                    help="radius of the cylinder joining outlet to inlet through the periodic seam "
                         "(default: the vessel depth at the ports)")
    _add_flow_options(im)

    add_crop_parser(sub)

    info = sub.add_parser("info", help="describe a world", description="Print a world's grid, ports, target, "
                          "flow statistics and provenance.")
    info.add_argument("world", help="a saved .npz world or a catalogue name (retina, retina-small, "
                                    "toy-bifurcation)")
    info.add_argument("--json", action="store_true", help="print the full metadata as JSON")

    fig = sub.add_parser("figures", help="SDF and velocity slices as PNG",
                         description="Write the supplementary's figures: the SDF slice at height z with its zero "
                                     "isoline, and the x and y velocity components on that slice.")
    fig.add_argument("world", help="a saved .npz world or a catalogue name")
    fig.add_argument("-o", "--out", type=Path, default=Path("figures"), help="output directory (default figures/)")
    fig.add_argument("--z", type=float, default=12.0, help="height of the slice (default 12, the slab's middle)")
    return ap


def add_crop_parser(sub) -> None:
    c = sub.add_parser("crop", help="a region around the target as a world of its own",
                       description="Cut the region of a world that holds its last bifurcations before the target and "
                                   "make it a closed periodic world (abf_ros.geometry.crop): every vessel crossing the "
                                   "region's faces is routed through a padding beyond its high faces to one "
                                   "manifold, so the flow re-enters as in the parent's seam; the crop's Stokes flow "
                                   "carries the parent's flux through every opening (the routes' radii tuned over "
                                   "--rounds solves) in the parent's U_in units, and keeps the parent's coordinates, "
                                   "so the parent's policy steers in it (`abf-run --geometry CROP.npz --policy "
                                   "vracer`). Its inlet, where episodes start, is where the parent's reduced-model "
                                   "trajectories from the network inlet (--policy, --entry-trials) enter the region: "
                                   "the route point nearest their median entry, moved --inset along the route. Its "
                                   "target is the parent's if the region holds it, else the route's last point inside. "
                                   "Keep the region's faces a vessel's width or more from the target: a face closes "
                                   "the vessel around its route with a flat cap, where swimmers pressing on past the "
                                   "target stick.")
    c.add_argument("world", help="the parent: a catalogue name (retina, retina-small, toy-bifurcation) or a .npz")
    c.add_argument("--lower", type=_point, help="the region's low corner 'x,y,z' (parent coordinates; default: "
                                                "from --bifurcations and --margin)")
    c.add_argument("--upper", type=_point, help="the region's high corner 'x,y,z'")
    c.add_argument("--bifurcations", type=int, default=1,
                   help="without --lower/--upper: the region is the box around the target and the last this many "
                        "bifurcations of the route to it, widened by --margin in x and y, the whole slab in z "
                        "(default 1)")
    c.add_argument("--margin", type=float, default=10.0, help="widening of that box, length units (default 10)")
    c.add_argument("--start", type=_point, help="the crop's inlet 'x,y,z' (default: from the parent's trajectories)")
    c.add_argument("--policy", default="vracer", help="the policy of the parent's trajectories (default vracer)")
    c.add_argument("--entry-trials", type=int, default=32, help="parent trajectories from its inlet (default 32)")
    c.add_argument("--noise-D", type=float, default=None, help="their noise D (default D_sim)")
    c.add_argument("--inset", type=float, default=10.0,
                   help="how far along the route past the entry the inlet lies, so the ABF's body starts inside "
                        "the region (default 10 length units)")
    c.add_argument("--rounds", type=int, default=4, help="Stokes solves that tune the flux split (default 4)")
    c.add_argument("--pad", type=float, default=0.0, help="padding width (default: twice the widest opening's "
                                                          "diameter)")
    c.add_argument("--name", help="the crop's world name (default <parent>-crop)")
    c.add_argument("-o", "--out", type=Path, help="output .npz (default <name>.npz)")
    c.add_argument("--quiet", action="store_true", help="no progress bars")


def crop_region(parent: CapillaryFlow, route: np.ndarray, bifurcations: int, margin: float) -> tuple[
        np.ndarray, np.ndarray]:
    """The box around the target and the last ``bifurcations`` junctions of ``route``, widened by ``margin`` in x
    and y, the parent's whole slab in z."""
    from abf_ros.geometry.routes import find_bifurcations

    found = find_bifurcations(parent, route)
    if len(found) < bifurcations:
        raise GeometryError(f"the route to the target has {len(found)} bifurcations, fewer than {bifurcations}")
    pts = np.array([b.centre for b in found[len(found) - bifurcations:]] + [parent.target.tolist()])
    g = parent.grid
    top = g.lower + g.spacing * (np.asarray(g.shape) - 1)
    lower = np.maximum(np.r_[pts[:, :2].min(axis=0) - margin, g.lower[2]], g.lower)
    upper = np.minimum(np.r_[pts[:, :2].max(axis=0) + margin, top[2]], top)
    return lower, upper


def crop_start(parent: CapillaryFlow, route: np.ndarray, lower: np.ndarray, upper: np.ndarray,
               args: argparse.Namespace) -> tuple[np.ndarray, dict]:
    """The crop's inlet: the route point nearest the median entry into the region of the parent's trajectories
    from its inlet, moved ``args.inset`` along the route; and how it was found."""
    from abf_app.evaluation import run_episodes
    from abf_ros.geometry.crop import entry_point
    from abf_ros.sde_params import SDEParams
    from abf_ros.units import D_SIM
    from policy_node.policies import load_policy
    from sim_node.worlds.sde import SDEWorld

    params = SDEParams(noise_D=D_SIM if args.noise_D is None else args.noise_D)
    world = SDEWorld(parent, params, num_walkers=args.entry_trials, seed=0)
    episodes = run_episodes(world, load_policy(args.policy, parent), record=args.entry_trials,
                            desc=None if args.quiet else "parent trajectories")
    median, entries = entry_point(lower, upper, episodes.trajectories)
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s0 = s[int(np.argmin(np.linalg.norm(route - median, axis=1)))] + args.inset
    start = np.array([np.interp(s0, s, route[:, a]) for a in range(3)])
    return start, {"policy": args.policy, "trials": args.entry_trials, "noise_D": params.noise_D,
                   "entered": len(entries), "median_entry": median.tolist(), "inset": args.inset,
                   "entry_spread": float(np.linalg.norm(entries - median, axis=1).max())}


def crop_command(args: argparse.Namespace) -> int:
    from abf_ros.geometry.crop import CropConfig, crop_world
    from abf_ros.geometry.routes import target_route

    parent = load_any(args.world, progress=not args.quiet)
    route, _ = target_route(parent)
    if (args.lower is None) != (args.upper is None):
        raise GeometryError("give both --lower and --upper, or neither")
    lower, upper = ((args.lower, args.upper) if args.lower is not None
                    else crop_region(parent, route, args.bifurcations, args.margin))
    entry = None
    start = args.start
    if start is None:
        start, entry = crop_start(parent, route, lower, upper, args)
    from abf_ros.geometry.catalog import WORLD_NAMES

    ref = args.world if args.world in WORLD_NAMES else str(Path(args.world).resolve())
    world = crop_world(parent, lower, upper, start=start, name=args.name, parent_ref=ref, route=route,
                       config=CropConfig(pad=args.pad, rounds=args.rounds), progress=not args.quiet)
    world.meta["crop"]["entry"] = entry or {"given": np.asarray(start).tolist()}
    out = args.out if args.out is not None else Path(f"{world.name}.npz")
    world.save(out)
    print(f"wrote {out}")
    print(summary(world))
    c = world.meta["crop"]
    print(f"crop       region {np.round(c['lower'], 2).tolist()} - {np.round(c['upper'], 2).tolist()}, "
          f"{len(c['openings'])} openings, flux split within {100 * c['flux_split_error'][-1]:.2g}% of the "
          f"parent's inlet flux")
    return 0


def load_any(name: str, progress: bool = True) -> CapillaryFlow:
    """A world from a catalogue name or a file, geometry-only files included."""
    from abf_ros.geometry.catalog import WORLD_NAMES, get_world

    if name in WORLD_NAMES:
        return get_world(name, progress=progress)
    return CapillaryFlow.load(name)


def finish(world: CapillaryFlow, args: argparse.Namespace, spec=None) -> int:
    """Solve (unless --no-flow) and save; print where. A generated network (``spec``) then gets its target
    placed from the solved flow, as the catalogue does."""
    if not args.no_flow:
        from abf_ros.flow import StokesConfig, solve_world

        cfg = StokesConfig(inlet_profile="max" if args.unit_max else "mean", rtol=args.rtol)
        world = solve_world(world, cfg, progress=not args.quiet)
        if spec is not None:
            from abf_ros.geometry.retina import place_target

            world = place_target(world, spec)
    out = args.out if args.out is not None else Path(f"{world.name}.npz")
    world.save(out)
    print(f"wrote {out}")
    print(summary(world))
    return 0


def summary(world: CapillaryFlow) -> str:
    g = world.grid
    fluid = float((world.sdf < 0).mean())
    lines = [f"world      {world.name}",
             f"grid       {g.shape[0]} x {g.shape[1]} x {g.shape[2]}, spacing {g.spacing:g}, origin "
             f"{tuple(round(o, 4) for o in g.origin)}, periodic {g.periodic}",
             f"fluid      {100 * fluid:.2f}% of samples",
             f"inlet      {np.round(world.inlet, 3).tolist()}",
             f"outlet     {None if world.outlet is None else np.round(world.outlet, 3).tolist()}",
             f"target     {np.round(world.target, 3).tolist()}"]
    flow = world.meta.get("flow")
    if isinstance(flow, dict):
        lines.append(f"flow       inlet mean {flow.get('inlet_mean', float('nan')):.4g}, max speed "
                     f"{flow.get('max_speed', float('nan')):.4g}, MINRES {flow.get('minres_iterations')} it, "
                     f"residual {flow.get('momentum_relative_residual', float('nan')):.2e}, flux spread "
                     f"{flow.get('flux_spread_over_x_planes', float('nan')):.1e}")
    elif flow is None:
        lines.append("flow       none (geometry only: run `abf-flow solve`)")
    else:
        lines.append(f"flow       {flow}")
    prov = world.meta.get("provenance", {})
    lines.append(f"provenance {json.dumps({k: v for k, v in prov.items() if k != 'spec'})}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return _run(args)
    except AbfError as e:
        print(f"abf-geometry: error: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.command == "generate":
        from abf_ros.geometry.retina import retina_geometry

        spec = generator_spec(args.preset, args)
        return finish(retina_geometry(spec, progress=not args.quiet), args, spec)
    if args.command == "import":
        return finish(import_geometry(args.path, args, progress=not args.quiet), args)
    if args.command == "crop":
        return crop_command(args)
    if args.command == "info":
        world = load_any(args.world)
        if args.json:
            print(json.dumps({"grid": world.grid.to_dict(), "inlet": world.inlet.tolist(),
                              "outlet": None if world.outlet is None else world.outlet.tolist(),
                              "target": world.target.tolist(), **world.meta}, indent=2))
        else:
            print(summary(world))
        return 0
    if args.command == "figures":
        from abf_app.geometry_figures import world_figures

        for p in world_figures(load_any(args.world), args.out, args.z):
            print(f"wrote {p}")
        return 0
    raise AssertionError(args.command)  # argparse restricts the choices


if __name__ == "__main__":
    sys.exit(main())
