"""Stokes flow through capillary geometries: the solver and the step that turns a geometry into a world."""

from __future__ import annotations

import numpy as np

from abf_ros.errors import GeometryError
from abf_ros.flow.stokes import StokesConfig, StokesSolution, solve_stokes
from abf_ros.geometry.ports import check_connected, nearest_index
from abf_ros.geometry.world import CapillaryFlow

__all__ = ["StokesConfig", "StokesSolution", "solve_stokes", "solve_world"]


def solve_world(world: CapillaryFlow, config: StokesConfig | None = None, progress: bool = False) -> CapillaryFlow:
    """``world`` with its Stokes velocity and pressure (any previous flow is replaced).

    The solver's residuals and timings go to ``meta["flow"]``; ``meta["body_force"]`` is the uniform force
    density that drives the flow, so the DPD body force is body_force - grad(pressure).
    """
    cfg = StokesConfig() if config is None else config
    if world.outlet is not None:
        check_connected(world.grid, world.sdf, world.inlet, world.outlet)
    sol = solve_stokes(world.grid, world.sdf, world.inlet, cfg, progress=progress)
    if not sol.fluid[nearest_index(world.grid, world.target)]:
        raise GeometryError(f"the target {np.round(world.target, 3).tolist()} is in vessels not connected to the "
                            "inlet: no flow reaches it")
    meta = dict(world.meta)
    meta["flow"] = {"solver": "abf_ros.flow.stokes.solve_stokes", "config": cfg.to_dict(), **sol.info}
    meta["body_force"] = sol.body_force.tolist()
    return CapillaryFlow(grid=world.grid, sdf=world.sdf, velocity=sol.cell_velocity(), inlet=world.inlet,
                         target=world.target, pressure=sol.pressure, outlet=world.outlet, meta=meta)
