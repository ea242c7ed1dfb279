"""The union SDF of tube networks: exact outside, right sign everywhere, periodic images, 1-Lipschitz."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from abf_ros.errors import ConfigError, GeometryError
from abf_ros.geometry.ports import join_ports
from abf_ros.geometry.tubes import Tubes, check_grid_memory, periodic_grid, sdf_on_grid


def junction(offset=(0.0, 0.0, 0.0)) -> Tubes:
    """A T junction of tubes of different radii, with a third tube overlapping the joint."""
    o = np.asarray(offset)
    return Tubes(np.array([[4.0, 16.0, 8.0], [20.0, 16.0, 8.0], [14.0, 12.0, 8.0]]) + o,
                 np.array([[36.0, 16.0, 8.0], [20.0, 30.0, 9.0], [26.0, 20.0, 7.0]]) + o,
                 np.array([4.0, 3.0, 2.5]))


def inside_any(tubes: Tubes, x: np.ndarray) -> np.ndarray:
    """Brute-force membership: inside at least one capsule."""
    out = np.zeros(x.shape[:-1], dtype=bool)
    for a, b, r in zip(tubes.a, tubes.b, tubes.radius, strict=True):
        out |= Tubes(a[None], b[None], [r]).signed_distance(x) < 0
    return out


def test_union_sdf_has_right_sign_and_is_exact_outside_at_junctions():
    grid = periodic_grid((60.0, 56.0, 32.0), 0.5)  # no tube's band reaches a seam: images play no part
    tubes = junction((10.0, 8.0, 8.0))
    sdf = sdf_on_grid(tubes, grid)
    x = grid.points()
    exact = tubes.signed_distance(x)
    assert np.array_equal(sdf < 0, inside_any(tubes, x))  # no wrong sign, no buried wall (overlap is fluid)
    band = exact < 6.0
    assert np.allclose(sdf[band], exact[band], atol=1e-9)  # exact within the band (inside included)


def test_far_field_is_within_a_cell_of_the_periodic_distance():
    grid = periodic_grid((40.0, 32.0, 16.0), 1.0)
    tubes = junction()
    sdf = sdf_on_grid(tubes, grid)
    x = grid.points()
    exact = np.min([tubes.signed_distance(x + np.array(s) * grid.lengths)
                    for s in itertools.product((-1, 0, 1), repeat=3)], axis=0)
    assert np.all(np.abs(sdf - exact) <= 1.0 * grid.spacing)


def test_sdf_is_one_lipschitz_near_the_walls_across_seams():
    grid = periodic_grid((40.0, 32.0, 16.0), 1.0)  # one tube crosses the y seam
    sdf = sdf_on_grid(junction(), grid)
    for a in range(3):
        nb = np.roll(sdf, -1, axis=a)  # periodic neighbours included
        near = (sdf < 6.0) & (nb < 6.0)  # both within the exact band
        assert np.abs(nb - sdf)[near].max() <= grid.spacing * (1 + 1e-6)


def test_periodic_images_make_a_tube_across_the_seam_continuous():
    grid = periodic_grid((48.0, 24.0, 16.0), 1.0)
    join = join_ports(np.array([8.0, 12.0, 8.0]), np.array([40.0, 12.0, 8.0]), 4.0, 48.0)
    sdf = sdf_on_grid(join, grid)
    # The join runs from x = 40 through the seam to x = 56 = 8 + 48: fluid on both sides of the seam ...
    assert sdf[0, 12, 8] < 0 and sdf[-1, 12, 8] < 0 and sdf[4, 12, 8] < 0
    # ... and the wrapped profile is the straight tube's, independent of x.
    assert np.allclose(sdf[0], sdf[-1]) and np.allclose(sdf[0], sdf[3])
    # Between the join's ends (x in (8, 40)) there is no fluid: the join does not cross the domain.
    assert np.all(sdf[12:36] > 0)


def test_grid_and_tube_validation():
    with pytest.raises(ConfigError, match="domain.x"):
        periodic_grid((10.5, 8.0, 8.0), 1.0)
    with pytest.raises(ConfigError, match="spacing"):
        periodic_grid((10.0, 8.0, 8.0), 0.0)
    with pytest.raises(GeometryError, match="radius"):
        Tubes(np.zeros((1, 3)), np.ones((1, 3)), np.array([-1.0]))
    with pytest.raises(GeometryError, match="no fluid"):
        sdf_on_grid(Tubes(np.array([[100.0, 100.0, 100.0]]), np.array([[101.0, 100.0, 100.0]]), [0.1]),
                    periodic_grid((10.0, 8.0, 8.0), 1.0))
    with pytest.raises(GeometryError, match="upstream"):
        join_ports(np.array([30.0, 0, 0]), np.array([10.0, 0, 0]), 2.0, 40.0)


def test_grid_too_large_for_memory_is_refused_before_allocation():
    huge = periodic_grid((4096.0, 4096.0, 4096.0), 1.0)
    with pytest.raises(ConfigError, match="grid.shape.*GiB"):
        check_grid_memory(huge, 40.0, "signed distance")
    with pytest.raises(ConfigError, match="GiB"):
        sdf_on_grid(junction(), huge)
