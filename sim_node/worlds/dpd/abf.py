"""The ABF's shape: a helical tail of elliptical cross-section with an optional spherical head, as an SDF.

Body frame: the helix axis is e_x, the tail's centreline runs from x = -length/2 to +length/2 at radius
helix_diameter/2, right-handed by default (a right-handed helix turned about +e_x swims towards +e_x, so an
ABF whose moment is perpendicular to e_x swims along the rotation axis p of the field). The cross-section's
first diameter lies along the centreline's normal (towards the axis), the second along its binormal. The head,
if any, is a sphere on the axis at the tail's -x end. The SDF (negative inside the solid) is computed exactly
for the centreline distance (Newton on the helix parameter) and with Quilez's ellipsoid bound for the
cross-section, then sampled on a grid: that grid, trilinearly interpolated, IS the surface the DPD bounce-back
and the frozen particles use, and ``mesh()`` extracts its zero level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from abf_ros.errors import ConfigError, check_range
from abf_ros.geometry.grid import Grid, trilinear


class GriddedShape:
    """What a rigid body needs of its shape, from its ``sdf`` (negative inside) and ``half_extent`` (half-size of a
    box about the body origin that holds it with a margin), sampled once on a grid of ``sdf_spacing``."""

    sdf_spacing: float

    def sdf(self, p: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @property
    def half_extent(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def axial_radius(self) -> float:
        """The radius about the body's x axis that the rotation Reynolds number is quoted with."""
        raise NotImplementedError

    @cached_property
    def _grid_sdf(self) -> tuple[Grid, np.ndarray]:
        h = self.sdf_spacing
        he = self.half_extent
        shape = tuple(int(n) for n in np.ceil(2 * he / h).astype(int) + 1)
        grid = Grid(shape, h, tuple((-he).tolist()), (False, False, False))
        return grid, self.sdf(grid.points()).astype(np.float32)

    def sdf_grid(self) -> tuple[Grid, np.ndarray]:
        """The sampled SDF (body frame, non-periodic; positive on the grid's boundary)."""
        return self._grid_sdf

    def grid_sdf_at(self, p: np.ndarray) -> np.ndarray:
        grid, sdf = self._grid_sdf
        return trilinear(grid, sdf, p)

    @property
    def bounding_radius(self) -> float:
        """Radius of a ball about the shape's origin that holds the solid."""
        return float(np.linalg.norm(self.half_extent))

    @property
    def volume(self) -> float:
        grid, sdf = self._grid_sdf
        return float(np.count_nonzero(sdf < 0) * grid.spacing**3)

    def interior_points(self, number_density: float, rng: np.random.Generator) -> np.ndarray:
        """Uniformly random points inside the (gridded) solid at ``number_density``, shape (n, 3)."""
        he = self.half_extent
        n = rng.poisson(number_density * float(np.prod(2 * he)))
        pts = (rng.random((n, 3)) * 2 - 1) * he
        return pts[self.grid_sdf_at(pts) < 0]

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Triangle mesh (vertices (nv, 3), faces (nf, 3)) of the gridded surface, by marching cubes."""
        from skimage.measure import marching_cubes

        grid, sdf = self._grid_sdf
        verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(grid.spacing,) * 3)
        return verts + grid.lower, faces



@dataclass(frozen=True)
class SphereShape(GriddedShape):
    """A solid sphere about the body origin: the shape whose Stokes drag is known exactly (rotation 8 pi eta R^3),
    for checking where the DPD surface of a frozen-particle body lies (``hydrodynamic_radius`` in ``bench/dpd``)."""

    radius: float = 2.5
    sdf_spacing: float = 0.1

    def __post_init__(self) -> None:
        check_range("radius", self.radius, 0.0, 1e3, lo_open=True)
        check_range("sdf_spacing", self.sdf_spacing, 0.0, self.radius / 2, lo_open=True)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.asarray(p, dtype=float), axis=-1) - self.radius

    @property
    def half_extent(self) -> np.ndarray:
        return np.full(3, self.radius + 2 * self.sdf_spacing)

    @property
    def axial_radius(self) -> float:
        return self.radius


@dataclass(frozen=True)
class HelixShape(GriddedShape):
    """Defaults: the paper's Fig. 2 numbers taken as the centreline's (``fig2_abf`` gives each reading of them;
    FIG2_ABF is another), lengths in um = DPD units at 1 um/r_c."""

    helix_diameter: float = 5.294
    """Diameter of the centreline's helix."""
    length: float = 15.75
    """Axial length of the tail's centreline."""
    turns: float = 3.0
    """Number of turns over ``length``."""
    cross_section: tuple[float, float] = (1.192, 2.231)
    """Diameters of the elliptical cross-section: along the normal, along the binormal."""
    head_radius: float = 0.0
    """Radius of a spherical head at the -x end (0: none, as in Fig. 2; the network ABF of the paper: 2 um)."""
    right_handed: bool = True
    sdf_spacing: float = 0.1
    """Grid spacing of the sampled SDF."""

    def __post_init__(self) -> None:
        check_range("helix_diameter", self.helix_diameter, 0.0, 1e3, lo_open=True)
        check_range("length", self.length, 0.0, 1e3, lo_open=True)
        check_range("turns", self.turns, 0.0, 100.0, lo_open=True)
        if len(self.cross_section) != 2 or min(self.cross_section) <= 0:
            raise ConfigError("cross_section", self.cross_section, "two diameters > 0")
        check_range("head_radius", self.head_radius, 0.0, 1e3)
        check_range("sdf_spacing", self.sdf_spacing, 0.0, min(self.cross_section) / 2, lo_open=True)

    @property
    def pitch(self) -> float:
        return self.length / self.turns

    @property
    def rise_per_radian(self) -> float:
        """c: the centreline is (c theta, R cos theta, R sin theta); negative for a left-handed helix."""
        return self.pitch / (2 * math.pi) * (1.0 if self.right_handed else -1.0)

    def centreline_frame(self, th: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centre, unit tangent, normal (towards the axis) and binormal of the centreline at parameters ``th`` (n,),
        each (n, 3): the frame the cross-section's diameters are given in."""
        R, c = 0.5 * self.helix_diameter, self.rise_per_radian
        centre = np.stack([c * th, R * np.cos(th), R * np.sin(th)], axis=-1)
        tangent = np.stack([np.full_like(th, c), -R * np.sin(th), R * np.cos(th)], axis=-1)
        tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
        normal = np.stack([np.zeros_like(th), -np.cos(th), -np.sin(th)], axis=-1)
        return centre, tangent, normal, np.cross(tangent, normal)

    def scaled(self, factor: float) -> HelixShape:
        """The same body in lengths ``factor`` times larger: in DPD units, the shape at a finer r_c (factor = old
        r_c / new r_c) with the SDF as finely sampled as before."""
        check_range("factor", factor, 0.0, 100.0, lo_open=True)
        return replace(self, helix_diameter=self.helix_diameter * factor, length=self.length * factor,
                       cross_section=(self.cross_section[0] * factor, self.cross_section[1] * factor),
                       head_radius=self.head_radius * factor)

    @property
    def envelope(self) -> tuple[float, float]:
        """Outer diameter and axial length of the tail: what an image of the body measures. The normal is radial,
        so the outer radius is R plus the normal semi-axis; each end reaches past the centreline's end by the
        support along e_x of the cross-section's end ellipsoid (binormal semi-axis along b, cap semi-axis along t)."""
        R, c = 0.5 * self.helix_diameter, abs(self.rise_per_radian)
        s = math.hypot(R, c)
        overhang = math.hypot(0.5 * self.cross_section[1] * R / s, 0.5 * min(self.cross_section) * c / s)
        return self.helix_diameter + self.cross_section[0], self.length + 2 * overhang

    @classmethod
    def from_envelope(cls, diameter: float, length: float, **fields) -> HelixShape:
        """The tail whose ``envelope`` is (``diameter``, ``length``), the other fields as given: a body known from
        its measured outer dimensions. The centreline's length solves length = L + 2 overhang(L) by fixed point
        (the overhang changes by less than its cross-section per unit of L, so it contracts)."""
        cross_section = fields.get("cross_section", cls.cross_section)
        helix_diameter = diameter - cross_section[0]
        if helix_diameter <= 0:
            raise ConfigError("diameter", diameter, f"> the cross-section's normal diameter {cross_section[0]}")
        shape = cls(helix_diameter=helix_diameter, length=length, **fields)
        for _ in range(100):
            centreline = length - (shape.envelope[1] - shape.length)
            if centreline <= 0:
                raise ConfigError("length", length, "longer than the tail's two end overhangs")
            if abs(centreline - shape.length) < 1e-12 * length:
                break
            shape = replace(shape, length=centreline)
        return shape

    @property
    def axial_radius(self) -> float:
        """The centreline's radius."""
        return 0.5 * self.helix_diameter

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (approximate off the surface, exact zero level), points (..., 3) -> (...)."""
        p = np.asarray(p, dtype=float)
        lead = p.shape[:-1]
        p = p.reshape(-1, 3)
        R = 0.5 * self.helix_diameter
        c = self.rise_per_radian
        th_a, th_b = sorted((-0.5 * self.length / c, 0.5 * self.length / c))
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        r = np.hypot(y, z)
        phi = np.arctan2(z, y)
        k = np.round((x / c - phi) / (2 * math.pi))
        best_d2 = np.full(len(p), np.inf)
        best_th = np.zeros(len(p))
        cands = [phi + 2 * math.pi * (k + j) for j in (-1, 0, 1)]
        for th in cands:
            for _ in range(8):
                g = -c * (x - c * th) + r * R * np.sin(th - phi)
                gp = c * c + r * R * np.cos(th - phi)
                th = th - np.where(gp > 1e-9, g / np.maximum(gp, 1e-9), 0.1 * np.sign(g))
            th = np.clip(th, th_a, th_b)
            d2 = (x - c * th) ** 2 + r**2 + R**2 - 2 * r * R * np.cos(th - phi)
            better = d2 < best_d2
            best_d2 = np.where(better, d2, best_d2)
            best_th = np.where(better, th, best_th)
        for th_end in (th_a, th_b):
            d2 = (x - c * th_end) ** 2 + r**2 + R**2 - 2 * r * R * np.cos(th_end - phi)
            better = d2 < best_d2
            best_d2 = np.where(better, d2, best_d2)
            best_th = np.where(better, th_end, best_th)
        centre, tangent, normal, binormal = self.centreline_frame(best_th)
        o = p - centre
        semi = np.array([0.5 * self.cross_section[0], 0.5 * self.cross_section[1], 0.5 * min(self.cross_section)])
        q = np.stack([np.sum(o * normal, 1), np.sum(o * binormal, 1), np.sum(o * tangent, 1)], axis=1)
        k0 = np.linalg.norm(q / semi, axis=1)
        k1 = np.linalg.norm(q / semi**2, axis=1)
        d = np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -semi.min())
        if self.head_radius > 0:
            head = np.array([-0.5 * self.length, 0.0, 0.0])
            d = np.minimum(d, np.linalg.norm(p - head, axis=1) - self.head_radius)
        return d.reshape(lead)

    @property
    def half_extent(self) -> np.ndarray:
        """Half-size of a box holding the solid, plus a margin of two grid cells."""
        w = max(self.cross_section)
        hx = 0.5 * self.length + 0.5 * w + (self.head_radius * 2 if self.head_radius > 0 else 0.0)
        hr = 0.5 * self.helix_diameter + 0.5 * w
        hr = max(hr, self.head_radius)
        return np.array([hx, hr, hr]) + 2 * self.sdf_spacing


def fig2_abf(cross_section: tuple[float, float] = (2.231, 1.192), dimensions: str = "envelope") -> HelixShape:
    """The Fig. 2 ABF (Mhanna et al. 2014) under one reading of the paper, which gives its diameter (5.294 um),
    length (15.75 um, 3 turns) and cross-section (1.192 x 2.231 um) without saying whether the first two are the
    centreline's (``"centreline"``) or the body's outer envelope (``"envelope"``, what images of the experiments'
    ABFs measure), nor which diameter of the cross-section is radial (the first: along the centreline's normal).
    The default is FIG2_ABF's reading: the one of the four whose continuum speed (1.12 of the experiments' slope)
    and DPD speed (0.99 at 4 Hz) match the experiments and whose drag is nearest to what the paper's moment implies
    (1.7 times it; the others 2.1-4.2: ``bench/dpd_validation.py stokes``)."""
    if dimensions == "centreline":
        return HelixShape(cross_section=tuple(cross_section))
    if dimensions == "envelope":
        paper = HelixShape()
        return HelixShape.from_envelope(paper.helix_diameter, paper.length, turns=paper.turns,
                                        cross_section=tuple(cross_section))
    raise ConfigError("dimensions", dimensions, "'centreline' or 'envelope'")


#: The ABF of Fig. 2: 5.294 um across and 15.75 um long outside, 3 turns, the cross-section's 2.231 um radial.
FIG2_ABF = fig2_abf()
#: The paper's network ABF: radius 2 um and length 18.37 um with a spherical head (tail sized to fit).
NETWORK_ABF = HelixShape(helix_diameter=2.8, length=14.37, turns=3.0, cross_section=(0.8, 1.2), head_radius=2.0)
