"""A small built-in world with an analytic flow: one tube that splits into two, Poiseuille flow in each.

It exists so the loop runs in seconds without solving Stokes, and tests have a world whose answer is known.
It goes through exactly the interfaces a real network uses (an SDF and a velocity on a grid).
"""

from __future__ import annotations

import numpy as np

from abf_ros.geometry.grid import Grid
from abf_ros.geometry.world import CapillaryFlow


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points p (..., 3) to segment ab, and the segment parameter in [0, 1]."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1), t


def bifurcation(spacing: float = 1.0) -> CapillaryFlow:
    """A Y-shaped vessel in a 130 x 80 x 24 box: inlet radius 6 along x, branches of radius 5.

    Unit mean inlet velocity; each branch carries half the flow. The default target sits near the end of the
    upper branch, so a passive tracer reaches it at most half the time and a steered swimmer always.
    """
    lo = np.array([0.0, 0.0, 0.0])
    shape = tuple(int(round(L / spacing)) + 1 for L in (130.0, 80.0, 24.0))
    grid = Grid(shape, spacing, tuple(lo), (False, False, False))
    x = grid.points()
    zc = 12.0
    split = np.array([55.0, 40.0, zc])
    segments = [  # (start, end, radius, flow rate)
        (np.array([2.0, 40.0, zc]), split, 6.0, 1.0 * np.pi * 6.0**2),
        (split, np.array([125.0, 70.0, zc]), 5.0, 0.5 * np.pi * 6.0**2),
        (split, np.array([125.0, 10.0, zc]), 5.0, 0.5 * np.pi * 6.0**2),
    ]
    sdf = np.full(grid.shape, np.inf)
    velocity = np.zeros((*grid.shape, 3))
    best = np.full(grid.shape, np.inf)  # relative depth of the segment that owns each point
    for a, b, r, q in segments:
        d, _ = _segment_distance(x, a, b)
        sdf = np.minimum(sdf, d - r)
        depth = d / r
        own = depth < best
        best = np.where(own, depth, best)
        axis = (b - a) / np.linalg.norm(b - a)
        umax = 2.0 * q / (np.pi * r**2)  # Poiseuille: max = 2 * mean
        speed = np.clip(umax * (1.0 - depth**2), 0.0, None)
        velocity = np.where(own[..., None], speed[..., None] * axis, velocity)
    velocity[sdf >= 0] = 0.0
    return CapillaryFlow(
        grid=grid, sdf=sdf, velocity=velocity, inlet=np.array([8.0, 40.0, zc]),
        target=np.array([112.0, 63.0, zc]), outlet=None,
        meta={"name": "toy-bifurcation", "units": "simulation (length: 1 um by default; velocity: U_in)",
              "provenance": {"generator": "abf_ros.geometry.toy.bifurcation", "spacing": spacing},
              "flow": "analytic Poiseuille per segment"},
    )
