"""Route and bifurcation finding (abf_ros.geometry.routes): the route from the inlet to the target and the
junctions along it, on the toy Y and on a straight tube."""

from __future__ import annotations

import numpy as np

from abf_ros.geometry.grid import Grid
from abf_ros.geometry.routes import centre_heights, find_bifurcations, target_route
from abf_ros.geometry.world import CapillaryFlow


def straight_tube() -> CapillaryFlow:
    """One straight vessel of radius 5 along x, no junction, Poiseuille flow."""
    grid = Grid((81, 41, 25), 1.0)
    x = grid.points()
    r = np.hypot(x[..., 1] - 20.0, x[..., 2] - 12.0)
    velocity = np.zeros((*grid.shape, 3))
    velocity[..., 0] = np.clip(2.0 * (1.0 - (r / 5.0) ** 2), 0.0, None)
    return CapillaryFlow(grid=grid, sdf=r - 5.0, velocity=velocity, inlet=np.array([5.0, 20.0, 12.0]),
                         target=np.array([70.0, 20.0, 12.0]), meta={"name": "straight"})


def test_the_toy_bifurcation_is_found_on_the_route_and_a_straight_tube_has_none(toy_world):
    route, source = target_route(toy_world)
    assert "lumen" in source  # the toy world records no centreline route
    np.testing.assert_allclose(route[0], toy_world.inlet)
    np.testing.assert_allclose(route[-1], toy_world.target)
    assert (toy_world.sdf_at(route) < 0).all()
    (junction,) = find_bifurcations(toy_world, route)
    assert junction.branches == 3
    assert toy_world.sdf_at(np.array(junction.centre)) < 0
    assert np.linalg.norm(np.array(junction.centre[:2]) - [55.0, 40.0]) < 15.0  # the Y splits at (55, 40)

    tube = straight_tube()
    route, _ = target_route(tube)
    assert find_bifurcations(tube, route) == []


def test_a_recorded_centreline_route_is_taken_as_it_is():
    tube = straight_tube()
    path = [[5.0, 20.0, 12.0], [40.0, 20.0, 12.0], [70.0, 20.0, 12.0]]
    recorded = CapillaryFlow(grid=tube.grid, sdf=tube.sdf, velocity=tube.velocity, inlet=tube.inlet,
                             target=tube.target, meta={"name": "straight", "target_path": path})
    route, source = target_route(recorded)
    assert "target_path" in source
    np.testing.assert_array_equal(route, path)


def test_centre_heights_are_the_deepest_lumen_sample_of_each_column():
    tube = straight_tube()  # axis at y = 20, z = 12
    z = centre_heights(tube, np.array([10.0, 40.0, 60.0]), np.array([20.0, 18.0, 22.0]))
    np.testing.assert_array_equal(z, [12.0, 12.0, 12.0])
