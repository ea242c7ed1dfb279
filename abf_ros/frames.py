"""The ABF's body frame: the helix axis is body e_x, so the swimmer that swims along p is turned by the shortest
rotation taking e_x to p. Quaternions are (x, y, z, w), scalar last, as in geometry_msgs and scipy; scipy's
``Rotation`` does the conversions."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from abf_ros.errors import ConfigError

E_X = np.array([1.0, 0.0, 0.0])
#: Below this sine of the angle between e_x and p they count as parallel, as in ``rotation_from_x``, so the body
#: frame and the field's frame R_x(p) turn about the same axis (e_z) for p along -e_x.
PARALLEL_SIN = 1e-12


def quaternion_from_x(p: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of the shortest rotation taking e_x to the direction of p: by the angle
    between them about e_x x p, and by pi about e_z when p points along -e_x (the R_x(p) of ``rotation_from_x``)."""
    p = np.asarray(p, dtype=float).reshape(3)
    n = float(np.linalg.norm(p))
    if not np.isfinite(n) or n == 0.0:
        raise ConfigError("direction", p.tolist(), "a finite, non-zero 3-vector")
    u = p / n
    axis = np.cross(E_X, u)
    s = float(np.linalg.norm(axis))  # sin of the angle
    if s < PARALLEL_SIN:
        return np.array([0.0, 0.0, 0.0, 1.0]) if u[0] > 0.0 else np.array([0.0, 0.0, 1.0, 0.0])
    axis = axis / s
    return Rotation.from_rotvec(axis * np.arctan2(s, u[0])).as_quat(canonical=True)


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """The 3x3 rotation matrix of quaternion q (x, y, z, w; normalised here)."""
    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()
