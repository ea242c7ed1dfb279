"""The batch SDE world as a Gymnasium vector environment, so any RL library can train on our capillary worlds.

Observation: the swimmer's position x (3,), simulation length units. Action: the swimming direction p_hat (3,),
normalised by the engine (zero: do not swim). Reward: the paper's r_t = -C dt + |x_{t-1} - x_T| - |x_t - x_T|.
An episode terminates on reaching the target and is truncated at T_max. Finished walkers restart in the same
step (Gymnasium's SAME_STEP autoreset) at a start from the supplementary's sampler; the observation returned
for them is the new start and ``infos["final_obs"]`` (masked by ``infos["_final_obs"]``) the last position.
Each episode draws its noise from a fresh walker id (its episode number), so no two episodes share noise.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from abf_ros.errors import ConfigError
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.sde_params import SDEParams
from sim_node.worlds.sde import SDEWorld
from sim_node.worlds.starts import StartSampler


class SDEVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` independent swimmers in ``flow``; ``starts`` defaults to the supplementary's sampler."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, flow: CapillaryFlow, num_envs: int = 1, params: SDEParams | None = None, seed: int = 0,
                 device: str | None = None, starts: StartSampler | None = None) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ConfigError("num_envs", num_envs, "an integer >= 1")
        self.flow = flow
        self.params = params or SDEParams()
        self.num_envs = int(num_envs)
        self.device = device
        self.starts = starts if starts is not None else StartSampler(flow, self.params, seed=seed)
        g = flow.grid
        self.single_observation_space = gym.spaces.Box(g.lower.astype(np.float32), g.upper.astype(np.float32),
                                                       dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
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
