"""Policies that need no training: the references a learned policy must beat.

``PassivePolicy`` does not swim (the paper's passive tracers, U p = 0); ``GreedyPolicy`` swims straight at the
target, ignoring walls and flow; ``GeodesicPolicy`` follows the shortest path through the vessel lumen, ignoring
the flow: the "simple baseline" that knows the geometry but not the hydrodynamics.
"""

from __future__ import annotations

import numpy as np

from abf_ros.errors import ConfigError
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.periodic import minimum_image
from policy_node.policies.optimal import solve_travel_time


def _positions(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ConfigError("x", x.shape, "positions of shape (N, 3)")
    return x


def _target(flow: CapillaryFlow, target: np.ndarray | None) -> np.ndarray:
    t = flow.target if target is None else np.asarray(target, dtype=float).reshape(3)
    if not np.all(np.isfinite(t)) or flow.sdf_at(t) >= 0:
        raise ConfigError("target", t.tolist(), "a finite position inside the vessels (sdf < 0)")
    return t


class PassivePolicy:
    """Never swims: p = 0, so the walker is a passive tracer of the flow (and the noise)."""

    name = "passive"

    def __init__(self, flow: CapillaryFlow) -> None:
        self.flow = flow

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.zeros_like(_positions(x))


class GreedyPolicy:
    """Swims straight at the target (by its nearest periodic image), as if there were neither walls nor flow."""

    name = "greedy"

    def __init__(self, flow: CapillaryFlow, target: np.ndarray | None = None) -> None:
        self.flow = flow
        self.target = _target(flow, target)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        g = self.flow.grid
        d = minimum_image(self.target - _positions(x), g.lengths, g.periodic)
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.where(n > 0, d / np.where(n > 0, n, 1.0), 0.0)


class GeodesicPolicy:
    """Swims down the gradient of the geodesic distance to the target through the lumen, ignoring the flow."""

    name = "geodesic"

    def __init__(self, flow: CapillaryFlow, target: np.ndarray | None = None, target_radius: float = 5.0,
                 progress: bool = False) -> None:
        self.flow = flow
        self.target = _target(flow, target)
        self.field = solve_travel_time(flow, 1.0, self.target, target_radius, with_flow=False, progress=progress)

    def distance(self, x: np.ndarray) -> np.ndarray:
        """Geodesic distance through the lumen from positions (..., 3) to the target ball (inf if cut off)."""
        return self.field.at(x)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.field.direction(_positions(x))
