"""The time-optimal baseline against travel times known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.geometry.grid import Grid
from abf_ros.geometry.toy import bifurcation
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from policy_node.policies.base import load_policy
from policy_node.policies.optimal import cache_dir, solve_travel_time
from sim_node.worlds.sde import SDEWorld

RADIUS = 8.0
DELTA = 3.0


def tube(mean_speed: float, poiseuille: bool) -> CapillaryFlow:
    """A straight tube of radius 8 along x, target on its axis at x = 70."""
    g = Grid((101, 25, 25), 1.0)
    x = g.points()
    r = np.hypot(x[..., 1] - 12.0, x[..., 2] - 12.0)
    vel = np.zeros(x.shape)
    vel[..., 0] = 2.0 * mean_speed * (1.0 - (r / RADIUS) ** 2) if poiseuille else mean_speed
    vel[r >= RADIUS] = 0.0
    return CapillaryFlow(g, r - RADIUS, vel, inlet=[5.0, 12.0, 12.0], target=[70.0, 12.0, 12.0])


def zermelo_uniform(x: np.ndarray, target: np.ndarray, u: float, swim_speed: float) -> float:
    """Earliest T with |X - u T| = U T + delta: the reachable ball x + u T + U T B first touches the target ball."""
    d = target - x
    uv = np.array([u, 0.0, 0.0])
    a, b, c = uv @ uv - swim_speed**2, -2.0 * d @ uv - 2.0 * swim_speed * DELTA, d @ d - DELTA**2
    if abs(a) < 1e-12:
        return -c / b
    roots = np.roots([a, b, c])
    roots = roots[np.isreal(roots)].real
    roots = roots[roots > 0]
    return float(roots.min()) if roots.size else np.inf


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ABF_ROS_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("u, swim_speed", [(1.0, 0.2), (0.1, 0.5), (0.0, 1.0)])
def test_uniform_flow_matches_zermelo(u, swim_speed):
    flow = tube(u, poiseuille=False)
    tt = solve_travel_time(flow, swim_speed, target_radius=DELTA)
    for p in [(20.0, 12.0, 12.0), (40.0, 15.0, 12.0), (40.0, 17.0, 13.0), (55.0, 16.0, 10.0), (90.0, 12.0, 12.0)]:
        p = np.array(p)
        exact = zermelo_uniform(p, flow.target, u, swim_speed)
        got = float(tt.at(p))
        if np.isinf(exact):  # downstream of the target and slower than the flow: unreachable
            assert np.isinf(got), p
        else:
            assert got == pytest.approx(exact, rel=0.03), p


def test_poiseuille_axis_is_the_fast_lane():
    flow = tube(0.5, poiseuille=True)  # u_max = 1 on the axis
    tt = solve_travel_time(flow, 0.2, target_radius=DELTA)
    start = np.array([20.0, 12.0, 12.0])
    assert float(tt.at(start)) == pytest.approx((50.0 - DELTA) / (1.0 + 0.2), rel=0.01)
    off = np.array([20.0, 12.0, 18.0])  # slower flow off-axis: later, but sooner than drifting there
    assert float(tt.at(start)) < float(tt.at(off)) < (50.0 - DELTA) / (0.5 * (1 - (6 / 8) ** 2) * 2 + 0.2)


def test_cached_by_content():
    flow = tube(1.0, poiseuille=False)
    first = solve_travel_time(flow, 0.2, target_radius=DELTA)
    files = list(cache_dir().glob("travel-time-*.npz"))
    assert len(files) == 1
    again = solve_travel_time(flow, 0.2, target_radius=DELTA)
    np.testing.assert_array_equal(first.time, again.time)
    solve_travel_time(flow, 0.3, target_radius=DELTA)  # another U is another field
    assert len(list(cache_dir().glob("travel-time-*.npz"))) == 2


def test_optimal_swimmer_arrives_at_t_star():
    """Following p = -grad T / |grad T| without noise takes T*(x0), up to the grid's error."""
    flow = bifurcation()
    pol = load_policy("optimal-control", flow, swim_speed=0.2)
    starts = np.array([[10.0, 40.0, 12.0], [40.0, 42.0, 12.0], [80.0, 50.0, 13.0]])
    t_star = pol.travel_time(starts)
    assert np.all(np.isfinite(t_star))
    world = SDEWorld(flow, SDEParams(swim_speed=0.2, noise_D=0.0), num_walkers=3, seed=0)
    world.reset(starts)
    arrival = np.full(3, np.inf)
    while not world.done.all():
        res = world.step(pol(world.position))
        arrival[res.reached] = res.time[res.reached]
    np.testing.assert_allclose(arrival, t_star, rtol=0.05)
    # A branch the swimmer cannot leave against the flow (U < u) has no finite T*.
    assert np.isinf(pol.travel_time(np.array([120.0, 12.5, 12.0])))
