"""What a rigid body does in an ideal no-slip Stokes fluid: the continuum reference the DPD swimmer is held to.

The resistance matrix comes from regularized Stokeslets (Cortez, Fauci & Medovikov, Phys. Fluids 17, 031504,
2005) on points covering the body's surface: the points' velocities are those of the rigid motion, a dense solve
gives the point forces, and their sums give force and torque. With the blob width ``EPS_PER_SPACING`` times the
point spacing, a unit sphere's translational and rotational drags come within 3% of 6 pi eta R and 8 pi eta R^3
at 140 points (the unit test); a helix needs finer points across its filament and converges from below, linearly
in the spacing, so ``swimmer_reference`` extrapolates from several. Lengths are in the shape's units (um for the
ABFs) and the viscosity is 1: a torque per rotation rate in um^3 times eta in Pa s is 1e-18 N m s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from abf_ros.errors import ConfigError, check_range
from sim_node.worlds.dpd.abf import GriddedShape, HelixShape, SphereShape

EPS_PER_SPACING = 0.33
"""Blob width over point spacing: where a coarse sphere's drags come out right (0.2 underestimates by 8-13%,
0.4 overestimates by 1-4% at 140 points)."""
MAX_POINTS = 10000
"""The dense symmetric solve holds (3n)^2 doubles in place: 7.2 GB at this many points."""


def _fibonacci_sphere(radius: float, spacing: float, centre: np.ndarray) -> np.ndarray:
    n = max(12, int(4 * math.pi * radius**2 / spacing**2))
    i = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * i / n)
    azimuth = math.pi * (1 + 5**0.5) * i
    return centre + radius * np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar),
                                       np.cos(polar)], axis=1)


def _helix_points(shape: HelixShape, spacing: float) -> np.ndarray:
    """The tail's surface as HelixShape defines it: the cross-section's ellipse in the centreline's normal-binormal
    plane, closed at both ends by half-ellipsoids whose third semi-axis is the smaller cross-section radius."""
    R, c = 0.5 * shape.helix_diameter, shape.rise_per_radian
    th_end = 0.5 * shape.length / abs(c)
    an, ab = 0.5 * shape.cross_section[0], 0.5 * shape.cross_section[1]
    perimeter = math.pi * (3 * (an + ab) - math.sqrt((3 * an + ab) * (an + 3 * ab)))
    n_around = max(8, int(round(perimeter / spacing)))
    n_along = int(2 * th_end * math.hypot(R, c) / spacing) + 1
    frame = shape.centreline_frame
    around = np.arange(n_around) * 2 * math.pi / n_around
    centre, _, normal, binormal = frame(np.linspace(-th_end, th_end, n_along))
    pts = [(centre[:, None] + an * np.cos(around)[None, :, None] * normal[:, None]
            + ab * np.sin(around)[None, :, None] * binormal[:, None]).reshape(-1, 3)]
    cap = min(an, ab)
    rings = max(1, int(round(0.5 * math.pi * cap / spacing)))
    for th0 in (-th_end, th_end):
        centre0, tangent0, normal0, binormal0 = (v[0] for v in frame(np.array([th0])))
        outward = math.copysign(1.0, th0) * tangent0
        for k in range(1, rings + 1):
            lat = 0.5 * math.pi * k / (rings + 1)
            m = max(3, int(round(n_around * math.cos(lat))))
            phi = np.arange(m) * 2 * math.pi / m
            pts.append(centre0 + cap * math.sin(lat) * outward + math.cos(lat)
                       * (an * np.cos(phi)[:, None] * normal0 + ab * np.sin(phi)[:, None] * binormal0))
        pts.append((centre0 + cap * outward)[None])
    return np.vstack(pts)


def surface_points(shape: GriddedShape, spacing: float) -> np.ndarray:
    """Points about ``spacing`` apart on the body's surface, body frame, shape (n, 3). A head is a sphere joined to
    the tail; points of either part inside the other are dropped (the union's surface)."""
    check_range("spacing", spacing, 0.0, None, lo_open=True)
    if isinstance(shape, SphereShape):
        return _fibonacci_sphere(shape.radius, spacing, np.zeros(3))
    if not isinstance(shape, HelixShape):
        raise ConfigError("shape", type(shape).__name__, "SphereShape or HelixShape")
    pts = _helix_points(shape, spacing)
    if shape.head_radius > 0:
        head = _fibonacci_sphere(shape.head_radius, spacing, np.array([-0.5 * shape.length, 0.0, 0.0]))
        pts = np.vstack([pts, head])
        pts = pts[shape.sdf(pts) > -0.25 * spacing]
    return pts


def resistance_matrix(points: np.ndarray, eps: float) -> np.ndarray:
    """6 x 6 R with (F, T) = -R (U, Omega) about the body origin, viscosity 1 (the drag on the body, sign flipped:
    R is symmetric positive definite)."""
    x = np.asarray(points, dtype=float)
    n = len(x)
    if n > MAX_POINTS:
        raise ConfigError("points", n, f"at most {MAX_POINTS} (the dense solve); use a larger spacing")
    d = x[:, None, :] - x[None, :, :]
    r2 = np.einsum("ijk,ijk->ij", d, d)
    inv = (r2 + eps**2) ** -1.5
    a = np.einsum("ija,ijb->iajb", d, d * inv[:, :, None])
    idx = np.arange(3)
    a[:, idx, :, idx] += ((r2 + 2 * eps**2) * inv)[None]
    a = a.reshape(3 * n, 3 * n) / (8 * math.pi)
    del d, r2, inv
    rhs = np.zeros((3 * n, 6))
    for k in range(3):
        e = np.eye(3)[k]
        rhs[:, k] = np.tile(e, n)
        rhs[:, 3 + k] = np.cross(e, x).ravel()
    f = scipy.linalg.solve(a, rhs, assume_a="sym", overwrite_a=True, check_finite=False).reshape(n, 3, 6)
    force = f.sum(axis=0)
    torque = np.cross(x[:, :, None], f, axisa=1, axisb=1, axisc=1).sum(axis=0)
    return np.vstack([force, torque])


@dataclass(frozen=True)
class StokesSwimmer:
    """A body turned about its x axis at unit rate, force-free and held from turning about y and z (as a strong
    field holds an ABF whose moment is perpendicular to the axis), in a fluid of unit viscosity."""

    spacing: float
    points: int
    speed_per_radian: float
    """U_x / omega: the slope a of the step-out model's speed below step-out, in the shape's length unit."""
    rotational_drag: float
    """Torque about x per unit rate and viscosity (um^3: times eta in Pa s gives N m s per 1e18)."""
    translational_drag: float
    """Force along x per unit speed and viscosity (um)."""


def swimmer(shape: GriddedShape, spacing: float) -> StokesSwimmer:
    pts = surface_points(shape, spacing)
    r = resistance_matrix(pts, EPS_PER_SPACING * spacing)
    u = np.linalg.solve(r[:3, :3], -r[:3, 3])  # F = 0 with Omega = e_x
    torque = r[3, :3] @ u + r[3, 3]
    return StokesSwimmer(spacing, len(pts), float(u[0]), float(torque), float(r[0, 0]))


@dataclass(frozen=True)
class StokesReference:
    """``swimmer`` at several spacings and the limit of zero spacing. The regularized-Stokeslet error is first order
    in the blob width: for the Fig. 2 ABF the speed rises by the same step from 0.3 to 0.25 to 0.2, so the two
    finest runs extrapolate linearly to zero."""

    runs: tuple[StokesSwimmer, ...]

    def _limit(self, name: str) -> float:
        if len(self.runs) < 2:
            return getattr(self.runs[-1], name)
        c, f = self.runs[-2], self.runs[-1]
        vc, vf = getattr(c, name), getattr(f, name)
        return vf + (vf - vc) * f.spacing / (c.spacing - f.spacing)

    @property
    def speed_per_radian(self) -> float:
        return self._limit("speed_per_radian")

    @property
    def rotational_drag(self) -> float:
        return self._limit("rotational_drag")


def swimmer_reference(shape: GriddedShape, spacings: tuple[float, ...] = (0.3, 0.25, 0.2)) -> StokesReference:
    """``swimmer`` at each spacing, coarse to fine (the default takes about 5 minutes on one core for an ABF)."""
    if list(spacings) != sorted(spacings, reverse=True) or len(set(spacings)) != len(spacings):
        raise ConfigError("spacings", spacings, "distinct values from coarse to fine")
    return StokesReference(tuple(swimmer(shape, h) for h in spacings))
