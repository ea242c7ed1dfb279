"""The Gymnasium vector env over the batch engine."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from sim_node.worlds.gym_env import SDEVectorEnv
from sim_node.worlds.starts import StartConfig, StartSampler


@pytest.fixture(scope="module")
def flow():
    return bifurcation()


@pytest.fixture(scope="module")
def starts(flow):
    return StartSampler(flow, SDEParams(t_max=100.0), seed=0, config=StartConfig(num_particles=50))


def make(flow, starts, n=8, **kw):
    return SDEVectorEnv(flow, num_envs=n, params=SDEParams(t_max=2.0, **kw), seed=3, starts=starts)


def test_spaces_and_reset(flow, starts):
    env = make(flow, starts)
    obs, info = env.reset(seed=1)
    assert env.observation_space.shape == (8, 3) and env.action_space.shape == (8, 3)
    assert obs.dtype == np.float32 and obs.shape == (8, 3)
    assert env.single_observation_space.contains(obs[0])
    assert np.all(flow.sdf_at(obs) < 0)
    obs2, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs, obs2)


def test_truncation_autoresets_in_the_same_step(flow, starts):
    env = make(flow, starts)
    obs0, _ = env.reset(seed=0)
    total = np.zeros(8)
    for t in range(20):
        obs, rew, term, trunc, info = env.step(np.zeros((8, 3), dtype=np.float32))
        total += rew
        if t < 19:
            assert not (term | trunc).any()
    assert trunc.all() and not term.any()
    assert info["_final_obs"].all()
    assert not np.array_equal(info["final_obs"], obs)  # the returned observation is the next episode's start
    assert np.all(info["episode_id"] == np.arange(8)) and env._episode_ids.min() == 8
    d = np.linalg.norm(obs0 - flow.target, axis=1) - np.linalg.norm(info["final_obs"] - flow.target, axis=1)
    np.testing.assert_allclose(total, -1.0 * 2.0 + d, atol=1e-3)  # the rewards telescope: -C T_max + shaping
    _, _, term, trunc, _ = env.step(np.zeros((8, 3), dtype=np.float32))
    assert not (term | trunc).any()  # the new episodes are running


def test_reaching_terminates(flow, starts):
    env = SDEVectorEnv(flow, num_envs=2, params=SDEParams(swim_speed=3.0, noise_D=0.0), seed=0, starts=starts)
    env.reset(seed=0)
    env.world.reset(np.array([flow.target + [-8.0, -3.0, 0.0]] * 2))
    for _ in range(100):
        _, rew, term, _, info = env.step(np.tile(flow.target, (2, 1)) - env.world.position)
        if term.any():
            break
    assert term.all()
    np.testing.assert_array_less(np.linalg.norm(info["final_obs"] - flow.target, axis=1), 5.0)
