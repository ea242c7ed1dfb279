"""Vessel networks as unions of capsules (round-ended tubes), and their signed distance on a periodic grid.

Every geometry source ends here: the procedural generator, the vessel-mask import and the inlet/outlet join
are all lists of capsules (segment a-b, radius r). The SDF of the union is the minimum of the members' SDFs.
That is the distance to the union's surface everywhere outside, and its zero set is exactly the union's surface,
so junctions get neither wrong signs nor buried internal walls (the overlap of two tubes is just deeper fluid).
Inside, the minimum can underestimate the depth slightly where two tubes overlap; nothing we do depends on the
interior depth beyond its sign.

Capsules are evaluated only in a band around themselves (cheap: tubes are thin), with every periodic image that
reaches the domain. Beyond the band, the distance is completed by a Euclidean distance transform of the band,
taken with periodic padding so it stays continuous across the domain's seams.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from threadpoolctl import threadpool_limits

from abf_ros.errors import ConfigError, GeometryError
from abf_ros.geometry.grid import Grid


@dataclass(frozen=True)
class Tubes:
    """A set of capsules: segment ``a[k]`` - ``b[k]`` swept by a ball of radius ``radius[k]``."""

    a: np.ndarray
    """Segment starts, shape (M, 3), simulation length units."""
    b: np.ndarray
    """Segment ends, shape (M, 3)."""
    radius: np.ndarray
    """Radii, shape (M,)."""

    def __post_init__(self) -> None:
        a = np.asarray(self.a, dtype=float).reshape(-1, 3)
        b = np.asarray(self.b, dtype=float).reshape(-1, 3)
        r = np.asarray(self.radius, dtype=float).reshape(-1)
        if not (len(a) == len(b) == len(r)):
            raise GeometryError(f"tubes: {len(a)} starts, {len(b)} ends and {len(r)} radii; they must match")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(r))):
            raise GeometryError("tubes: every end point and radius must be finite")
        if np.any(r <= 0):
            raise GeometryError(f"tubes: radius {r[r <= 0][0]:g} is not positive")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "radius", r)

    def __len__(self) -> int:
        return len(self.radius)

    @classmethod
    def concatenate(cls, parts: list[Tubes]) -> Tubes:
        """The union of several tube sets."""
        return cls(np.vstack([t.a for t in parts]), np.vstack([t.b for t in parts]),
                   np.concatenate([t.radius for t in parts]))

    @classmethod
    def polyline(cls, points: np.ndarray, radius: float | np.ndarray) -> Tubes:
        """A chain of capsules through ``points`` (K, 3); ``radius`` per point (K,) or one value."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        r = np.broadcast_to(np.asarray(radius, dtype=float), (len(p),))
        if len(p) < 2:
            raise GeometryError("a polyline tube needs at least two points")
        return cls(p[:-1], p[1:], np.maximum(r[:-1], r[1:]))

    def signed_distance(self, x: np.ndarray) -> np.ndarray:
        """Exact SDF of the union at points (..., 3), without periodic images (for tests and small queries)."""
        x = np.asarray(x, dtype=float)
        out = np.full(x.shape[:-1], np.inf)
        for a, b, r in zip(self.a, self.b, self.radius, strict=True):
            out = np.minimum(out, _capsule_sdf(x, a, b, r))
        return out


