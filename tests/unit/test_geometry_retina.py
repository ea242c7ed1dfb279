"""The procedural retina-like network: deterministic, paper-sized by default, connected, sensible ports."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.geometry.ports import check_connected
from abf_ros.geometry.retina import RetinaSpec, generate, retina_geometry
from abf_ros.geometry.tubes import periodic_grid


def test_same_seed_same_network_other_seed_other_network():
    a, b = generate(RetinaSpec.small(seed=3)), generate(RetinaSpec.small(seed=3))
    c = generate(RetinaSpec.small(seed=4))
    assert np.array_equal(a.tubes.a, b.tubes.a) and np.array_equal(a.tubes.radius, b.tubes.radius)
    assert np.array_equal(a.target, b.target)
    assert len(a.tubes) != len(c.tubes) or not np.allclose(a.tubes.a, c.tubes.a)


def test_default_network_has_the_papers_domain_and_ports():
    spec = RetinaSpec()
    assert periodic_grid(spec.domain, spec.spacing).shape == (576, 528, 24)
    net = generate(spec)
    r = net.tubes.radius
    assert r.max() == pytest.approx(10.0)  # inlet and outlet 20 units across
    assert r.min() >= 3.0 and np.quantile(r, 0.25) < 4.5  # most of the length is capillary-sized
    assert net.inlet[1] == net.outlet[1] and net.inlet[2] == net.outlet[2]  # joined straight through the seam
    z = np.concatenate([net.tubes.a[:, 2] + r, net.tubes.b[:, 2] + r])
    assert z.max() < 24.0 and np.concatenate([net.tubes.a[:, 2] - r]).min() > 0.0  # inside the slab


@pytest.fixture(scope="module")
def small():
    return retina_geometry(RetinaSpec.small(spacing=2.0))


def test_small_network_is_connected_and_its_points_are_inside(small):
    g = small.grid
    check_connected(g, small.sdf, small.inlet, small.outlet)
    for p in (small.inlet, small.outlet, small.target, *np.asarray(small.meta["target_path"])):
        assert small.sdf_at(p) < 0
    # The inlet vessel crosses the periodic seam: fluid at both ends of the x axis on the inlet line.
    j, k = int(small.inlet[1] // g.spacing), int(small.inlet[2] // g.spacing)
    assert small.sdf[0, j, k] < 0 and small.sdf[-1, j, k] < 0
    assert small.meta["flow"] is None


def test_provisional_target_is_the_middle_of_a_cross_link_reached_along_the_path(small):
    net = generate(RetinaSpec.small(spacing=2.0))
    path = np.asarray(small.meta["target_path"])
    assert np.allclose(path[0], small.inlet) and np.allclose(path[-1], small.target)
    assert np.max(np.linalg.norm(np.diff(path, axis=0), axis=1)) < 20.0  # a centreline, not a jump
    links = [v for v in net.vessels if v.name.startswith("anastomosis")]
    assert links and np.allclose(small.target, links[0].middle()[0])
    names = [v.name for v in net.vessels]
    assert len(names) == len(set(names))
    assert sum(n.startswith("capillary") for n in names) == 2 ** 3
    assert sum(n.startswith("arteriole") for n in names) == 2 + 4 + 8


def test_spec_validation_names_the_field():
    with pytest.raises(ConfigError, match="generations"):
        RetinaSpec(generations=8)
    with pytest.raises(ConfigError, match="target_generation"):
        RetinaSpec(target_generation=6)
    with pytest.raises(ConfigError, match="target_clearance"):
        RetinaSpec(target_clearance=-1.0)
    with pytest.raises(ConfigError, match="target_max_flux"):
        RetinaSpec(target_max_flux=0.0)
    with pytest.raises(ConfigError, match="domain.z"):
        RetinaSpec(domain=(576.0, 528.0, 12.0))
    with pytest.raises(ConfigError, match="domain.x"):
        retina_geometry(RetinaSpec(domain=(575.5, 528.0, 24.0)))
