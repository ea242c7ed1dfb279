"""The body frame's quaternions: e_x onto p by the shortest rotation, the same rotation as R_x(p) of the field."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.field import rotation_from_x
from abf_ros.frames import matrix_from_quaternion, quaternion_from_x

E_X = np.array([1.0, 0.0, 0.0])
DIRECTIONS = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, -1), (0.3, -0.9, 0.2), (-1, 1e-9, 0), (-1, 0, 1e-14),
              (2.0, 3.0, -4.0), (-0.999, 0.01, 0.02)]


@pytest.mark.parametrize("p", DIRECTIONS)
def test_the_quaternion_is_unit_turns_e_x_onto_p_and_is_the_field_rotation(p):
    q = quaternion_from_x(np.asarray(p, float))
    assert q.shape == (4,) and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15) and q[3] >= 0.0
    u = np.asarray(p, float) / np.linalg.norm(p)
    r = matrix_from_quaternion(q)
    np.testing.assert_allclose(r @ E_X, u, atol=1e-13)
    np.testing.assert_allclose(r, rotation_from_x(np.asarray(p, float)), atol=1e-8)  # same rotation, not just axis


def test_special_directions_are_exact():
    np.testing.assert_array_equal(quaternion_from_x(np.array([5.0, 0.0, 0.0])), [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(quaternion_from_x(np.array([-1.0, 0.0, 0.0])), [0.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(quaternion_from_x(np.array([-1.0, 0.0, 1e-14])), [0.0, 0.0, 1.0, 0.0])


def test_random_directions_agree_with_rodrigues_to_rounding():
    rng = np.random.default_rng(0)
    for p in rng.normal(size=(500, 3)):
        np.testing.assert_allclose(matrix_from_quaternion(quaternion_from_x(p)), rotation_from_x(p), atol=1e-14)


@pytest.mark.parametrize("p", [(0, 0, 0), (np.nan, 0, 1), (np.inf, 0, 0)])
def test_a_direction_that_is_no_direction_is_refused(p):
    with pytest.raises(ConfigError, match="direction"):
        quaternion_from_x(np.asarray(p, float))


def test_the_matrix_normalises_and_follows_xyzw():
    q = np.array([0.0, 0.0, 2.0, 2.0])  # 90 degrees about e_z, not normalised
    np.testing.assert_allclose(matrix_from_quaternion(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_the_dpd_world_starts_the_helix_along_the_axis_with_a_unit_quaternion():
    """The DPD world publishes the rigid body's quaternion; at reset it is the one of e_x -> axis."""
    from sim_node.worlds.dpd.loop import DPDLoopWorld

    from sim_node.worlds.dpd.abf import HelixShape
    from sim_node.worlds.dpd.units import DPDParams

    shape = HelixShape(helix_diameter=2.0, length=4.0, turns=1.0, cross_section=(0.8, 1.2))
    world = DPDLoopWorld(params=DPDParams(number_density=3.0), shape=shape, box=(8.0, 8.0, 8.0), device="cpu", seed=0)
    axis = np.array([0.3, 0.9, -0.2])
    _, q = world.reset(axis=axis)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(q, quaternion_from_x(axis), atol=1e-12)
    np.testing.assert_allclose(matrix_from_quaternion(q) @ E_X, axis / np.linalg.norm(axis), atol=1e-12)
