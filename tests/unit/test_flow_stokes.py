"""Validation of the Stokes solver against the issue's criteria: Poiseuille, flux conservation, divergence,
symmetric split; plus its normalisation and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import FlowError, GeometryError
from abf_ros.flow import StokesConfig, solve_stokes, solve_world
from abf_ros.geometry.ports import join_ports
from abf_ros.geometry.retina import RetinaSpec, retina_geometry
from abf_ros.geometry.tubes import Tubes, periodic_grid, sdf_on_grid
from abf_ros.geometry.world import CapillaryFlow


def pipe(radius: float, length: float = 4.0):
    """A straight periodic pipe along x of ``radius`` cells, centred between cells."""
    n = int(2 * radius + 4)
    grid = periodic_grid((length, n, n), 1.0)
    c = n / 2
    sdf = sdf_on_grid(Tubes(np.array([[-10.0, c, c]]), np.array([[length + 10.0, c, c]]), np.array([radius])), grid)
    return grid, sdf, c


def poiseuille_error(radius: float) -> float:
    grid, sdf, c = pipe(radius)
    sol = solve_stokes(grid, sdf, np.array([1.0, c, c]), normalise=False)  # body force 1, mu = 1
    x = grid.points()
    r2 = (x[..., 1] - c) ** 2 + (x[..., 2] - c) ** 2
    exact = np.where(r2 < radius**2, (radius**2 - r2) / 4.0, 0.0)  # u = f (R^2 - r^2) / (4 mu)
    u = sol.cell_velocity()
    assert np.abs(u[..., 1:]).max() < 1e-6 * exact.max()
    return float(np.sqrt(((u[..., 0] - exact) ** 2).sum() / (exact**2).sum()))


def test_poiseuille_error_falls_with_resolution_and_is_small_at_radius_10():
    errors = [poiseuille_error(r) for r in (3.0, 5.0, 10.0)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] <= 0.03
    # Second order: halving h (R 5 -> 10 cells) should cut the error by well over 2.
    assert errors[1] / errors[2] > 3.0


def test_poiseuille_body_force_matches_unit_mean_inlet():
    radius = 8.0
    grid, sdf, c = pipe(radius)
    sol = solve_stokes(grid, sdf, np.array([1.0, c, c]))
    assert sol.info["inlet_mean"] == pytest.approx(1.0)
    # Mean velocity U = f R^2 / (8 mu): the force that gives U = 1 is 8 / R^2 (to the staircase's accuracy).
    assert sol.body_force[0] == pytest.approx(8.0 / radius**2, rel=0.05)
    assert sol.info["inlet_max"] == pytest.approx(2.0, rel=0.05)
    peak = solve_stokes(grid, sdf, np.array([1.0, c, c]), StokesConfig(inlet_profile="max"))
    assert peak.info["inlet_max"] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def small_network():
    world = retina_geometry(RetinaSpec.small(spacing=2.0))
    return world, solve_stokes(world.grid, world.sdf, world.inlet)


def test_network_flux_is_conserved_through_every_cross_section(small_network):
    world, sol = small_network
    flux = sol.flux_through_planes(0)
    assert np.all(flux > 0)
    assert (flux.max() - flux.min()) / flux.mean() <= 0.005
    # The same on the cell-centred velocity users get (trapezoidal sum over each plane of samples).
    u = sol.cell_velocity()[..., 0].sum(axis=(1, 2)) * world.grid.spacing**2
    assert (u.max() - u.min()) / u.mean() <= 0.005


def test_network_is_discretely_divergence_free_and_no_slip(small_network):
    world, sol = small_network
    speed = np.linalg.norm(sol.cell_velocity(), axis=-1)
    assert np.abs(sol.divergence()).max() * world.grid.spacing <= 1e-3 * speed.max()
    assert np.all(speed[world.sdf >= 0] == 0)
    assert sol.info["inlet_mean"] == pytest.approx(1.0)
    assert sol.info["momentum_relative_residual"] < 1e-3


def diamond(offset: float):
    """Inlet along x that splits into two mirror-image branches (about the grid's mid-plane y) that rejoin."""
    grid = periodic_grid((96.0, 48.0, 16.0), 1.0)
    y0, z0 = 24.0, 8.0
    split, join = np.array([30.0, y0, z0]), np.array([66.0, y0, z0])
    up, down = np.array([48.0, y0 + offset, z0]), np.array([48.0, y0 - offset, z0])
    a = np.stack([split, up, split, down, np.array([10.0, y0, z0])])
    b = np.stack([up, join, down, join, split])
    tubes = Tubes(a, b, np.array([3.0, 3.0, 3.0, 3.0, 4.0]))
    tubes = Tubes.concatenate([tubes, Tubes(np.array([[66.0, y0, z0]]), np.array([[86.0, y0, z0]]), [4.0]),
                               join_ports(np.array([10.0, y0, z0]), np.array([86.0, y0, z0]), 4.0, 96.0)])
    return grid, sdf_on_grid(tubes, grid), np.array([12.0, y0, z0])


def test_symmetric_bifurcation_splits_equally():
    grid, sdf, inlet = diamond(offset=10.0)
    sol = solve_stokes(grid, sdf, inlet)
    i = 48  # the x-face plane at x = 47.5, through both branches
    upper = sol.faces[0][i, 24:].sum()
    lower = sol.faces[0][i, :24].sum()
    assert upper > 0 and lower > 0
    assert upper == pytest.approx(lower, rel=0.01)
    assert upper + lower == pytest.approx(sol.flux_through_planes(0)[0], rel=1e-6)


def test_solver_refuses_bad_input():
    grid, sdf, c = pipe(4.0)
    with pytest.raises(FlowError, match="inlet point"):
        solve_stokes(grid, sdf, np.array([1.0, 1.0, 1.0]))
    with pytest.raises(FlowError, match="GiB"):
        solve_stokes(grid, sdf, np.array([1.0, c, c]), memory_limit_bytes=1e5)
    with pytest.raises(FlowError, match="thinner than the grid spacing"):
        lone = np.ones(grid.shape)
        lone[0, 5, 5] = -1.0  # one isolated fluid cell: no face between two fluid cells
        solve_stokes(grid, lone, grid.lower + np.array([0.0, 5.0, 5.0]))


def test_solve_world_rejects_disconnected_inlet_and_outlet():
    grid = periodic_grid((64.0, 32.0, 16.0), 1.0)
    # Two separate tubes: inlet and outlet are joined through the seam but not through the vessels.
    tubes = Tubes(np.array([[0.0, 16.0, 8.0], [40.0, 16.0, 8.0]]), np.array([[24.0, 16.0, 8.0], [64.0, 16.0, 8.0]]),
                  np.array([4.0, 4.0]))
    sdf = sdf_on_grid(tubes, grid)
    world = CapillaryFlow(grid=grid, sdf=sdf, velocity=np.zeros((*grid.shape, 3)), inlet=[8.0, 16.0, 8.0],
                          target=[20.0, 16.0, 8.0], outlet=[56.0, 16.0, 8.0], meta={"flow": None})
    with pytest.raises(GeometryError, match="not connected to the outlet"):
        solve_world(world)
