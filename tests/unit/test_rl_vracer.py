"""V-RACER's formulas against hand-computed values: Retrace, rho and the trust region, beta, the KL penalty, and
the hand-written update against torch autograd."""

import math

import numpy as np
import pytest
import torch

from abf_ros.errors import ConfigError
from policy_node.rl.config import VRacerConfig
from policy_node.rl.policy import SHIPPED_DIR, read_policy_file
from policy_node.rl.vracer import (
    CONTINUES,
    TERMINAL,
    TRUNCATED,
    ReplayMemory,
    VRacer,
    annealed,
    gaussian_kl,
    gaussian_log_prob,
    importance_weight,
    near_policy,
    retrace,
    updated_beta,
)


def test_retrace_matches_a_hand_computed_episode():
    # One walker: a 3-step episode ending at the target, then a 2-step episode cut by the time limit.
    r = np.array([1.0, 2.0, 3.0, 0.5, -1.0])
    v = np.array([10.0, 20.0, 30.0, 4.0, 5.0])
    rho = np.array([0.5, 2.0, 1.0, 0.25, 1.0])
    end = np.array([CONTINUES, CONTINUES, TERMINAL, CONTINUES, TRUNCATED])
    v_final = np.array([0, 0, 0, 0, 7.0])  # V(s_T) after the time limit
    gamma = 0.9
    # By hand, backwards (c = min(1, rho)):
    # episode 2: t=4 truncated: Q = -1 + 0.9*7 = 5.3; Vtbc = 5 + 1*(5.3 - 5) = 5.3
    #            t=3: Q = 0.5 + 0.9*5.3 = 5.27; Vtbc = 4 + 0.25*(5.27 - 4) = 4.3175
    # episode 1: t=2 terminal: Q = 3; Vtbc = 30 + 1*(3 - 30) = 3
    #            t=1: Q = 2 + 0.9*3 = 4.7; Vtbc = 20 + 1*(4.7 - 20) = 4.7
    #            t=0: Q = 1 + 0.9*4.7 = 5.23; Vtbc = 10 + 0.5*(5.23 - 10) = 7.615
    v_tbc, q_ret = retrace(r[:, None], v[:, None], rho[:, None], end[:, None], v_final[:, None],
                           np.array([123.0]), gamma)
    np.testing.assert_allclose(q_ret[:, 0], [5.23, 4.7, 3.0, 5.27, 5.3])
    np.testing.assert_allclose(v_tbc[:, 0], [7.615, 4.7, 3.0, 4.3175, 5.3])


def test_retrace_bootstraps_a_running_episode_and_keeps_walkers_apart():
    r = np.array([[1.0, 0.0], [1.0, 0.0]])
    v = np.zeros((2, 2))
    rho = np.ones((2, 2))
    end = np.array([[CONTINUES, CONTINUES], [CONTINUES, TERMINAL]])
    v_tbc, q_ret = retrace(r, v, rho, end, np.zeros((2, 2)), np.array([10.0, 99.0]), 1.0)
    # walker 0 is still running: its last experience continues into the current state, V = 10
    np.testing.assert_allclose(v_tbc[:, 0], [12.0, 11.0])
    # walker 1 ended: its current state (already a new episode) must not leak in
    np.testing.assert_allclose(v_tbc[:, 1], [0.0, 0.0])


def test_replay_is_fifo_per_walker():
    m = ReplayMemory(capacity=6, walkers=2)
    assert m.rows == 3
    for k in range(5):
        m.append(np.full((2, 3), k), np.zeros((2, 3)), np.full(2, k), np.zeros((2, 3)), np.ones((2, 3)),
                 np.zeros(2, np.int8), np.zeros((2, 3)), np.zeros(2))
    rows = m.chronological_rows()
    np.testing.assert_array_equal(m.reward[rows, 0], [2, 3, 4])
    assert m.size == 6