def _capsule_sdf(x: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    ab = b - a
    L2 = float(ab @ ab)
    t = np.clip(((x - a) @ ab) / L2, 0.0, 1.0) if L2 > 0 else np.zeros(x.shape[:-1])
    return np.linalg.norm(x - a - t[..., None] * ab, axis=-1) - r


def periodic_grid(domain: tuple[float, float, float], spacing: float,
                  lower: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Grid:
    """The cell-centred, fully periodic grid of the box [lower, lower + domain]: samples at lower + (i + 1/2) h.

    Cell centres are where the Stokes solver puts its pressure, so the SDF, velocity and pressure of a world
    share one set of samples; the domain length along each axis is exactly ``domain`` (it must be a whole
    number of cells).
    """
    h = float(spacing)
    if not (h > 0 and np.isfinite(h)):
        raise ConfigError("spacing", spacing, "a finite number > 0")
    shape = []
    for axis, L in zip("xyz", domain, strict=True):
        n = float(L) / h
        if not (np.isfinite(n) and n >= 2 and abs(n - round(n)) < 1e-6):
            raise ConfigError(f"domain.{axis}", L, f"a positive multiple of spacing={h:g} (at least 2 cells)")
        shape.append(int(round(n)))
    return Grid(tuple(shape), h, tuple(float(lo) + h / 2 for lo in lower), (True, True, True))


def check_grid_memory(grid: Grid, bytes_per_cell: float, what: str, limit_bytes: float | None = None) -> None:
    """Refuse, before allocating, a grid whose arrays would not fit in memory (ConfigError names the shape)."""
    need = float(np.prod(grid.shape)) * bytes_per_cell
    limit = available_memory() if limit_bytes is None else float(limit_bytes)
    if need > limit:
        raise ConfigError("grid.shape", grid.shape,
                          f"a grid whose {what} fits in memory: it needs about {need / 2**30:.1f} GiB, "
                          f"{limit / 2**30:.1f} GiB are available (coarsen the spacing or shrink the domain)")


def available_memory() -> float:
    """Bytes of memory available to us (MemAvailable, or total physical memory where /proc is absent)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    import os

    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


#: Bytes per grid cell while building an SDF (float64 sdf, the band mask and the padded distance transform).
SDF_BYTES_PER_CELL = 40.0


def sdf_on_grid(tubes: Tubes, grid: Grid, band: float | None = None, progress: bool = False) -> np.ndarray:
    """SDF of the union of ``tubes`` and all their periodic images, sampled on ``grid`` (negative inside).

    ``band`` (default max(6, 3 h)) is how far from each tube the distance is exact; beyond it the distance
    transform of the band completes it (to within about one cell).
    """
    check_grid_memory(grid, SDF_BYTES_PER_CELL, "signed distance")
    with threadpool_limits(limits=1, user_api="blas"):  # thousands of tiny mat-vecs: threads only cost
        return _sdf_on_grid(tubes, grid, band, progress)


def _sdf_on_grid(tubes: Tubes, grid: Grid, band: float | None, progress: bool) -> np.ndarray:
    h = grid.spacing
    band = max(6.0, 3.0 * h) if band is None else float(band)
    n = np.asarray(grid.shape)
    lower = grid.lower
    L = grid.lengths
    sdf = np.full(grid.shape, np.inf)
    shifts = [np.array(s, dtype=float) * L for s in itertools.product(
        *[(-1, 0, 1) if grid.periodic[i] else (0,) for i in range(3)])]
    it = zip(tubes.a, tubes.b, tubes.radius, strict=True)
    if progress:
        from abf_ros.progress import progress as progress_bar

        it = progress_bar(it, total=len(tubes), desc="network: tubes -> SDF", unit="tube")
    for a, b, r in it:
        reach = r + band
        box_lo = np.minimum(a, b) - reach
        box_hi = np.maximum(a, b) + reach
        for s in shifts:
            i0 = np.maximum(np.floor((box_lo + s - lower) / h).astype(int), 0)
            i1 = np.minimum(np.ceil((box_hi + s - lower) / h).astype(int) + 1, n)
            if np.any(i1 <= i0):
                continue
            axes = [lower[d] + h * np.arange(i0[d], i1[d]) - s[d] for d in range(3)]
            x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
            view = sdf[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
            np.minimum(view, _capsule_sdf(x, a, b, r), out=view)
    if not np.any(sdf < 0):
        raise GeometryError("the tubes leave no fluid on the grid: every sample is outside (radius below the "
                            f"spacing {h:g}, or the tubes lie outside the domain {grid.lower} - {grid.upper})")
    return complete_far_field(sdf, grid, band)


def complete_far_field(sdf: np.ndarray, grid: Grid, band: float) -> np.ndarray:
    """Replace the values beyond ``band`` (upper bounds only) by sdf(q) + |p - q|, q the nearest sample within
    the band (a distance transform over periodically padded samples): within a cell of the true distance."""
    far = sdf > band
    if not np.any(far):
        return sdf
    # Periodic padding: far enough to see the band across a seam for distances up to 4 band (in-plane) and
    # one band (across the thin z of a slab), without tripling the work on a 576 x 528 x 24 grid.
    reach = [4 * band, 4 * band, band]
    pad = [(min(n // 2, int(np.ceil(r / grid.spacing))),) * 2 if p else (0, 0)
           for n, p, r in zip(grid.shape, grid.periodic, reach, strict=True)]
    dist, nearest = ndimage.distance_transform_edt(np.pad(far, pad, mode="wrap"), sampling=grid.spacing,
                                                   return_indices=True)
    inner = tuple(slice(p[0], p[0] + n) for p, n in zip(pad, grid.shape, strict=True))
    q = [np.mod(nearest[a][inner][far] - pad[a][0], grid.shape[a]) for a in range(3)]
    sdf[far] = np.minimum(sdf[far], sdf[tuple(q)] + dist[inner][far])
    return sdf
