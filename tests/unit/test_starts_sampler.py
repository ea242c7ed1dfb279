"""Episode starts as in the supplementary: seeds from a reversed-flow release, Gaussian starts around them."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from sim_node.worlds.starts import StartConfig, StartSampler, farthest_points, release_trajectories


@pytest.fixture(scope="module")
def flow():
    return bifurcation()


@pytest.fixture(scope="module")
def sampler(flow):
    return StartSampler(flow, SDEParams(), seed=5)


def test_seeds_lie_upstream_of_the_target(flow, sampler):
    assert sampler.seeds.shape == (20, 3)
    assert np.all(flow.sdf_at(sampler.seeds) < 0)
    # The reversed flow carries the release from the target back towards the inlet: seeds cover the way there.
    assert sampler.seeds[:, 0].min() < 30.0
    # ...and they are spread out (farthest points), not clumped.
    d = np.linalg.norm(sampler.seeds[:, None] - sampler.seeds[None], axis=-1) + np.eye(20) * 1e9
    assert d.min() > 3.0


def test_starts_are_inside_and_near_their_mean(flow, sampler):
    x = sampler.sample(2000, rng=np.random.default_rng(0))
    assert x.shape == (2000, 3) and np.all(flow.sdf_at(x) < 0)
    means = np.vstack([flow.inlet, sampler.seeds])
    d = np.linalg.norm(x[:, None] - means[None], axis=-1)
    assert np.all(d.min(axis=1) <= 2 * 8.7 + 1e-9)


def test_means_are_the_inlet_or_the_seeds(flow):
    prm = SDEParams(t_max=100.0)
    cfg = StartConfig(num_particles=50, inlet_probability=1.0)
    only_inlet = StartSampler(flow, prm, seed=3, config=cfg)(500)
    assert np.all(np.linalg.norm(only_inlet - flow.inlet, axis=1) <= 2 * 8.7)
    never = StartSampler(flow, prm, seed=3, config=StartConfig(num_particles=50, inlet_probability=0.0))
    x = never(500)
    d = np.linalg.norm(x[:, None] - never.seeds[None], axis=-1).min(axis=1)
    assert np.all(d <= 2 * 8.7)
    assert np.linalg.norm(x - flow.inlet, axis=1).max() > 2 * 8.7  # seeds reach beyond the inlet's reach


def test_deterministic_for_a_seed(flow):
    cfg = StartConfig(num_particles=50)
    prm = SDEParams(t_max=50.0)
    a, b = StartSampler(flow, prm, seed=1, config=cfg), StartSampler(flow, prm, seed=1, config=cfg)
    np.testing.assert_array_equal(a.seeds, b.seeds)
    np.testing.assert_array_equal(a(10), b(10))
    np.testing.assert_array_equal(a(10), b(10))  # the sequence continues identically
    c = StartSampler(flow, prm, seed=2, config=cfg)
    assert not np.array_equal(a.seeds, c.seeds)


def test_release_diffuses_against_the_flow(flow):
    traj = release_trajectories(flow, SDEParams(noise_D=0.1, t_max=20.0), 0, StartConfig(num_particles=64))
    assert traj.shape == (21, 64, 3)
    np.testing.assert_allclose(traj[0], np.broadcast_to(flow.target, (64, 3)))
    # The upper branch points along +x away from the split; reversed, the particles drift back (-x).
    assert traj[-1, :, 0].mean() < flow.target[0] - 10.0


def test_farthest_points_spread():
    from abf_ros.geometry.grid import Grid
    from abf_ros.geometry.world import CapillaryFlow

    g = Grid((4, 4, 4), 1.0)
    box = CapillaryFlow(g, -np.ones(g.shape), np.zeros((*g.shape, 3)), inlet=[1, 1, 1], target=[0, 0, 0])
    pts = np.array([[0.1, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [1.5, 0, 0]])
    np.testing.assert_array_equal(farthest_points(box, pts, 2, np.zeros(3)), [[3, 0, 0], [1.5, 0, 0]])


def test_bad_config_is_named():
    with pytest.raises(ConfigError, match="sigma"):
        StartConfig(sigma=0.0)
    with pytest.raises(ConfigError, match="inlet_probability"):
        StartConfig(inlet_probability=1.5)
    with pytest.raises(ConfigError, match=r"^num_seeds=0 is not allowed: expected an integer in \[1, inf\)$"):
        StartConfig(num_seeds=0)
    assert type(StartConfig(num_particles=np.int64(8)).num_particles) is int