def test_importance_weight_is_the_density_ratio():
    a = np.array([[0.3, -0.2, 1.0]])
    mean, sigma = np.array([[0.1, 0.0, 0.8]]), np.array([[0.2, 0.3, 0.5]])
    mean_b, sigma_b = np.array([[0.0, 0.1, 1.0]]), np.array([[0.1, 0.1, 0.1]])

    def pdf(x, m, s):
        return np.prod(np.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi)))

    expected = pdf(a, mean, sigma) / pdf(a, mean_b, sigma_b)
    rho = importance_weight(a, mean, sigma, mean_b, sigma_b)
    assert rho.item() == pytest.approx(expected, rel=1e-5)
    assert gaussian_log_prob(a, mean, sigma).item() == pytest.approx(math.log(pdf(a, mean, sigma)), abs=1e-5)


def test_near_policy_is_the_open_interval_between_one_over_c_and_c():
    rho = np.array([0.2, 0.25, 0.26, 1.0, 3.99, 4.0, 7.0])
    assert near_policy(rho, 4.0).tolist() == [False, False, True, True, True, False, False]


def test_beta_shrinks_when_too_far_and_relaxes_otherwise():
    eta = 1e-4
    assert updated_beta(0.3, 0.2, 0.1, eta) == pytest.approx((1 - eta) * 0.3)
    assert updated_beta(0.3, 0.05, 0.1, eta) == pytest.approx((1 - eta) * 0.3 + eta)
    beta = 0.3
    for _ in range(20000):
        beta = updated_beta(beta, 0.0, 0.1, 1e-3)
    assert beta == pytest.approx(1.0, abs=1e-6)  # fixed point of the relaxation
    assert annealed(1e-4, 0.0, 10**6) == 1e-4
    assert annealed(1e-4, 1e-3, 1000) == pytest.approx(5e-5)


def test_kl_penalty_is_the_gaussian_kl():
    mean_b, sigma_b = np.array([[0.0, 0.0, 0.0]]), np.array([[0.1, 0.2, 0.3]])
    mean, sigma = np.array([[0.5, -0.3, 0.0]]), np.array([[0.1, 0.4, 0.1]])
    normal = torch.distributions.Normal
    reference = torch.distributions.kl_divergence(normal(torch.tensor(mean_b), torch.tensor(sigma_b)),
                                                  normal(torch.tensor(mean), torch.tensor(sigma)))
    assert gaussian_kl(mean_b, sigma_b, mean, sigma).item() == pytest.approx(reference.sum().item(), rel=1e-6)
    assert gaussian_kl(mean_b, sigma_b, mean_b, sigma_b).item() == pytest.approx(0.0, abs=1e-7)


def filled_learner(seed: int = 0, **overrides) -> VRacer:
    """A learner on a 2-walker memory filled with random experiences, half of them far from the current policy."""
    cfg = VRacerConfig(num_walkers=2, replay_size=64, batch_size=16, hidden=(8, 8), beta=0.4, seed=seed, **overrides)
    agent = VRacer(cfg, np.zeros(3), np.full(3, 10.0))
    with torch.no_grad():
        agent.net.head.weight.mul_(30.0)  # pre-activations of order one, where tanh and softplus bend
    rng = np.random.default_rng(seed)
    for _ in range(agent.memory.rows):
        x = rng.normal(0.0, 5.0, (2, 3)).astype(np.float32)
        a, mu, sigma, v, s = agent.act(x)
        mu = mu + rng.normal(0.0, 0.1, mu.shape).astype(np.float32)  # a behaviour policy other than the current one
        agent.memory.append(s, a, rng.normal(size=2), mu, sigma * 1.5, np.zeros(2, np.int8), x, v)
    agent.memory.v_tbc[...] = rng.normal(size=agent.memory.v_tbc.shape)
    agent.memory.q_ret[...] = rng.normal(size=agent.memory.q_ret.shape)
    return agent


