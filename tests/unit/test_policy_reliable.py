"""The success-optimal baseline: its time horizon, its hedge against noise, its inputs and its cache."""

from __future__ import annotations

import numpy as np
import pytest

from abf_app.evaluation import EvalConfig, evaluate
from abf_ros.errors import ConfigError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.world import CapillaryFlow
from policy_node.policies.reliable import SuccessProblem, solve_success


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ABF_ROS_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def upstream_tube() -> CapillaryFlow:
    """Flow 0.1 along +x in a tube of radius 4; the target lies 30 upstream of the start (net speed 0.1 swimming
    at U = 0.2 against it: the ball's edge is 25 / 0.1 = 250 time units away)."""
    g = Grid((61, 11, 11), 1.0)
    x = g.points()
    r = np.hypot(x[..., 1] - 5.5, x[..., 2] - 5.5)
    vel = np.zeros(x.shape)
    vel[..., 0] = 0.1
    vel[r >= 4.0] = 0.0
    return CapillaryFlow(g, r - 4.0, vel, inlet=[45.5, 5.5, 5.5], target=[15.5, 5.5, 5.5],
                         meta={"name": "upstream-tube"})


def test_without_noise_the_chance_is_whether_t_max_suffices(upstream_tube):
    def chance(t_max: float) -> float:
        field = solve_success(upstream_tube, SuccessProblem(noise_D=0.0, discount=0.0, t_max=t_max, dt=2.0,
                                                            directions=14))
        return float(field.at(upstream_tube.inlet[None])[0])

    # The front where the chance passes 1/2 lies at T* = 250, smeared by the interpolation's diffusion.
    assert chance(170.0) < 0.05
    assert chance(250.0) == pytest.approx(0.5, abs=0.1)
    assert chance(400.0) > 0.95
    field = solve_success(upstream_tube, SuccessProblem(noise_D=0.0, discount=0.0, t_max=400.0, dt=2.0,
                                                        directions=14))
    p = field.direction(upstream_tube.inlet[None])[0]
    assert p[0] < -0.999  # straight upstream


def test_cached_field_is_the_computed_one(upstream_tube, tmp_path):
    pr = SuccessProblem(noise_D=0.05, t_max=40.0, dt=2.0, directions=14)
    a = solve_success(upstream_tube, pr)
    assert list((tmp_path / "cache").glob("success-*.npz"))
    b = solve_success(upstream_tube, pr)
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a.spread, b.spread)


@pytest.mark.parametrize(("field", "value"), [("noise_D", -0.1), ("swim_speed", 0.0), ("dt", 600.0),
                                              ("directions", 3), ("discount", -1.0)])
def test_bad_problem_names_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        SuccessProblem(**{field: value})


def test_hedges_against_noise_where_the_time_optimal_controller_does_not(toy_world):
    """The toy bifurcation at 40 D_sim, same noise for both (measured with 200 trials each: 96% against 76%)."""
    cfg = EvalConfig(noise_levels=(40.0,), trials=100, trajectories=0, optimality=False)
    rates = {spec: evaluate(toy_world, spec, cfg, progress=False)[0]["levels"][0]["success_rate"]
             for spec in ("max-success", "optimal-control")}
    assert rates["max-success"] > 0.9
    assert rates["max-success"] > rates["optimal-control"] + 0.1
