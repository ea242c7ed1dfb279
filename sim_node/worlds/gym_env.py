"""The batch SDE world as Gymnasium environments, so any RL library can train on our capillary worlds.

Observation: the swimmer's position x (3,), simulation length units. Action: the swimming direction p_hat (3,),
normalised by the engine (zero: do not swim). Reward: the paper's r_t = -C dt + |x_{t-1} - x_T| - |x_t - x_T|.
An episode terminates on reaching the target and is truncated at T_max. Episodes start from the supplementary's
sampler, and each draws its noise from a fresh walker id, so no two episodes share noise.

Importing this module registers ENV_ID with both forms (Gymnasium 1.x has no plugin entry points; naming the
module in the id imports it first):

    gymnasium.make("sim_node.worlds.gym_env:abf_ros/SDENavigation-v0", world="toy-bifurcation", noise_D=0.1)
    gymnasium.make_vec("abf_ros/SDENavigation-v0", num_envs=64, vectorization_mode="vector_entry_point", ...)

``make`` gives ``SDENavigationEnv`` (one swimmer); ``make_vec`` in "vector_entry_point" mode gives
``SDEVectorEnv`` (all swimmers in one engine step; finished ones restart in the same step, Gymnasium's
SAME_STEP autoreset, the observation returned for them is the new start and ``infos["final_obs"]``, masked by
``infos["_final_obs"]``, the last position). Keywords: ``world`` (a catalog name or a CapillaryFlow), ``params``
(SDEParams) and any SDEParams field (``noise_D=0.1, dt=1.0``) overriding it, ``seed``, ``device``, ``starts``.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from abf_ros.errors import ConfigError
from abf_ros.geometry.catalog import get_world
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from sim_node.worlds.sde import SDEWorld
from sim_node.worlds.starts import StartConfig, StartSampler

ENV_ID = "abf_ros/SDENavigation-v0"
EPISODE_IDS = 1 << 40
"""The single env draws each episode's walker id below this (abf-train's evaluations use ids from here on)."""


def _setup(world: CapillaryFlow | str, params: SDEParams | None, sde: dict, seed: int,
           starts: StartSampler | StartConfig | None) -> tuple[CapillaryFlow, SDEParams, StartSampler]:
    """The flow, the parameters (``params`` with the keyword overrides) and the start sampler of an env."""
    flow = get_world(world, progress=False) if isinstance(world, str) else world
    try:
        params = replace(params or SDEParams(), **sde)
    except TypeError as e:  # an unknown keyword: name the allowed ones
        raise ConfigError("keyword", sorted(sde), "SDEParams fields") from e
    if not isinstance(starts, StartSampler):
        starts = StartSampler(flow, params, seed=seed, config=starts)
    return flow, params, starts


def _position_space(flow: CapillaryFlow) -> gym.spaces.Box:
    g = flow.grid
    return gym.spaces.Box(g.lower.astype(np.float32), g.upper.astype(np.float32), dtype=np.float32)


def _direction_space() -> gym.spaces.Box:
    return gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)


class SDENavigationEnv(gym.Env):
    """One swimmer in ``world``; ``starts`` (a sampler or its config) defaults to the supplementary's sampler.

    ``np_random`` draws every episode's start and noise stream: ``seed`` seeds it as ``reset(seed=seed)`` would,
    so a run that never passes a seed to ``reset`` is still reproducible."""

    metadata = {"render_modes": []}

    def __init__(self, world: CapillaryFlow | str = "retina", params: SDEParams | None = None, seed: int = 0,
                 device: str | None = None, starts: StartSampler | StartConfig | None = None, **sde) -> None:
        self.flow, self.params, self.starts = _setup(world, params, sde, seed, starts)
        self.world = SDEWorld(self.flow, self.params, 1, seed=seed, device=device)
        self.observation_space = _position_space(self.flow)
        self.action_space = _direction_space()
        super().reset(seed=seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """A new episode; ``seed`` re-seeds ``np_random``."""
        super().reset(seed=seed)
        episode = self.np_random.integers(0, EPISODE_IDS, size=1)
        self.world.reseed(episode)
        x = self.world.reset(self.starts.sample(1, rng=self.np_random))
        return x[0].astype(np.float32), {"episode_id": int(episode[0])}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        res = self.world.step(np.asarray(action, dtype=np.float32).reshape(1, 3))
        return (res.position[0].astype(np.float32), float(res.reward[0]), bool(res.reached[0]),
                bool(res.truncated[0]), {"time": float(res.time[0])})


class SDEVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` independent swimmers in ``world``, stepped together by the batch engine."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, world: CapillaryFlow | str = "retina", num_envs: int = 1, params: SDEParams | None = None,
                 seed: int = 0, device: str | None = None, starts: StartSampler | StartConfig | None = None,
                 **sde) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ConfigError("num_envs", num_envs, "an integer >= 1")
        self.flow, self.params, self.starts = _setup(world, params, sde, seed, starts)
        self.num_envs = int(num_envs)
        self.device = device
        self.single_observation_space = _position_space(self.flow)
        self.single_action_space = _direction_space()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._seed(seed)

    def _seed(self, seed: int) -> None:
        self.world = SDEWorld(self.flow, self.params, self.num_envs, seed=seed, device=self.device)
        self._rng = np.random.default_rng([seed, 0xE57])
        self._episode_ids = np.arange(self.num_envs, dtype=np.int64)
        self._next_episode = self.num_envs
        self.world.reseed(self._episode_ids)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """All walkers start new episodes; ``seed`` re-seeds the noise and the starts."""
        if seed is not None:
            self._seed(int(seed))
        x = self.world.reset(self.starts.sample(self.num_envs, rng=self._rng))
        return x.astype(np.float32), {"episode_id": self._episode_ids.copy()}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        res = self.world.step(np.asarray(actions, dtype=np.float32).reshape(self.num_envs, 3))
        terminated, truncated = res.reached, res.truncated
        done = terminated | truncated
        obs = res.position.astype(np.float32)
        infos: dict = {"time": res.time, "episode_id": self._episode_ids.copy()}
        if done.any():
            infos["final_obs"] = np.where(done[:, None], obs, 0.0).astype(np.float32)
            infos["_final_obs"] = done
            k = int(done.sum())
            self._episode_ids[done] = self._next_episode + np.arange(k)
            self._next_episode += k
            self.world.reseed(self._episode_ids, mask=done)
            x0 = res.position.copy()
            x0[done] = self.starts.sample(k, rng=self._rng)
            obs[done] = self.world.reset(x0, mask=done)[done]
        return obs, res.reward.astype(np.float32), terminated, truncated, infos


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="sim_node.worlds.gym_env:SDENavigationEnv",
                 vector_entry_point="sim_node.worlds.gym_env:SDEVectorEnv")
