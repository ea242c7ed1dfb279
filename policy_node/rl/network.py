"""The one network of V-RACER: from a swimmer's position to its state value V(s) and a Gaussian policy.

The observation is the position, normalised to the domain: s = (x - centre) / half_length per axis, so every
component lies in [-1, 1] whatever the network's size in micrometres (tanh units saturate otherwise). Optionally
(``position_octaves`` > 0, not in the paper) periodic features sin(2 pi x / P), cos(2 pi x / P) follow, for the
periods P = L / 2^j of each axis's domain length L down to ``shortest_period``: a tanh network fed only s learns
functions that vary on the scale of the whole domain first (spectral bias), while a retina's vessels are 6 um
wide in a 576 um domain, so telling neighbouring branches apart takes it millions of updates. The periods divide
the domain, so the features respect its periodic images. Normalisation and periods live in the network as
buffers, so a saved policy carries them and callers pass raw positions.

Outputs, for a batch of positions (B, 3):
  V(s)      (B,)   state value, in learning units (rewards divided by the config's reward_scale);
  mu(s)     (B, 3) mean of the Gaussian policy: the un-normalised swimming direction p_hat; with a mean bound b > 0
                   (not in the paper) mu = b tanh(.), so that mu and sigma cannot grow together without limit: the
                   environment normalises p_hat, so scaling both changes nothing and Adam lets them drift along
                   that flat direction, which slows every later change of direction;
  sigma(s)  (B, 3) standard deviation per action component, softplus(.) so it stays positive (or, with a sigma
                   cap c > 0, not in the paper, floor + (c - floor) sigmoid(.): in this world V-RACER widens the
                   policy while its mean is stuck, until the runs degrade), starting at the
                   configured initial exploration noise.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:
    from policy_node.rl.config import VRacerConfig

ACTION_DIM = 3
SIGMA_FLOOR = 1e-4
"""A lower bound on sigma, so log pi stays finite when the policy grows confident."""


def fourier_periods(lengths: np.ndarray, octaves: int, shortest_period: float) -> np.ndarray:
    """The feature periods as a (M, 3) matrix of wave vectors 1 / P along one axis each (see the module doc)."""
    rows = []
    for axis, length in enumerate(np.asarray(lengths, dtype=float).reshape(3)):
        for j in range(int(octaves)):
            period = length / 2**j
            if period < shortest_period:
                break
            k = np.zeros(3)
            k[axis] = 1.0 / period
            rows.append(k)
    return np.asarray(rows, dtype=np.float32).reshape(-1, 3)


class PolicyValueNet(nn.Module):
    """Shared tanh trunk with a linear head for [V, mu (3), sigma pre-activation (3)]."""

    def __init__(self, centre: np.ndarray, half_length: np.ndarray, hidden: tuple[int, ...] = (64, 64),
                 initial_sigma: float = 0.1, position_octaves: int = 0, shortest_period: float = 16.0,
                 mean_bound: float = 0.0, sigma_max: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("centre", torch.as_tensor(np.asarray(centre, dtype=np.float32)).reshape(3))
        self.register_buffer("half_length", torch.as_tensor(np.asarray(half_length, dtype=np.float32)).reshape(3))
        waves = fourier_periods(2.0 * np.asarray(half_length), position_octaves, shortest_period)
        # Derived from the config, so not saved in the state dict (policy files from before the features still load).
        self.register_buffer("wave_vectors", torch.as_tensor(2.0 * np.pi * waves), persistent=False)
        layers: list[nn.Module] = []
        width = width_in = 3 + 2 * waves.shape[0]
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, 1 + 2 * ACTION_DIM)
        # Start from V = 0 and sigma = initial_sigma everywhere: small head weights, and a sigma bias b with
        # softplus(b) + floor = initial_sigma.
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()
            s = initial_sigma - SIGMA_FLOOR
            if sigma_max > 0.0:
                f = s / (sigma_max - SIGMA_FLOOR)
                self.head.bias[1 + ACTION_DIM:] = math.log(f / (1.0 - f))  # inverse of the scaled sigmoid
            else:
                self.head.bias[1 + ACTION_DIM:] = s + math.log(-math.expm1(-s))  # inverse softplus
        self.hidden = tuple(hidden)
        self.state_dim = width_in
        self.mean_bound = float(mean_bound)
        self.sigma_max = float(sigma_max)

    @classmethod
    def of(cls, config: VRacerConfig, centre: np.ndarray, half_length: np.ndarray) -> PolicyValueNet:
        """The network a VRacerConfig describes (trainer and policy files build it the same way)."""
        return cls(centre, half_length, config.hidden, config.initial_sigma, config.position_octaves,
                   config.shortest_period, config.mean_bound, config.sigma_max)

    def observe(self, x: torch.Tensor) -> torch.Tensor:
        """Raw positions (B, 3) -> network inputs (B, 3 + 2 M): s, then sin and cos of the M periodic features."""
        s = (x - self.centre) / self.half_length
        if not self.wave_vectors.shape[0]:
            return s
        phase = x @ self.wave_vectors.T
        return torch.cat([s, torch.sin(phase), torch.cos(phase)], dim=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Raw positions (B, 3) -> V (B,), mu (B, 3), sigma (B, 3)."""
        return self.outputs(self.observe(x))

    def outputs(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Network inputs (B, state_dim) -> V (B,), mu (B, 3), sigma (B, 3)."""
        out = self.head(self.trunk(s))
        value = out[:, 0]
        mu = out[:, 1:1 + ACTION_DIM]
        if self.mean_bound > 0.0:
            mu = self.mean_bound * torch.tanh(mu)
        pre = out[:, 1 + ACTION_DIM:]
        if self.sigma_max > 0.0:
            sigma = SIGMA_FLOOR + (self.sigma_max - SIGMA_FLOOR) * torch.sigmoid(pre)
        else:
            sigma = nn.functional.softplus(pre) + SIGMA_FLOOR
        return value, mu, sigma
