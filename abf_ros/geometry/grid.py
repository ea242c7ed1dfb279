"""A uniform grid and trilinear sampling, shared by the SDE world, the Stokes solver and the DPD walls.

Samples sit at ``origin + i * spacing`` for ``i = 0 .. n-1`` along each axis. Along a periodic axis the domain
length is ``n * spacing`` and sampling wraps; along a bounded axis points are clamped to the outer samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abf_ros.errors import ConfigError


@dataclass(frozen=True)
class Grid:
    shape: tuple[int, int, int]
    """Number of samples along x, y, z."""
    spacing: float
    """Distance between neighbouring samples, simulation length units."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Position of sample (0, 0, 0)."""
    periodic: tuple[bool, bool, bool] = (False, False, False)
    """Whether each axis wraps around."""

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or any(int(n) < 2 for n in self.shape):
            raise ConfigError("grid.shape", self.shape, "three integers >= 2")
        if not (self.spacing > 0 and np.isfinite(self.spacing)):
            raise ConfigError("grid.spacing", self.spacing, "a finite number > 0")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))
        object.__setattr__(self, "periodic", tuple(bool(p) for p in self.periodic))

    @property
    def lengths(self) -> np.ndarray:
        """Domain length per axis: n*h on periodic axes, (n-1)*h on bounded ones."""
        n = np.asarray(self.shape, dtype=float)
        per = np.asarray(self.periodic)
        return np.where(per, n, n - 1.0) * self.spacing

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=float)

    @property
    def upper(self) -> np.ndarray:
        return self.lower + self.lengths

    def axis(self, i: int) -> np.ndarray:
        """Sample coordinates along axis i."""
        return self.origin[i] + self.spacing * np.arange(self.shape[i])

    def points(self) -> np.ndarray:
        """All sample positions, shape (nx, ny, nz, 3)."""
        return np.stack(np.meshgrid(self.axis(0), self.axis(1), self.axis(2), indexing="ij"), axis=-1)

    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Map positions into the primary periodic image (bounded axes unchanged)."""
        x = np.array(x, dtype=float, copy=True)
        for i in range(3):
            if self.periodic[i]:
                x[..., i] = self.lower[i] + np.mod(x[..., i] - self.lower[i], self.lengths[i])
        return x

    def to_dict(self) -> dict:
        return {"shape": list(self.shape), "spacing": self.spacing, "origin": list(self.origin),
                "periodic": list(self.periodic)}

    @classmethod
    def from_dict(cls, d: dict) -> Grid:
        return cls(tuple(d["shape"]), float(d["spacing"]), tuple(d["origin"]), tuple(d["periodic"]))


def trilinear(grid: Grid, values: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Sample ``values`` (shape grid.shape + trailing) at points ``x`` (shape (..., 3))."""
    x = np.asarray(x, dtype=float)
    lead = x.shape[:-1]
    x = x.reshape(-1, 3)
    s = (x - grid.lower) / grid.spacing
    idx0 = np.empty((x.shape[0], 3), dtype=np.int64)
    idx1 = np.empty_like(idx0)
    frac = np.empty_like(s)
    for a in range(3):
        n = grid.shape[a]
        if grid.periodic[a]:
            f = np.floor(s[:, a])
            frac[:, a] = s[:, a] - f
            i0 = np.mod(f.astype(np.int64), n)
            idx0[:, a], idx1[:, a] = i0, np.mod(i0 + 1, n)
        else:
            sa = np.clip(s[:, a], 0.0, n - 1.0)
            i0 = np.minimum(np.floor(sa).astype(np.int64), n - 2)
            frac[:, a] = sa - i0
            idx0[:, a], idx1[:, a] = i0, i0 + 1
    out = 0.0
    for cx in (0, 1):
        wx = frac[:, 0] if cx else 1.0 - frac[:, 0]
        ix = idx1[:, 0] if cx else idx0[:, 0]
        for cy in (0, 1):
            wy = frac[:, 1] if cy else 1.0 - frac[:, 1]
            iy = idx1[:, 1] if cy else idx0[:, 1]
            for cz in (0, 1):
                wz = frac[:, 2] if cz else 1.0 - frac[:, 2]
                iz = idx1[:, 2] if cz else idx0[:, 2]
                w = wx * wy * wz
                v = values[ix, iy, iz]
                out = out + (w.reshape(-1, *([1] * (v.ndim - 1))) * v)
    return np.asarray(out).reshape(lead + values.shape[3:])
