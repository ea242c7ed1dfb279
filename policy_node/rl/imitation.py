"""Behaviour cloning: the network's mean mu(s) learns a given controller's directions before V-RACER starts.

Why: started from the time-first policy, V-RACER stays at 85-87 % from the inlet at 20 D_sim, where the
success-optimal controller (dynamic programming of the same SDE) reaches 93 %; the same network, shown that
controller's directions at the positions its swimmers visit, represents its policy well enough to match it
(policy_node/data/README.md), and V-RACER goes on from there.
"""

from __future__ import annotations

import numpy as np
import torch

from policy_node.rl.network import PolicyValueNet


def clone_directions(net: PolicyValueNet, x: np.ndarray, directions: np.ndarray, updates: int,
                     batch_size: int = 1024, learning_rate: float = 3e-4, mean_norm: float = 0.8,
                     seed: int = 0) -> float:
    """Fit mu(x) to the unit ``directions`` (N, 3) at positions ``x`` (N, 3) by ``updates`` Adam steps on
    1 - cos(mu, p) + 0.1 (|mu| - mean_norm)^2; returns the mean cosine over all N afterwards.

    The environment normalises mu, so only its direction matters to the deterministic policy; the norm term keeps
    |mu| well above the exploration noise sigma, so that V-RACER's sampled actions keep that direction."""
    xs = torch.as_tensor(x, dtype=torch.float32)
    target = torch.as_tensor(directions / np.linalg.norm(directions, axis=1, keepdims=True), dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    params = list(net.parameters())
    trainable = [p.requires_grad for p in params]  # off under V-RACER, whose update is written out by hand
    for p in params:
        p.requires_grad_(True)
    optimiser = torch.optim.Adam(params, lr=learning_rate)
    for _ in range(updates):
        k = torch.randint(0, len(xs), (batch_size,), generator=generator)
        mu = net(xs[k])[1]
        norm = mu.norm(dim=1)
        loss = (1.0 - (mu * target[k]).sum(1) / (norm + 1e-6)).mean() + 0.1 * ((norm - mean_norm) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    for p, flag in zip(params, trainable, strict=True):
        p.requires_grad_(flag)
    with torch.no_grad():
        mu = net(xs)[1]
        return float(((mu * target).sum(1) / mu.norm(dim=1)).mean())
