"""B(t) = B R_x(p) (0, cos wt, sin wt): R_x takes e_x to p, B is perpendicular to p and turns right-handedly."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField, rotation_from_x
from abf_ros.frames import quaternion_from_x

DIRECTIONS = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, -1), (0.3, -0.2, 0.9), (-0.999999, 1e-4, 0), (1, 1e-9, 0)]


@pytest.mark.parametrize("p", DIRECTIONS)
def test_rotation_takes_ex_to_p_and_is_proper(p):
    p = np.asarray(p, float) / np.linalg.norm(p)
    r = rotation_from_x(p)
    np.testing.assert_allclose(r @ [1, 0, 0], p, atol=1e-9)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)
    assert np.linalg.det(r) == pytest.approx(1.0)


@pytest.mark.parametrize("p", DIRECTIONS)
def test_field_is_perpendicular_and_right_handed(p):
    f = RotatingField(axis=p, frequency_hz=1e3, magnitude_t=3e-3)
    t = np.linspace(0, 1e-3, 7)
    b = f.sample(t)
    axis = np.asarray(f.axis)
    np.testing.assert_allclose(b @ axis, 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 3e-3, rtol=1e-12)
    assert np.all(np.cross(b[:-1], b[1:]) @ axis > 0)


def test_field_at_t0_matches_paper_form_for_ex():
    f = RotatingField(axis=(1, 0, 0), frequency_hz=250.0, magnitude_t=1.0)
    np.testing.assert_allclose(f.sample(1e-3), [0, 0, 1], atol=1e-12)  # a quarter turn: (0, cos, sin)


@pytest.mark.parametrize("bad", [dict(axis=(0, 0, 0)), dict(axis=(np.nan, 0, 1)), dict(axis=(1, 0, 0), magnitude_t=-1),
                                 dict(axis=(1, 0, 0), frequency_hz=np.inf)])
def test_invalid_commands_are_refused(bad):
    with pytest.raises(ConfigError):
        RotatingField(**bad)


@pytest.mark.parametrize("p", DIRECTIONS)
def test_pose_quaternion_turns_body_x_onto_p(p):
    p = np.asarray(p, float) / np.linalg.norm(p)
    x, y, z, w = quaternion_from_x(p)
    v = np.array([1.0, 0, 0])
    u = np.array([x, y, z])
    rotated = v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))
    np.testing.assert_allclose(rotated, p, atol=1e-6)
