"""V-RACER with Remember-and-Forget Experience Replay (Novati & Koumoutsakos, ICML 2019), as the paper trains it.

Read beside the paper (symbols as there; mu_t, sigma_t are the behaviour policy that acted, pi^w the current one):

  rho_t      = pi^w(a_t | s_t) / mu_t(a_t | s_t)                       importance weight
  near       : 1 / c_max < rho_t < c_max                               ReF-ER's trust region in action space
  V_tbc(t)   = V(s_t) + min(1, rho_t) (r_t + gamma V_tbc(t+1) - V(s_t))   Retrace, backwards along an episode
  Q_ret(t)   = r_t + gamma V_tbc(t+1)                                  with V_tbc(T) = 0 at a terminal state and
                                                                       V_tbc(T) = V(s_T) at a truncated one
  g_V        = (V_tbc(t) - V(s_t)) grad V(s_t)                         value gradient, all samples
  g_pi       = rho_t (Q_ret(t) - V(s_t)) grad log pi^w(a_t | s_t)       off-policy gradient, near-policy samples
  g_ReF-ER   = beta g_pi - (1 - beta) grad KL(mu_t || pi^w)              KL penalty, all samples
  beta      <- (1 - eta) beta + eta [far-policy fraction <= D]         after every update
  c_max(t)   = 1 + (c_max - 1) / (1 + A t),  eta(t) = eta / (1 + A t)  optional annealing (A = 0 in the paper)

The replay memory is a FIFO laid out as (rows, walkers): column k is walker k's stream of consecutive
experiences, episode after episode, so the backward Retrace sweep is one loop over rows, vectorised over walkers.
As in Korali, each experience keeps the V(s_t) and rho_t it had when last drawn into a mini-batch; the sweep
turns these into V_tbc and Q_ret every ``retrace_interval`` updates, and the far-policy fraction counts them.
Rewards enter the memory divided by ``reward_scale``, so V is in those learning units.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from policy_node.rl.config import VRacerConfig
from policy_node.rl.network import ACTION_DIM, PolicyValueNet

CONTINUES, TERMINAL, TRUNCATED = 0, 1, 2
"""How an experience's episode goes on: to the next row of its column, to a terminal state, or to a time limit."""

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# -- the formulas ----------------------------------------------------------------------------------------------
def gaussian_log_prob(a: torch.Tensor, mean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """log N(a; mean, diag(sigma^2)), summed over the action components: (B, 3) -> (B,)."""
    z = (a - mean) / sigma
    return (-0.5 * z * z - torch.log(sigma) - _LOG_SQRT_2PI).sum(-1)


def importance_weight(a: torch.Tensor, mean: torch.Tensor, sigma: torch.Tensor, behaviour_mean: torch.Tensor,
                      behaviour_sigma: torch.Tensor) -> torch.Tensor:
    """rho = pi(a|s) / mu(a|s), with pi = N(mean, sigma) the current policy and mu the behaviour policy."""
    return torch.exp(gaussian_log_prob(a, mean, sigma) - gaussian_log_prob(a, behaviour_mean, behaviour_sigma))


def near_policy(rho: torch.Tensor | np.ndarray, c_max: float):
    """ReF-ER's near-policy mask: 1/c_max < rho < c_max."""
    return (rho > 1.0 / c_max) & (rho < c_max)


def gaussian_kl(mean_p: torch.Tensor, sigma_p: torch.Tensor, mean_q: torch.Tensor,
                sigma_q: torch.Tensor) -> torch.Tensor:
    """KL(p || q) between diagonal Gaussians, summed over components: (B, 3) -> (B,)."""
    return (torch.log(sigma_q / sigma_p) + (sigma_p**2 + (mean_p - mean_q) ** 2) / (2.0 * sigma_q**2) - 0.5).sum(-1)


def updated_beta(beta: float, far_fraction: float, tolerance: float, eta: float) -> float:
    """ReF-ER: beta decays while too much of the replay is far-policy, and relaxes towards 1 otherwise."""
    return (1.0 - eta) * beta + (eta if far_fraction <= tolerance else 0.0)


def annealed(value: float, annealing: float, updates: int) -> float:
    """value / (1 + A t)."""
    return value / (1.0 + annealing * updates)


def retrace(reward: np.ndarray, value: np.ndarray, rho: np.ndarray, ending: np.ndarray,
            truncated_value: np.ndarray, bootstrap: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Retrace targets (V_tbc, Q_ret) for experience streams stored chronologically along axis 0.

    reward, value, rho, ending, truncated_value: (T, W), row t of column w is experience t of walker w's stream;
    ending[t] says whether row t+1 continues its episode (CONTINUES), or it ended at a terminal state (TERMINAL) or
    at the time limit (TRUNCATED, bootstrapped from truncated_value[t] = V(s_T)). bootstrap (W,) is V of each
    stream's current state, the continuation of a last row that CONTINUES (an episode still running).
    """
    v_tbc = np.empty_like(value)
    q_ret = np.empty_like(value)
    c = np.minimum(1.0, rho)
    next_v = np.asarray(bootstrap, dtype=value.dtype)
    for t in range(value.shape[0] - 1, -1, -1):
        end = ending[t]
        next_v = np.where(end == CONTINUES, next_v, np.where(end == TRUNCATED, truncated_value[t], 0.0))
        q_ret[t] = reward[t] + gamma * next_v
        v_tbc[t] = value[t] + c[t] * (q_ret[t] - value[t])
        next_v = v_tbc[t]
    return v_tbc, q_ret


# -- the replay memory -----------------------------------------------------------------------------------------
class ReplayMemory:
    """FIFO of experiences, (rows, walkers); also caches V, rho and the Retrace targets each experience last had.

    Arrays (R = replay_size // walkers rows, W walkers), float32:
      state (R, W, 3), action (R, W, 3), reward (R, W) in learning units, behaviour_mean/sigma (R, W, 3),
      ending (R, W) int8 (CONTINUES / TERMINAL / TRUNCATED), final_state (R, W, 3) (s_T where TRUNCATED),
      value, rho, v_tbc, q_ret (R, W): the latest V(s_t), rho_t and their Retrace targets,
      far (R, W) bool: whether rho_t was outside ReF-ER's trust region, with far_count its sum.
    """

    ARRAYS = ("state", "action", "reward", "behaviour_mean", "behaviour_sigma", "ending", "final_state",
              "value", "rho", "v_tbc", "q_ret", "far")

    def __init__(self, capacity: int, walkers: int) -> None:
        self.walkers = int(walkers)
        self.rows = max(2, int(capacity) // self.walkers)
        r, w = self.rows, self.walkers
        self.state = np.zeros((r, w, 3), np.float32)
        self.action = np.zeros((r, w, ACTION_DIM), np.float32)
        self.reward = np.zeros((r, w), np.float32)
        self.behaviour_mean = np.zeros((r, w, ACTION_DIM), np.float32)
        self.behaviour_sigma = np.ones((r, w, ACTION_DIM), np.float32)
        self.ending = np.zeros((r, w), np.int8)
        self.final_state = np.zeros((r, w, 3), np.float32)
        self.value = np.zeros((r, w), np.float32)
        self.rho = np.ones((r, w), np.float32)
        self.v_tbc = np.zeros((r, w), np.float32)
        self.q_ret = np.zeros((r, w), np.float32)
        self.far = np.zeros((r, w), bool)
        self.far_count = 0
        self.head = 0
        """Next row to write (the oldest row once full)."""
        self.filled = 0
        """Rows written so far, at most rows."""

    @property
    def size(self) -> int:
        """Experiences stored."""
        return self.filled * self.walkers

    def append(self, state, action, reward, behaviour_mean, behaviour_sigma, ending, final_state, value) -> None:
        """Store one experience per walker (arrays with a leading walker axis), overwriting the oldest row."""
        h = self.head
        self.state[h], self.action[h], self.reward[h] = state, action, reward
        self.behaviour_mean[h], self.behaviour_sigma[h] = behaviour_mean, behaviour_sigma
        self.ending[h], self.final_state[h], self.value[h] = ending, final_state, value
        self.rho[h] = 1.0  # the behaviour policy is the current one when it acts
        self.far_count -= int(self.far[h].sum())
        self.far[h] = False
        self.v_tbc[h] = self.q_ret[h] = value
        self.head = (h + 1) % self.rows
        self.filled = min(self.filled + 1, self.rows)

    def count_far(self, c_max: float) -> None:
        """Recount the far-policy experiences from the cached rho (after c_max changed, or to check)."""
        stored = self.rho[: self.filled]
        self.far[: self.filled] = ~near_policy(stored, c_max)
        self.far_count = int(self.far[: self.filled].sum())

    @property
    def far_fraction(self) -> float:
        return self.far_count / max(self.size, 1)

    def chronological_rows(self) -> np.ndarray:
        """Row indices from oldest to newest."""
        if self.filled < self.rows:
            return np.arange(self.filled)
        return (self.head + np.arange(self.rows)) % self.rows

    def flat(self, name: str) -> np.ndarray:
        """A view of one array with rows and walkers merged (index = row * walkers + walker)."""
        a = getattr(self, name)
        return a.reshape(self.rows * self.walkers, *a.shape[2:])

    def state_dict(self) -> dict:
        return {"head": self.head, "filled": self.filled, "far_count": self.far_count,
                **{k: getattr(self, k).copy() for k in self.ARRAYS}}

    def load_state_dict(self, d: dict) -> None:
        for k in self.ARRAYS:
            if d[k].shape != getattr(self, k).shape:
                raise ValueError(f"replay array {k} has shape {d[k].shape}, expected {getattr(self, k).shape}")
            getattr(self, k)[...] = d[k]
        self.head, self.filled, self.far_count = int(d["head"]), int(d["filled"]), int(d["far_count"])


# -- the learner -----------------------------------------------------------------------------------------------
class VRacer:
    """The network, its optimiser, ReF-ER's beta and the replay memory; ``update`` is one gradient step."""

    def __init__(self, config: VRacerConfig, centre: np.ndarray, half_length: np.ndarray) -> None:
        self.config = config
        torch.manual_seed(config.seed)
        self.net = PolicyValueNet(centre, half_length, config.hidden, config.initial_sigma)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=config.learning_rate, fused=True)
        self.memory = ReplayMemory(config.replay_size, config.num_walkers)
        self.rng = np.random.default_rng([config.seed, 1])
        self.beta = float(config.beta)
        self.updates = 0
        self._last: dict[str, torch.Tensor] = {}
        # Torch views of the replay arrays: mini-batches gather and scatter without copies of the whole memory.
        self._t = {k: torch.from_numpy(self.memory.flat(k)) for k in ReplayMemory.ARRAYS}

    @property
    def far_fraction(self) -> float:
        """Fraction of the replay memory that is far-policy (by each experience's latest rho)."""
        return self.memory.far_fraction

    @property
    def c_max(self) -> float:
        return 1.0 + annealed(self.config.c_max - 1.0, self.config.annealing, self.updates)

    @property
    def eta(self) -> float:
        return annealed(self.config.learning_rate, self.config.annealing, self.updates)

    @torch.no_grad()
    def act(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sample a ~ N(mu(s), sigma(s)) for positions x (N, 3); returns (a, mu, sigma, V) as float32 arrays."""
        v, mu, sigma = self.net(torch.as_tensor(x, dtype=torch.float32))
        mu, sigma = mu.numpy(), sigma.numpy()
        a = mu + sigma * self.rng.standard_normal(mu.shape, dtype=np.float32)
        return a, mu, sigma, v.numpy()

    @torch.no_grad()
    def values(self, x: np.ndarray) -> np.ndarray:
        """V(s) for positions (N, 3), learning units."""
        return self.net(torch.as_tensor(x, dtype=torch.float32))[0].numpy()

    def refresh_targets(self, current_state: np.ndarray) -> None:
        """One backward Retrace sweep over the whole memory with the cached V and rho (see ``retrace``)."""
        m = self.memory
        rows = m.chronological_rows()
        truncated_value = np.zeros((len(rows), m.walkers), np.float32)
        ending = m.ending[rows]
        where = np.nonzero(ending == TRUNCATED)
        if where[0].size:
            truncated_value[where] = self.values(m.final_state[rows][where])
        v_tbc, q_ret = retrace(m.reward[rows], m.value[rows], m.rho[rows], ending, truncated_value,
                               self.values(current_state), self.config.gamma)
        m.v_tbc[rows], m.q_ret[rows] = v_tbc, q_ret
        m.count_far(self.c_max)

    def update(self) -> None:
        """One mini-batch gradient step of V-RACER with ReF-ER, then the beta update."""
        cfg, t = self.config, self._t
        idx = torch.from_numpy(self.rng.integers(0, self.memory.size, cfg.batch_size))
        s, a = t["state"][idx], t["action"][idx]
        mu_b, sigma_b = t["behaviour_mean"][idx], t["behaviour_sigma"][idx]
        v_tbc, q_ret = t["v_tbc"][idx], t["q_ret"][idx]

        value, mean, sigma = self.net(s)
        log_pi = gaussian_log_prob(a, mean, sigma)
        rho = importance_weight(a, mean.detach(), sigma.detach(), mu_b, sigma_b)
        near = near_policy(rho, self.c_max).float()
        advantage = q_ret - value.detach()

        value_loss = 0.5 * ((v_tbc - value) ** 2).mean()
        policy_loss = -(near * rho * advantage * log_pi).mean()  # its gradient is -g_pi
        kl = gaussian_kl(mu_b, sigma_b, mean, sigma).mean()
        loss = value_loss + self.beta * policy_loss + (1.0 - self.beta) * kl

        for group in self.optimizer.param_groups:
            group["lr"] = self.eta
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

        # What this mini-batch learnt about its samples feeds the next Retrace sweep and the far-policy count
        # (counted over distinct samples: a mini-batch may draw one experience twice).
        t["value"][idx] = value.detach()
        t["rho"][idx] = rho
        distinct = torch.unique(idx)
        far = t["far"]
        self.memory.far_count -= int(far[distinct].sum())
        far[idx] = near == 0
        self.memory.far_count += int(far[distinct].sum())
        self.beta = updated_beta(self.beta, self.far_fraction, cfg.far_policy_tolerance, self.eta)
        self.updates += 1
        self._last = {"value_loss": value_loss.detach(), "policy_loss": policy_loss.detach(), "kl": kl.detach(),
                      "batch_near_fraction": near.mean(), "sigma": sigma.detach().mean()}

    def losses(self) -> dict[str, float]:
        """The latest update's losses and batch statistics (converted only when someone asks)."""
        return {k: float(v) for k, v in self._last.items()}

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "optimizer": self.optimizer.state_dict(), "beta": self.beta,
                "updates": self.updates, "rng": self.rng.bit_generator.state,
                "memory": self.memory.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.net.load_state_dict(d["net"])
        self.optimizer.load_state_dict(d["optimizer"])
        self.beta, self.updates = float(d["beta"]), int(d["updates"])
        self.rng.bit_generator.state = d["rng"]
        self.memory.load_state_dict(d["memory"])
