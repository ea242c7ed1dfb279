"""The untrained policies: passive, greedy, geodesic (the simple baseline)."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from policy_node.policies.base import Policy, load_policy
from sim_node.worlds.sde import SDEWorld


@pytest.fixture(scope="module")
def flow():
    return bifurcation()


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("ABF_ROS_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


def test_passive_never_swims(flow):
    pol = load_policy("passive", flow)
    assert isinstance(pol, Policy) and pol.name == "passive"
    x = np.array([flow.inlet, flow.target])
    assert np.array_equal(pol(x), np.zeros((2, 3)))


def test_greedy_points_at_the_target(flow):
    pol = load_policy("greedy", flow)
    x = np.array([flow.inlet, flow.inlet + [10.0, 0.0, 0.0]])
    p = pol(x)
    want = (flow.target - x) / np.linalg.norm(flow.target - x, axis=1, keepdims=True)
    np.testing.assert_allclose(p, want, atol=1e-12)
    with pytest.raises(ConfigError, match="target"):
        load_policy("greedy", flow, target=[0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="x="):
        pol(np.zeros(3))


def test_geodesic_distance_goes_around_the_bend(flow):
    pol = load_policy("geodesic", flow)
    d = float(pol.distance(flow.inlet))
    straight = np.linalg.norm(flow.target - flow.inlet) - 5.0
    split = np.array([55.0, 40.0, 12.0])
    polyline = np.linalg.norm(split - flow.inlet) + np.linalg.norm(flow.target - split) - 5.0
    assert straight < d < polyline  # the line of sight leaves the lumen; the axes are a detour
    # In the inlet tube the way to the target is downstream, along +x.
    p = pol(np.array([[20.0, 40.0, 12.0]]))[0]
    assert p[0] > 0.9 and np.isclose(np.linalg.norm(p), 1.0)


def test_geodesic_swimmer_reaches_the_target_without_noise(flow):
    """From upstream of the target the flow helps; the geodesic only has to pick the right branch."""
    pol = load_policy("geodesic", flow)
    world = SDEWorld(flow, SDEParams(swim_speed=1.0, noise_D=0.0, t_max=200.0), num_walkers=3, seed=1)
    world.reset(np.array([[10.0, 40.0, 12.0], [30.0, 38.0, 12.0], [70.0, 45.0, 12.0]]))
    reached = np.zeros(3, dtype=bool)
    while not world.done.all():
        res = world.step(pol(world.position))
        reached |= res.reached
    assert reached.all()
