"""The ABF's body frame: the helix axis is body e_x, so the swimmer that swims along p is turned by the shortest
rotation taking e_x to p. Quaternions are (x, y, z, w), scalar last, as in geometry_msgs and scipy; scipy's
``Rotation`` does the matrix conversion."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from abf_ros.errors import ConfigError

E_X = np.array([1.0, 0.0, 0.0])
#: Below this sine of the angle between e_x and p they count as parallel, as in ``rotation_from_x``, so the body
#: frame and the field's frame R_x(p) turn about the same axis (e_z) for p along -e_x.
PARALLEL_SIN = 1e-12


def quaternion_from_x(p: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of the shortest rotation taking e_x to the direction of p: by the angle
    between them about e_x x p, and by pi about e_z when p points along -e_x (the R_x(p) of ``rotation_from_x``).

    The half-angle form q ~ (e_x x u, 1 + e_x . u) in scalars rather than scipy's ``Rotation.from_rotvec``: this
    runs for every pose of a kHz loop, and scipy's costs 40 us a call (5% of the loop's millisecond), this 2 us.
    """
    x, y, z = (float(v) for v in np.asarray(p, dtype=float).reshape(3))
    n = math.sqrt(x * x + y * y + z * z)
    if not math.isfinite(n) or n == 0.0:
        raise ConfigError("direction", [x, y, z], "a finite, non-zero 3-vector")
    x, y, z = x / n, y / n, z / n
    if math.sqrt(y * y + z * z) < PARALLEL_SIN:  # the sine of the angle
        return np.array([0.0, 0.0, 0.0, 1.0]) if x > 0.0 else np.array([0.0, 0.0, 1.0, 0.0])
    s2 = y * y + z * z
    w = 1.0 + x if x >= 0.0 else s2 / (1.0 - x)  # 1 + x without the cancellation near -e_x; e_x x u = (0, -z, y)
    k = math.sqrt(w * w + s2)
    return np.array([0.0, -z / k, y / k, w / k])


def matrix_from_quaternion(q: np.ndarray) -> np.ndarray:
    """The 3x3 rotation matrix of quaternion q (x, y, z, w; normalised here)."""
    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()
