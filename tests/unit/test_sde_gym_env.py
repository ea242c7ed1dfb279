"""The Gymnasium envs over the batch engine: the vector env, the single env and their registration."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from abf_ros.errors import ConfigError
from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from sim_node.worlds.gym_env import ENV_ID as GYM_ID
from sim_node.worlds.gym_env import SDENavigationEnv, SDEVectorEnv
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


def test_registered_single_env_passes_the_checker(flow, starts):
    env = gym.make(GYM_ID, world=flow, starts=starts, t_max=2.0)
    assert isinstance(env.unwrapped, SDENavigationEnv)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=4)
    assert env.observation_space.contains(obs) and flow.sdf_at(obs[None])[0] < 0
    steps, t, trunc = 0, None, False
    while not trunc:  # the env's own time limit, T_max / dt steps (no TimeLimit wrapper)
        obs, _, term, trunc, info = env.step(np.zeros(3, dtype=np.float32))
        steps, t = steps + 1, info["time"]
        assert not term
    assert steps == 20 and t == pytest.approx(2.0)


def test_single_env_episodes_draw_fresh_noise_and_repeat_by_seed(flow, starts):
    env = SDENavigationEnv(flow, starts=starts, t_max=2.0, seed=5)

    def episode(seed=None):
        x0, info = env.reset(seed=seed)
        return x0, info["episode_id"], env.step(np.array([1.0, 0.0, 0.0], dtype=np.float32))[0]

    first, second = episode(), episode()
    assert first[1] != second[1]  # a new noise stream per episode
    again = SDENavigationEnv(flow, starts=starts, t_max=2.0, seed=5)
    np.testing.assert_array_equal(again.reset()[0], first[0])  # the constructor's seed seeds the episodes
    a, b = episode(seed=9), episode(seed=9)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)


def test_registered_vector_env_from_a_catalog_name():
    env = gym.make_vec(GYM_ID, num_envs=4, vectorization_mode="vector_entry_point", world="toy-bifurcation",
                       noise_D=0.0, t_max=1.0)
    assert isinstance(env, SDEVectorEnv) and env.num_envs == 4 and env.params.noise_D == 0.0
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4, 3) and env.observation_space.contains(obs)


def test_module_prefix_registers_and_bad_keywords_are_named(flow, starts):
    env = gym.make(f"sim_node.worlds.gym_env:{GYM_ID}", world=flow, starts=starts, swim_speed=0.3)
    assert env.unwrapped.params.swim_speed == 0.3
    with pytest.raises(ConfigError, match="SDEParams fields"):
        SDENavigationEnv(flow, starts=starts, noise=0.1)
