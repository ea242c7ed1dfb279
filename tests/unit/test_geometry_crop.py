"""A crop of a network (abf_ros.geometry.crop): a closed periodic world whose flow carries the parent's fluxes
through every opening, in the parent's coordinates, steered by the parent's policy; abf-geometry crop makes it."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError, GeometryError
from abf_ros.geometry.crop import CropConfig, crop_world, entry_point, find_openings, region_indices
from abf_ros.geometry.routes import route_progress, target_route
from abf_ros.geometry.world import CapillaryFlow

LOWER, UPPER = (44.0, 18.0, 0.0), (80.0, 62.0, 24.0)  # the toy's split and both branches, its target beyond


@pytest.fixture(scope="module")
def crop(toy_world):
    route, _ = target_route(toy_world)
    return crop_world(toy_world, LOWER, UPPER, start=(54.0, 40.0, 12.0), route=route, config=CropConfig(rounds=2))


def test_the_region_has_one_inflow_and_two_outflows_with_the_parents_fluxes(toy_world):
    lo, hi = region_indices(toy_world, LOWER, UPPER)
    openings = find_openings(toy_world, lo, hi)
    assert sorted((o.axis, o.side) for o in openings) == [(0, -1), (0, 1), (0, 1)]
    q_in = np.pi * 6.0**2  # the toy's inlet flux, half of it into each branch
    inflow = next(o for o in openings if o.side < 0)
    assert inflow.parent_flux == pytest.approx(-q_in, rel=0.01)
    assert sum(o.parent_flux for o in openings) == pytest.approx(0.0, abs=0.02 * q_in)


def test_the_crop_is_closed_periodic_and_carries_the_parents_split(crop, toy_world):
    c = crop.meta["crop"]
    assert crop.grid.periodic == (True, True, True) and crop.grid.origin == LOWER  # parent coordinates
    assert c["flux_split_error"][-1] < 0.01
    for o in c["openings"]:
        assert o["crop_flux"] == pytest.approx(o["parent_flux"], rel=0.02)
    # inside the region, away from its faces, the lumen and the flow are the parent's
    x = toy_world.grid.points()[50:75, 30:50, 12].reshape(-1, 3)
    x = x[toy_world.sdf_at(x) < -1.5]
    np.testing.assert_allclose(crop.sdf_at(x), toy_world.sdf_at(x), atol=0.05)
    u_c, u_p = crop.velocity_at(x), toy_world.velocity_at(x)
    assert np.linalg.norm(u_c - u_p, axis=1).mean() < 0.15 * np.linalg.norm(u_p, axis=1).mean()
    # mass is conserved through the routes that close it: every x plane carries the inlet's flux
    assert crop.meta["flow"]["flux_spread_over_x_planes"] < 1e-6


def test_the_target_is_the_routes_last_point_inside_and_the_route_starts_at_the_inlet(crop, toy_world):
    lower, upper = np.asarray(LOWER), np.asarray(UPPER)
    assert np.all(crop.target >= lower) and np.all(crop.target <= upper) and crop.sdf_at(crop.target) < 0
    route = np.asarray(crop.meta["target_path"])
    np.testing.assert_allclose(route[0], crop.inlet)
    np.testing.assert_allclose(route[-1], crop.target)
    assert crop.target[1] > 40.0  # the upper branch, toward the parent's target (112, 63)
    assert route_progress(route, crop.target[None])[0] == pytest.approx(np.linalg.norm(np.diff(route, axis=0),
                                                                                       axis=1).sum())


def test_the_crop_saves_and_its_policy_is_the_parents(crop, tmp_path):
    from policy_node.rl.policy import shipped_policy

    path = crop.save(tmp_path / "crop.npz")
    again = CapillaryFlow.load(path)
    assert again.meta["crop"]["parent"] == "toy-bifurcation" and np.array_equal(again.sdf, crop.sdf)
    policy = shipped_policy(again)
    assert policy.world["name"] == "toy-bifurcation"
    assert policy(again.inlet[None]).shape == (1, 3)


def test_entry_point_is_where_trajectories_first_enter():
    t = np.linspace(0.0, 1.0, 11)
    tr = np.stack([np.stack([40 + 10 * t, 40 + 0 * t, 12 + 0 * t], 1),
                   np.stack([40 + 10 * t, 41 + 0 * t, 12 + 0 * t], 1)], axis=1)
    median, entries = entry_point((44, 0, 0), (80, 80, 24), tr)
    np.testing.assert_allclose(entries[:, 0], [44.0, 44.0])
    np.testing.assert_allclose(median, [44.0, 40.5, 12.0])
    with pytest.raises(GeometryError, match="enters"):
        entry_point((90, 0, 0), (95, 80, 24), tr)


def test_regions_that_cannot_be_closed_are_refused(toy_world):
    with pytest.raises(ConfigError, match="region"):
        crop_world(toy_world, (-5.0, 0.0, 0.0), (40.0, 80.0, 24.0))
    with pytest.raises(GeometryError, match="z faces"):
        crop_world(toy_world, (44.0, 18.0, 8.0), (80.0, 62.0, 16.0))
    with pytest.raises(GeometryError, match="inflows"):
        crop_world(toy_world, (10.0, 60.0, 0.0), (30.0, 75.0, 24.0))  # no vessel crosses it
