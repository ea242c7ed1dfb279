"""`abf-flow`: solve the Stokes flow of a geometry file (or re-solve a world with other settings)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from abf_ros.cli import Parser, writable_file
from abf_ros.errors import AbfError

DESCRIPTION = """\
Steady Stokes flow through a capillary world: staggered (MAC) finite volumes on the world's grid, no-slip on the
SDF wall, MINRES with algebraic-multigrid block preconditioning. The periodic network is driven through the
seam that joins outlet and inlet; velocity, pressure and the driving body force are scaled so that the inlet's
mean (or, with --unit-max, maximum) velocity is 1. The pressure is kept: the DPD world's body force is
meta["body_force"] - grad(pressure).
"""


def parser() -> argparse.ArgumentParser:
    ap = Parser(prog="abf-flow", description=DESCRIPTION)
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("solve", help="solve the Stokes flow of a world file",
                       description="Solve the Stokes flow of a geometry (from `abf-geometry generate --no-flow` "
                                   "or `abf-geometry import --no-flow`) or of a world, and write the world with "
                                   "velocity and pressure.")
    s.add_argument("world", type=Path, help="input .npz (geometry or world)")
    s.add_argument("-o", "--out", type=Path, help="output .npz (default: overwrite the input)")
    s.add_argument("--unit-max", action="store_true", help="unit maximum inlet velocity instead of unit mean")
    s.add_argument("--viscosity", type=float, default=1.0, help="mu, simulation units (scales pressure only)")
    s.add_argument("--rtol", type=float, default=1e-8, help="MINRES relative tolerance (default 1e-8)")
    s.add_argument("--maxiter", type=int, default=1000, help="MINRES iteration cap (default 1000)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        from abf_app.geometry_cli import summary
        from abf_ros.flow import StokesConfig, solve_world
        from abf_ros.geometry.world import CapillaryFlow

        cfg = StokesConfig(viscosity=args.viscosity, inlet_profile="max" if args.unit_max else "mean",
                           rtol=args.rtol, maxiter=args.maxiter)
        out = writable_file("--out" if args.out is not None else "world", args.world if args.out is None else args.out)
        world = solve_world(CapillaryFlow.load(args.world), cfg, progress=not args.quiet)
        world.save(out)
        print(f"wrote {out}")
        print(summary(world))
        return 0
    except AbfError as e:
        print(f"abf-flow: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
