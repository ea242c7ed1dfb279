"""Red cell suspensions at a hematocrit: in a periodic box, a tube and a small network, cells at least the gap
apart and from the wall, none inside another, the hematocrit measured; and the errors where they do not fit."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.geometry.tubes import Tubes, periodic_grid, sdf_on_grid
from bench.dpd.experiments import tube_grid
from sim_node.worlds.dpd.membrane import Membranes
from sim_node.worlds.dpd.parts import Domain, SDFWall
from sim_node.worlds.dpd.rbc_mesh import rbc_mesh, winding_numbers
from sim_node.worlds.dpd.suspension import build_suspension, lumen_volume
from sim_node.worlds.dpd.units import MembraneSimParams

MESH = rbc_mesh(162)  # the published cell's size in um = DPD lengths, its edges about 1 long
GAP = 0.8
PARAMS = MembraneSimParams(mu=10.0, k_alpha=10.0, kappa_b=0.0, a3=-2.0, a4=8.0, b1=0.7, b2=1.84, k_area=0.0,
                           k_local=0.0, k_volume=0.0, area=135.0, volume=94.0, k_ade=0.0, ade_target=0.0,
                           gamma_c=5.0)


def _tube(radius: float) -> tuple[Domain, SDFWall]:
    grid, sdf = tube_grid(radius, 24.0, 1.5, 0.5)
    return Domain.of_grid(grid), SDFWall("tube", grid, sdf)


def _network() -> tuple[Domain, SDFWall]:
    """Two periodic vessels crossing at right angles, radius 5."""
    grid = periodic_grid((24.0, 24.0, 13.0), 0.5)
    tubes = Tubes([(-12.0, 6.0, 6.0), (18.0, -12.0, 6.0)], [(36.0, 6.0, 6.0), (18.0, 36.0, 6.0)], [5.0, 5.0])
    return Domain.of_grid(grid), SDFWall("network", grid, sdf_on_grid(tubes, grid))


def _check(susp, domain: Domain, wall: SDFWall | None) -> None:
    cells = Membranes("rbc", MESH, PARAMS, susp.centers, susp.quats)
    x = cells.positions.reshape(susp.count, -1, 3)
    box = np.asarray(domain.box)
    for i in range(susp.count):
        for j in range(i + 1, susp.count):
            d = x[i][:, None] - x[j][None]
            d -= box * np.round(d / box)
            assert np.linalg.norm(d, axis=-1).min() >= GAP
            shift = d[0, 0] - (x[i][0] - x[j][0])  # cell j moved to the image next to cell i
            assert not np.any(winding_numbers(x[i], x[j] - shift, MESH.triangles) > 0.5)
    if wall is not None:
        assert wall.sdf_at(x.reshape(-1, 3)).max() <= -GAP + 0.05  # the gradient of the gridded SDF is ~1
    want = susp.count * MESH.volume / lumen_volume(domain, wall)
    assert susp.hematocrit == pytest.approx(want)
    assert abs(susp.hematocrit - susp.target) <= 0.5 * MESH.volume / susp.lumen_volume
    assert f"hematocrit {susp.hematocrit:.4f}" in susp.describe()


def test_a_periodic_box_at_25_percent():
    domain = Domain((16.0, 16.0, 16.0))
    susp = build_suspension(MESH, domain, 0.25, np.random.default_rng(0), gap=GAP)
    assert susp.count == 11
    _check(susp, domain, None)


def test_a_tube():
    domain, wall = _tube(5.0)
    assert lumen_volume(domain, wall) == pytest.approx(np.pi * 25.0 * 24.0, rel=0.03)
    susp = build_suspension(MESH, domain, 0.25, np.random.default_rng(1), wall=wall, gap=GAP)
    _check(susp, domain, wall)


def test_a_network():
    domain, wall = _network()
    susp = build_suspension(MESH, domain, 0.2, np.random.default_rng(2), wall=wall, gap=GAP)
    assert susp.count >= 5
    _check(susp, domain, wall)


@pytest.mark.parametrize("case, match", [("too_dense", "fit this lumen|placed"), ("too_narrow", "fit|placed"),
                                         ("too_dilute", ">= ")])
def test_a_hematocrit_out_of_reach_is_a_config_error(case, match):
    if case == "too_dense":
        domain, wall, ht = Domain((16.0, 16.0, 16.0)), None, 0.6
    elif case == "too_narrow":  # a 7.8 um cell in a 5 um tube
        (domain, wall), ht = _tube(2.5), 0.3
    else:
        domain, wall, ht = Domain((8.0, 8.0, 8.0)), None, 0.05
    with pytest.raises(ConfigError, match=match):
        build_suspension(MESH, domain, ht, np.random.default_rng(3), wall=wall, gap=GAP)
