"""Turning a stream of swimming directions p_k into rotating-field commands without kicking the swimmer.

Each command is B(t) = B R_x(p) (0, cos phi(t), sin phi(t)) with phi(t) = phase_rad + omega (t - t0)
(``abf_ros.field.RotatingField``). When p changes at time t, the rotation plane must change, but nothing
forces the field vector itself to jump: we choose the new phase so that B just after the change is the point
of the new rotation circle closest to B just before it (the old B projected onto the plane perpendicular to
the new p). The angle B turns through is then at most the angle the axis turns through, and an exact reversal
p -> -p leaves B where it was and only reverses the sense of rotation (which is how an ABF swims backwards).

An optional axis rate limit turns p towards the request along the great circle (slerp) by at most
``max_axis_rate_rad_s * (t - t_prev)``, for hardware or swimmers that cannot follow abrupt turns. An exact
reversal has no unique great circle; we turn about the current field vector, which keeps B continuous.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from abf_ros.errors import ConfigError, check_range
from abf_ros.field import PAPER_FREQUENCY_HZ, PAPER_MAGNITUDE_T, RotatingField, rotation_from_x, unit_direction

_PARALLEL = 1e-12


def rotate_about(v: np.ndarray, k: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: v rotated right-handedly by ``angle`` (rad) about the unit axis k."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(k, v) * s + k * float(k @ v) * (1.0 - c)


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    """Angle between unit vectors u and v (rad), accurate near 0 and pi, where acos of the dot product is not."""
    return math.atan2(float(np.linalg.norm(np.cross(u, v))), float(u @ v))


def turn_towards(p: np.ndarray, target: np.ndarray, max_angle: float, pivot: np.ndarray) -> np.ndarray:
    """Unit p turned towards unit target along the great circle by at most ``max_angle`` (rad).

    ``pivot`` (a unit vector perpendicular to p) is the turning axis when target = -p, where the great circle
    is not unique.
    """
    angle = angle_between(p, target)
    if angle <= max_angle:
        return target.copy()
    k = np.cross(p, target)
    norm = float(np.linalg.norm(k))
    k = k / norm if norm > _PARALLEL else pivot
    return rotate_about(p, k, max_angle)


def continuing_phase(b_unit: np.ndarray, p_old: np.ndarray, axis: np.ndarray) -> float:
    """The phase in [0, 2 pi) at which the rotation about ``axis`` passes closest to the unit vector b_unit.

    b_unit is the old field direction (perpendicular to the old axis p_old). When it lies along the new axis,
    every phase is 90 degrees away; we then carry b_unit along with the minimal rotation p_old -> axis
    (parallel transport), which is well defined there because the two axes are 90 degrees apart.
    """
    r = rotation_from_x(axis)
    e2, e3 = r[:, 1], r[:, 2]
    proj = b_unit - float(b_unit @ axis) * axis
    if np.linalg.norm(proj) < 1e-9:
        k = np.cross(p_old, axis)
        proj = rotate_about(b_unit, k / np.linalg.norm(k), angle_between(p_old, axis))
    return math.atan2(float(proj @ e3), float(proj @ e2)) % (2.0 * math.pi)


class FieldSynthesizer:
    """Builds successive ``RotatingField`` commands from directions p_k at caller-supplied times t_k (seconds)."""

    def __init__(self, magnitude_t: float = PAPER_MAGNITUDE_T, frequency_hz: float = PAPER_FREQUENCY_HZ,
                 max_axis_rate_rad_s: float = 0.0) -> None:
        """``max_axis_rate_rad_s`` = 0 turns the axis to each request at once (the paper's assumption)."""
        self.magnitude_t = check_range("magnitude_t", magnitude_t, 0.0, 1.0)
        self.frequency_hz = check_range("frequency_hz", frequency_hz, 0.0, 1e6)
        self.max_axis_rate_rad_s = check_range("max_axis_rate_rad_s", max_axis_rate_rad_s, 0.0, None)
        self.command: RotatingField | None = None
        """The latest command, or None before the first direction."""
        self._base: RotatingField | None = None  # the command the latest one continues

    def update(self, p: np.ndarray, t_s: float) -> RotatingField:
        """The command that steers towards direction p from time t_s on, continuing the current rotation."""
        target = unit_direction(p, "direction")
        t_s = check_range("t_s", t_s, None, None)
        if not math.isfinite(t_s):
            raise ConfigError("t_s", t_s, "a finite time in seconds")
        old = self.command
        if old is not None and t_s == old.reference_time_s:
            # The same stamp again (a resent pose answered twice): continue what its first answer continued, so
            # that the answer is the same, bit for bit, however often it is asked for.
            old = self._base
        else:
            self._base = old
        if old is None:
            self.command = RotatingField(tuple(target), self.frequency_hz, self.magnitude_t, t_s, 0.0)
            return self.command
        if t_s < old.reference_time_s:
            raise ConfigError("t_s", t_s, f"a time >= the current command's reference time {old.reference_time_s!r}")
        p_old = np.asarray(old.axis)
        # The old command's unit field at t_s (only its phase matters; its magnitude may be zero).
        if old.magnitude_t > 0.0:
            b_unit = old.sample(t_s) / old.magnitude_t
        else:
            b_unit = dataclasses.replace(old, magnitude_t=1.0).sample(t_s)
        if self.max_axis_rate_rad_s > 0.0:
            max_angle = self.max_axis_rate_rad_s * (t_s - old.reference_time_s)
            axis = turn_towards(p_old, target, max_angle, b_unit)
        else:
            axis = target
        phase = continuing_phase(b_unit, p_old, axis)
        self.command = RotatingField(tuple(axis), self.frequency_hz, self.magnitude_t, t_s, phase)
        return self.command