def autograd_loss(agent: VRacer, idx: np.ndarray) -> torch.Tensor:
    """The V-RACER loss of the module docstring, written with torch autograd, for the same mini-batch."""
    t = {k: torch.from_numpy(agent.memory.flat(k)[idx]) for k in ("state", "action", "behaviour_mean",
                                                                   "behaviour_sigma", "v_tbc", "q_ret")}
    for p in agent.net.parameters():
        p.requires_grad_(True)
        p.grad = None
    value, mean, sigma = agent.net.outputs(t["state"])
    dist = torch.distributions.Normal(mean, sigma)
    log_pi = dist.log_prob(t["action"]).sum(-1)
    behaviour = torch.distributions.Normal(t["behaviour_mean"], t["behaviour_sigma"])
    rho = torch.exp(log_pi - behaviour.log_prob(t["action"]).sum(-1)).detach()
    near = ((rho > 1 / agent.c_max) & (rho < agent.c_max)).float()
    advantage = (t["q_ret"] - value).detach()
    kl = torch.distributions.kl_divergence(behaviour, dist).sum(-1)
    return (0.5 * (t["v_tbc"] - value) ** 2).mean() - agent.beta * (near * rho * advantage * log_pi).mean() \
        + (1 - agent.beta) * kl.mean()


@pytest.mark.parametrize("octaves, mean_bound, sigma_max", [(0, 0.0, 0.0), (2, 1.0, 0.0), (0, 1.0, 0.5)])
def test_hand_written_update_is_autograd_and_adam(octaves, mean_bound, sigma_max):
    agent = filled_learner(position_octaves=octaves, shortest_period=4.0, mean_bound=mean_bound, sigma_max=sigma_max)
    params = [p for p in agent.net.parameters()]
    before = [p.detach().clone() for p in params]
    adam = torch.optim.Adam([p.detach().clone().requires_grad_(True) for p in params], lr=agent.eta)
    for step in range(3):
        state = agent.rng.bit_generator.state
        idx = agent.rng.integers(0, agent.memory.size, agent.config.batch_size)
        agent.rng.bit_generator.state = state  # update() draws the same mini-batch
        loss = autograd_loss(agent, idx)
        loss.backward()
        for p, q in zip(params, adam.param_groups[0]["params"], strict=True):
            q.grad = p.grad.clone()
            p.requires_grad_(False)
        agent.update()
        # the gradient itself (Adam's first steps hide its scale), then the step Adam takes with it
        expected = np.concatenate([q.grad.numpy().ravel() for q in adam.param_groups[0]["params"]])
        np.testing.assert_allclose(agent.grad, expected, rtol=1e-3, atol=1e-6 * np.abs(expected).max())
        adam.step()
        assert agent.losses()["batch_near_fraction"] > 0.0
        for p, q in zip(params, adam.param_groups[0]["params"], strict=True):
            np.testing.assert_allclose(p.numpy(), q.detach().numpy(), rtol=2e-4, atol=2e-6, err_msg=f"step {step}")
            with torch.no_grad():
                q.copy_(p)  # keep both on one trajectory: float32 round-off must not accumulate
    assert any(not torch.equal(p, b) for p, b in zip(params, before, strict=True))


def test_config_validates_and_round_trips():
    cfg = VRacerConfig(num_walkers=8, replay_size=64, batch_size=16)
    assert VRacerConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="c_max"):
        VRacerConfig(c_max=1.0)
    with pytest.raises(ValueError, match="replay_size"):
        VRacerConfig(num_walkers=64, replay_size=100)
    with pytest.raises(ValueError, match="config"):
        VRacerConfig.from_dict({"no_such_field": 1})
    with pytest.raises(ConfigError, match=r"^learning_rate=0.0 is not allowed: expected a number in \(0, 1\]$"):
        VRacerConfig(learning_rate=0.0)
    with pytest.raises(ConfigError, match=r"^batch_size=0 is not allowed: expected an integer in \[1, inf\)$"):
        VRacerConfig(batch_size=0)


@pytest.mark.parametrize("path", sorted(SHIPPED_DIR.glob("*.pt")), ids=lambda p: p.name)
def test_shipped_policy_configs_validate(path):
    """Each shipped policy's stored config is a VRacerConfig within its settings' ranges, unchanged by loading."""
    stored = read_policy_file(path)["config"]
    config = VRacerConfig.from_dict(stored)
    assert config.to_dict() == {**config.to_dict(), **stored}
