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


def test_the_dpd_world_publishes_a_unit_quaternion_with_the_helix_along_body_x():
    """The DPD world publishes the rigid body's quaternion: e_x -> the helix axis at reset (along e_x), and a field
    turning about that axis spins the helix about it without tilting it."""
    from abf_ros.field import RotatingField
    from abf_ros.geometry.toy import bifurcation
    from abf_ros.units import UnitSystem
    from sim_node.worlds.dpd.abf import HelixShape
    from sim_node.worlds.dpd.config import DPDWorldConfig
    from sim_node.worlds.dpd_loop import DPDLoopWorld

    shape = HelixShape(helix_diameter=2.0, length=4.0, turns=1.0, cross_section=(0.8, 1.2))
    world = DPDLoopWorld(bifurcation(), DPDWorldConfig(box="10,8,8", density=3.0, reynolds=1.0), 1.0, 0,
                         UnitSystem(), shape=shape, moment_n_m_per_t=1.57e-14)
    world.reset(0, world.flow.inlet)
    q = world.orientation
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(q, quaternion_from_x(E_X), atol=1e-12)
    world.advance(RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=50.0), 0.0, 20 * world.units.to_si_time(0.01))
    q = world.orientation
    assert not np.allclose(q, quaternion_from_x(E_X), atol=1e-6)  # the field turned it
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-9)
    assert float(matrix_from_quaternion(q)[:, 0] @ E_X) > 0.99  # still along e_x
