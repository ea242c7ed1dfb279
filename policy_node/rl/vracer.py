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
experiences, episode after episode, so the backward Retrace sweep runs down each column independently.
As in Korali, each experience keeps the V(s_t) and rho_t it had when last drawn into a mini-batch; the sweep
turns these into V_tbc and Q_ret every ``retrace_interval`` updates, and the far-policy fraction counts them.
Rewards enter the memory divided by ``reward_scale``, so V is in those learning units.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import warp as wp

from abf_ros import warp_init
from policy_node.rl.config import VRacerConfig
from policy_node.rl.network import ACTION_DIM, SIGMA_FLOOR, PolicyValueNet

CONTINUES, TERMINAL, TRUNCATED = 0, 1, 2
"""How an experience's episode goes on: to the next row of its column, to a terminal state, or to a time limit."""
_TERMINAL, _TRUNCATED = wp.constant(TERMINAL), wp.constant(TRUNCATED)

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# -- the formulas (numpy, float32: the update below is written out by hand, see VRacer.update) -------------------
def gaussian_log_prob(a: np.ndarray, mean: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """log N(a; mean, diag(sigma^2)), summed over the action components: (B, 3) -> (B,)."""
    z = (a - mean) / sigma
    return (-0.5 * z * z - np.log(sigma)).sum(-1) - ACTION_DIM * _LOG_SQRT_2PI


def importance_weight(a: np.ndarray, mean: np.ndarray, sigma: np.ndarray, behaviour_mean: np.ndarray,
                      behaviour_sigma: np.ndarray) -> np.ndarray:
    """rho = pi(a|s) / mu(a|s), with pi = N(mean, sigma) the current policy and mu the behaviour policy."""
    return np.exp(gaussian_log_prob(a, mean, sigma) - gaussian_log_prob(a, behaviour_mean, behaviour_sigma))


def near_policy(rho: np.ndarray, c_max: float) -> np.ndarray:
    """ReF-ER's near-policy mask: 1/c_max < rho < c_max."""
    return (rho > 1.0 / c_max) & (rho < c_max)


def gaussian_kl(mean_p: np.ndarray, sigma_p: np.ndarray, mean_q: np.ndarray, sigma_q: np.ndarray) -> np.ndarray:
    """KL(p || q) between diagonal Gaussians, summed over components: (B, 3) -> (B,)."""
    return (np.log(sigma_q / sigma_p) + (sigma_p**2 + (mean_p - mean_q) ** 2) / (2.0 * sigma_q**2) - 0.5).sum(-1)


def updated_beta(beta: float, far_fraction: float, tolerance: float, eta: float) -> float:
    """ReF-ER: beta decays while too much of the replay is far-policy, and relaxes towards 1 otherwise."""
    return (1.0 - eta) * beta + (eta if far_fraction <= tolerance else 0.0)


def annealed(value: float, annealing: float, updates: int) -> float:
    """value / (1 + A t)."""
    return value / (1.0 + annealing * updates)


@wp.kernel
def _retrace_rows(reward: wp.array2d(dtype=float), value: wp.array2d(dtype=float), rho: wp.array2d(dtype=float),
                  ending: wp.array2d(dtype=wp.int8), truncated_value: wp.array2d(dtype=float), gamma: float,
                  next_v: wp.array(dtype=float), v_tbc: wp.array2d(dtype=float), q_ret: wp.array2d(dtype=float)):
    """``retrace`` in one thread, newest row first and along each row (the arrays' order in memory); next_v
    starts as the bootstrap values and holds each column's V_tbc(t + 1)."""
    rows = reward.shape[0]
    for k in range(rows):
        t = rows - 1 - k
        for w in range(reward.shape[1]):
            end = wp.int32(ending[t, w])
            after = next_v[w]
            if end == _TERMINAL:
                after = wp.float32(0.0)
            elif end == _TRUNCATED:
                after = truncated_value[t, w]
            q = reward[t, w] + gamma * after
            v = value[t, w]
            q_ret[t, w] = q
            after = v + wp.min(wp.float32(1.0), rho[t, w]) * (q - v)
            v_tbc[t, w] = after
            next_v[w] = after


def retrace(reward: np.ndarray, value: np.ndarray, rho: np.ndarray, ending: np.ndarray,
            truncated_value: np.ndarray, bootstrap: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Retrace targets (V_tbc, Q_ret) for experience streams stored chronologically along axis 0, in float32.

    reward, value, rho, ending, truncated_value: (T, W), row t of column w is experience t of walker w's stream;
    ending[t] says whether row t+1 continues its episode (CONTINUES), or it ended at a terminal state (TERMINAL) or
    at the time limit (TRUNCATED, bootstrapped from truncated_value[t] = V(s_T)). bootstrap (W,) is V of each
    stream's current state, the continuation of a last row that CONTINUES (an episode still running).
    A Warp kernel runs the backward recursion: as a numpy loop over rows it cost 10-20 ms per sweep of the
    131072-experience replay, 5-7% of the learner's time at 256 updates per sweep.
    """
    warp_init.init()
    arrays = [wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=float, device="cpu")
              for a in (reward, value, rho)]
    ends = wp.array(np.ascontiguousarray(ending, dtype=np.int8), dtype=wp.int8, device="cpu")
    cut = wp.array(np.ascontiguousarray(truncated_value, dtype=np.float32), dtype=float, device="cpu")
    start = wp.array(np.array(bootstrap, dtype=np.float32).reshape(-1), dtype=float, device="cpu")
    v_tbc = np.empty(np.shape(reward), np.float32)
    q_ret = np.empty_like(v_tbc)
    outputs = [wp.array(a, dtype=float, device="cpu", copy=False) for a in (v_tbc, q_ret)]
    wp.launch(_retrace_rows, dim=1, device="cpu", inputs=[*arrays, ends, cut, float(gamma), start, *outputs])
    return v_tbc, q_ret


# -- the replay memory -----------------------------------------------------------------------------------------
class ReplayMemory:
    """FIFO of experiences, (rows, walkers); also caches V, rho and the Retrace targets each experience last had.

    Arrays (R = replay_size // walkers rows, W walkers), float32:
      state (R, W, S): the network's input s_t (see PolicyValueNet.observe), action (R, W, 3), reward (R, W) in
      learning units, behaviour_mean/sigma (R, W, 3), ending (R, W) int8 (CONTINUES / TERMINAL / TRUNCATED),
      final_position (R, W, 3): the position x_T after a TRUNCATED experience,
      value, rho, v_tbc, q_ret (R, W): the latest V(s_t), rho_t and their Retrace targets,
      far (R, W) bool: whether rho_t was outside ReF-ER's trust region, with far_count its sum,
      behaviour_log_prob (R, W): log mu_t(a_t | s_t), fixed once the experience is stored (so not checkpointed).
    What a mini-batch reads and writes back (state, action, behaviour_mean/sigma, v_tbc, q_ret, value, rho) are
    views of one array ``record`` (R, W, RECORD) with an experience's fields side by side: a mini-batch is one
    gather of a few adjacent cache lines per sample, where separate arrays cost a cache miss per field (the
    update's largest cost with a replay of 131072 experiences far beyond the caches).
    """

    ARRAYS = ("state", "action", "reward", "behaviour_mean", "behaviour_sigma", "ending", "final_position",
              "value", "rho", "v_tbc", "q_ret", "far")
    RECORD_FIELDS = (("action", ACTION_DIM), ("behaviour_mean", ACTION_DIM), ("behaviour_sigma", ACTION_DIM),
                     ("behaviour_log_prob", 0), ("v_tbc", 0), ("q_ret", 0), ("value", 0), ("rho", 0))
    """The record's fields after the state, with their widths (0: a scalar per experience)."""

    def __init__(self, capacity: int, walkers: int, state_dim: int = 3) -> None:
        self.walkers = int(walkers)
        self.rows = max(2, int(capacity) // self.walkers)
        r, w = self.rows, self.walkers
        self.columns = {"state": slice(0, state_dim)}
        width = state_dim
        for name, k in self.RECORD_FIELDS:
            self.columns[name] = slice(width, width + k) if k else width
            width += max(k, 1)
        self.record = np.zeros((r, w, width), np.float32)
        for name, column in self.columns.items():
            setattr(self, name, self.record[:, :, column])
        self.behaviour_sigma[...] = 1.0
        self.rho[...] = 1.0
        self.reward = np.zeros((r, w), np.float32)
        self.ending = np.zeros((r, w), np.int8)
        self.final_position = np.zeros((r, w, 3), np.float32)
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

    def append(self, state, action, reward, behaviour_mean, behaviour_sigma, ending, final_position, value) -> None:
        """Store one experience per walker (arrays with a leading walker axis), overwriting the oldest row."""
        h = self.head
        self.state[h], self.action[h], self.reward[h] = state, action, reward
        self.behaviour_mean[h], self.behaviour_sigma[h] = behaviour_mean, behaviour_sigma
        self.behaviour_log_prob[h] = gaussian_log_prob(self.action[h], self.behaviour_mean[h], self.behaviour_sigma[h])
        self.ending[h], self.final_position[h], self.value[h] = ending, final_position, value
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
        if name in self.columns:
            return self.record.reshape(self.rows * self.walkers, -1)[:, self.columns[name]]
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
        self.behaviour_log_prob[...] = gaussian_log_prob(self.action, self.behaviour_mean, self.behaviour_sigma)
        self.head, self.filled, self.far_count = int(d["head"]), int(d["filled"]), int(d["far_count"])


# -- the learner -----------------------------------------------------------------------------------------------
class VRacer:
    """The network, its optimiser, ReF-ER's beta and the replay memory; ``update`` is one gradient step.

    The network is a torch module (acting, evaluation and policy files use its forward), but the update is
    written out by hand in numpy on views of the same parameter memory: a 64-unit network and a mini-batch of 128
    are far too small for a framework's per-operation overhead (autograd made an update ~1.4 ms on one CPU core,
    this ~0.2 ms). The gradient below is the one of

        L = mean 1/2 (V_tbc - V)^2 - beta mean[near rho (Q_ret - V) log pi] + (1 - beta) mean KL(mu || pi)

    with rho, near and V in the advantage held constant (a test checks it against torch autograd), and Adam is
    torch's (betas 0.9, 0.999, eps 1e-8).
    """

    ADAM_BETAS = (0.9, 0.999)
    ADAM_EPS = 1e-8

    def __init__(self, config: VRacerConfig, centre: np.ndarray, half_length: np.ndarray) -> None:
        self.config = config
        torch.manual_seed(config.seed)
        self.net = PolicyValueNet.of(config, centre, half_length)
        self.memory = ReplayMemory(config.replay_size, config.num_walkers, self.net.state_dim)
        self.rng = np.random.default_rng([config.seed, 1])
        self.beta = float(config.beta)
        self.updates = 0
        self._last: tuple[np.ndarray, ...] = ()
        self._record = self.memory.record.reshape(-1, self.memory.record.shape[-1])  # a view: row * walkers + walker
        self._far = self.memory.flat("far")
        # One flat parameter vector theta (the torch parameters become views of it), its gradient and Adam's moments.
        linears = [m for m in self.net.trunk if isinstance(m, torch.nn.Linear)] + [self.net.head]
        params = [p for lin in linears for p in (lin.weight, lin.bias)]
        self.theta = np.empty(sum(p.numel() for p in params), np.float32)
        self.grad = np.zeros_like(self.theta)
        self.adam_m = np.zeros_like(self.theta)
        self.adam_v = np.zeros_like(self.theta)
        self._layers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # (W, b, dW, db) views
        offset = 0
        views = []
        for p in params:
            n = p.numel()
            self.theta[offset:offset + n] = p.detach().numpy().ravel()
            p.requires_grad_(False)
            p.data = torch.from_numpy(self.theta[offset:offset + n]).view(p.shape)
            views.append((self.theta[offset:offset + n].reshape(p.shape),
                          self.grad[offset:offset + n].reshape(p.shape)))
            offset += n
        for k in range(0, len(views), 2):
            (w, dw), (b, db) = views[k], views[k + 1]
            self._layers.append((w, b, dw, db))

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
    def act(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sample a ~ N(mu(s), sigma(s)) for positions x (N, 3); returns (a, mu, sigma, V, s) as float32 arrays."""
        s = self.net.observe(torch.as_tensor(x, dtype=torch.float32))
        v, mu, sigma = self.net.outputs(s)
        mu, sigma = mu.numpy(), sigma.numpy()
        a = mu + sigma * self.rng.standard_normal(mu.shape, dtype=np.float32)
        return a, mu, sigma, v.numpy(), s.numpy()

    @torch.no_grad()
    def values(self, x: np.ndarray) -> np.ndarray:
        """V(s) for positions (N, 3), learning units."""
        return self.net(torch.as_tensor(x, dtype=torch.float32))[0].numpy()

    def refresh_targets(self, current_position: np.ndarray) -> None:
        """One backward Retrace sweep over the whole memory with the cached V and rho (see ``retrace``)."""
        m = self.memory
        rows = m.chronological_rows()
        truncated_value = np.zeros((len(rows), m.walkers), np.float32)
        ending = m.ending[rows]
        where = np.nonzero(ending == TRUNCATED)
        if where[0].size:
            truncated_value[where] = self.values(m.final_position[rows][where])
        v_tbc, q_ret = retrace(m.reward[rows], m.value[rows], m.rho[rows], ending, truncated_value,
                               self.values(current_position), self.config.gamma)
        m.v_tbc[rows], m.q_ret[rows] = v_tbc, q_ret
        m.count_far(self.c_max)

    def draw_batches(self, count: int) -> np.ndarray:
        """The experience indices of the next ``count`` mini-batches (count, batch_size), uniform over the memory:
        one draw for a control step's updates, the same numbers as ``count`` calls of ``update()`` draw."""
        return self.rng.integers(0, self.memory.size, (count, self.config.batch_size))

    def update(self, idx: np.ndarray | None = None) -> None:
        """One mini-batch gradient step of V-RACER with ReF-ER on the experiences ``idx`` (default: drawn here),
        then the beta update."""
        cfg, memory = self.config, self.memory
        n = cfg.batch_size
        if idx is None:
            idx = self.draw_batches(1)[0]
        batch = self._record[idx]  # one gather: the fields of a sample lie side by side (ReplayMemory)
        col = memory.columns
        a, mu_b, sigma_b = batch[:, col["action"]], batch[:, col["behaviour_mean"]], batch[:, col["behaviour_sigma"]]
        v_tbc, q_ret = batch[:, col["v_tbc"]], batch[:, col["q_ret"]]

        # forward: h_0 = s, h_l = tanh(W_l h_{l-1} + b_l), [V, mu, sigma'] = W h_L + b, sigma = softplus(sigma') + floor
        hidden = [batch[:, col["state"]]]
        for w, b, _, _ in self._layers[:-1]:
            z = hidden[-1] @ w.T
            z += b
            hidden.append(np.tanh(z, out=z))
        w_head, b_head, dw_head, db_head = self._layers[-1]
        out = hidden[-1] @ w_head.T
        out += b_head
        value, mean, pre = out[:, 0], out[:, 1:1 + ACTION_DIM], out[:, 1 + ACTION_DIM:]
        bound = self.net.mean_bound
        if bound > 0.0:
            squashed = np.tanh(mean)
            mean = bound * squashed
        cap = self.net.sigma_max
        if cap > 0.0:
            gate = 0.5 * (1.0 + np.tanh(0.5 * pre))  # logistic sigmoid
            sigma = SIGMA_FLOOR + (cap - SIGMA_FLOOR) * gate
        else:
            sigma = np.logaddexp(0.0, pre) + SIGMA_FLOOR

        log_pi = gaussian_log_prob(a, mean, sigma)
        rho = np.exp(log_pi - batch[:, col["behaviour_log_prob"]])
        near = near_policy(rho, self.c_max)
        advantage = q_ret - value

        # backward: dL/d[V, mu, sigma'] per sample, then through the layers
        inv_var = 1.0 / sigma**2
        diff, drift = a - mean, mean - mu_b
        w_pi = (-self.beta / n) * np.where(near, rho * advantage, 0.0)[:, None]  # dL/dlog pi
        w_kl = (1.0 - self.beta) / n
        d_out = np.empty_like(out)
        d_out[:, 0] = (value - v_tbc) / n
        d_out[:, 1:1 + ACTION_DIM] = (w_pi * diff + w_kl * drift) * inv_var
        if bound > 0.0:
            d_out[:, 1:1 + ACTION_DIM] *= bound * (1.0 - squashed**2)
        d_sigma = w_pi * (diff**2 * inv_var - 1.0) / sigma + w_kl * (1.0 - (sigma_b**2 + drift**2) * inv_var) / sigma
        if cap > 0.0:
            d_out[:, 1 + ACTION_DIM:] = d_sigma * (cap - SIGMA_FLOOR) * gate * (1.0 - gate)
        else:
            d_out[:, 1 + ACTION_DIM:] = d_sigma * 0.5 * (1.0 + np.tanh(0.5 * pre))  # softplus' = logistic sigmoid
        np.matmul(d_out.T, hidden[-1], out=dw_head)
        d_out.sum(0, out=db_head)
        d_h = d_out @ w_head
        for k in range(len(self._layers) - 2, -1, -1):
            w, _, dw, db = self._layers[k]
            d_z = np.square(hidden[k + 1])
            np.subtract(1.0, d_z, out=d_z)
            d_z *= d_h
            np.matmul(d_z.T, hidden[k], out=dw)
            d_z.sum(0, out=db)
            if k:
                d_h = d_z @ w
        self._adam_step(self.eta)

        # What this mini-batch learnt about its samples feeds the next Retrace sweep and the far-policy count
        # (counted over distinct samples: a mini-batch may draw one experience twice).
        record = self._record
        record[idx, col["value"]] = value
        record[idx, col["rho"]] = rho
        ordered = np.sort(idx)
        first = np.empty(n, bool)
        first[0] = True
        np.not_equal(ordered[1:], ordered[:-1], out=first[1:])
        distinct = ordered[first]
        far = self._far
        memory.far_count -= int(np.count_nonzero(far[distinct]))
        far[idx] = ~near
        memory.far_count += int(np.count_nonzero(far[distinct]))
        self.beta = updated_beta(self.beta, self.far_fraction, cfg.far_policy_tolerance, self.eta)
        self.updates += 1
        self._last = (v_tbc, value, near, rho, advantage, log_pi, mu_b, sigma_b, mean, sigma)  # for losses()

    def _adam_step(self, lr: float) -> None:
        """theta -= lr m_hat / (sqrt(v_hat) + eps), Adam's moments updated in place from self.grad."""
        b1, b2 = self.ADAM_BETAS
        g, m, v = self.grad, self.adam_m, self.adam_v
        step = self.updates + 1
        m *= b1
        m += (1.0 - b1) * g
        v *= b2
        v += (1.0 - b2) * g * g
        denom = np.sqrt(v) / math.sqrt(1.0 - b2**step) + self.ADAM_EPS
        self.theta -= (lr / (1.0 - b1**step)) * m / denom

    def losses(self) -> dict[str, float]:
        """The latest update's losses and batch statistics (none before the first update)."""
        if not self._last:
            return {}
        v_tbc, value, near, rho, advantage, log_pi, mu_b, sigma_b, mean, sigma = self._last
        kl = gaussian_kl(mu_b, sigma_b, mean, sigma)
        return {"value_loss": 0.5 * float(np.mean((v_tbc - value) ** 2)),
                "policy_loss": float(-np.mean(np.where(near, rho * advantage * log_pi, 0.0))),
                "kl": float(kl.mean()), "batch_near_fraction": float(near.mean()), "sigma": float(sigma.mean())}

    def state_dict(self) -> dict:
        return {"theta": self.theta.copy(), "adam_m": self.adam_m.copy(), "adam_v": self.adam_v.copy(),
                "beta": self.beta, "updates": self.updates, "rng": self.rng.bit_generator.state,
                "memory": self.memory.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.theta[...], self.adam_m[...], self.adam_v[...] = d["theta"], d["adam_m"], d["adam_v"]
        self.beta, self.updates = float(d["beta"]), int(d["updates"])
        self.rng.bit_generator.state = d["rng"]
        self.memory.load_state_dict(d["memory"])
