"""The rotating magnetic field that steers the ABF (main text, eq. for B(t)).

    B(t) = B R_x(p) (0, cos(w (t - t0) + phase0), sin(w (t - t0) + phase0))

R_x(p) is the rotation that takes e_x to p about the axis e_x x p. An ABF aligns its helix axis with the
normal of the plane in which the field rotates and swims along it, so p, the rotation axis, is the swimming
direction. Because R_x(p) is a proper rotation, B always rotates right-handedly about p.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abf_ros.errors import ConfigError, check_range

#: The paper's operating point: B = 3 mT, f = 1 kHz.
PAPER_MAGNITUDE_T = 3e-3
PAPER_FREQUENCY_HZ = 1e3


def unit_direction(p: np.ndarray, field: str = "direction") -> np.ndarray:
    """p / |p|, or ConfigError naming ``field`` when p is not a finite, non-zero 3-vector."""
    p = np.asarray(p, dtype=float)
    if p.shape != (3,):
        raise ConfigError(field, p.tolist() if p.size < 10 else p.shape, "a finite 3-vector")
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    n = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(n):
        raise ConfigError(field, p.tolist(), "a finite 3-vector")
    if n < 1e-12:
        raise ConfigError(field, p.tolist(), "a non-zero 3-vector")
    return np.array([x / n, y / n, z / n])


def rotation_from_x(p: np.ndarray) -> np.ndarray:
    """R_x(p): the 3x3 rotation taking e_x to unit p about e_x x p (about e_z by pi when p = -e_x).

    Rodrigues' formula written out in scalars: it runs for every command of a kHz loop.
    """
    px, py, pz = unit_direction(p).tolist()
    s2 = py * py + pz * pz  # |e_x x p|^2 = sin^2 of the angle
    if s2 < 1e-24:
        return np.eye(3) if px > 0 else np.diag([-1.0, -1.0, 1.0])
    # axis k = (0, -pz, py) / s; R = I + sin K + (1 - cos) K^2 with sin = s, cos = px
    f = (1.0 - px) / s2  # (1 - cos) / s^2, so K^2 terms use the unnormalised axis
    return np.array([
        [px, -py, -pz],
        [py, 1.0 - f * py * py, -f * py * pz],
        [pz, -f * py * pz, 1.0 - f * pz * pz],
    ])


@dataclass(frozen=True)
class RotatingField:
    """A rotating-field command: everything a coil driver needs to synthesise B(t) on its own clock."""

    axis: tuple[float, float, float]
    """Unit rotation axis p (the swimming direction), in the capillary frame."""
    frequency_hz: float = PAPER_FREQUENCY_HZ
    """Rotation frequency f (omega = 2 pi f), Hz."""
    magnitude_t: float = PAPER_MAGNITUDE_T
    """Field magnitude B, tesla."""
    reference_time_s: float = 0.0
    """t0, seconds on the driver's clock (simulation time, or wall time on hardware), at which the phase is
    ``phase_rad``."""
    phase_rad: float = 0.0
    """Rotation phase at t0, radians; lets a new axis continue the old phase."""

    def __post_init__(self) -> None:
        axis = unit_direction(self.axis, "axis")
        object.__setattr__(self, "axis", tuple(axis.tolist()))
        check_range("frequency_hz", self.frequency_hz, 0.0, 1e6)
        check_range("magnitude_t", self.magnitude_t, 0.0, 1.0)
        check_range("reference_time_s", self.reference_time_s, -(2.0**31), 2.0**31)  # Time.sec: int32 s
        check_range("phase_rad", self.phase_rad, -1e9, 1e9)
        object.__setattr__(self, "_rotation", rotation_from_x(axis))  # sampled at kHz: rotate once, not per sample

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.frequency_hz

    def phase_at(self, t_s: float | np.ndarray) -> float | np.ndarray:
        return self.phase_rad + self.omega * (np.asarray(t_s) - self.reference_time_s)

    def sample(self, t_s: float | np.ndarray) -> np.ndarray:
        """B(t) in tesla, shape (3,) for a scalar time or (n, 3) for n times."""
        ph = np.asarray(self.phase_at(t_s), dtype=float)
        local = np.stack([np.zeros_like(ph), np.cos(ph), np.sin(ph)], axis=-1)
        return self.magnitude_t * local @ self._rotation.T
