"""get_world: names, files, the content-hashed cache and its location."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError, FlowError
from abf_ros.flow import solve_world
from abf_ros.geometry.catalog import CACHE_ENV, WORLD_NAMES, cache_dir, cached, content_hash, get_world
from abf_ros.geometry.retina import RetinaSpec, generate, retina_geometry, vessel_flux
from abf_ros.geometry.world import CapillaryFlow


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        path = tmp_path_factory.mktemp("abf-cache")
        mp.setenv(CACHE_ENV, str(path))
        yield path


@pytest.fixture(scope="module")
def small_world(cache):
    return get_world("retina-small", progress=False)


def test_retina_small_is_built_once_then_loaded_from_the_cache(cache, small_world):
    files = list(cache.glob("retina-small-*.npz"))
    assert len(files) == 1
    again = get_world("retina-small", progress=False)
    assert np.array_equal(again.sdf, small_world.sdf) and np.array_equal(again.velocity, small_world.velocity)
    assert list(cache.glob("retina-small-*.npz")) == files
    assert files[0].name.split("-")[-1][:-4] == small_world.meta["provenance"]["content_hash"][:16]


def test_world_is_self_describing(small_world):
    meta = small_world.meta
    assert small_world.grid.shape == (192, 176, 24) and small_world.grid.periodic == (True, True, True)
    assert "U_in" in meta["units"]
    assert meta["provenance"]["spec"]["seed"] == 0
    flow = meta["flow"]
    for key in ("minres_iterations", "momentum_relative_residual", "divergence_max_over_speed_max",
                "flux_spread_over_x_planes", "config"):
        assert key in flow
    assert flow["inlet_mean"] == pytest.approx(1.0)
    assert small_world.pressure is not None and meta["body_force"][0] > 0
    assert np.all(small_world.velocity[small_world.sdf >= 0] == 0)


def test_passive_tracer_flows_from_inlet_towards_outlet(small_world):
    u = small_world.velocity_at(small_world.inlet)
    assert u[0] > 1.0 and abs(u[1]) < 0.1 * u[0]  # on the inlet axis: about twice the mean, along +x


def test_vessel_fluxes_conserve_mass(small_world):
    net, q_in = generate(RetinaSpec.small()), small_world.meta["target_rule"]["inlet_flux"]
    assert q_in == pytest.approx(np.pi * 6.0**2, rel=0.03)  # inlet mean velocity 1 over the port's disk
    q = {v.name: vessel_flux(small_world, v) / q_in for v in net.vessels}
    assert q["arteriole g1.0"] + q["arteriole g1.1"] == pytest.approx(1.0, abs=0.03)
    # Thinner vessels lose a few percent to trilinear sampling of the cell velocities next to the wall (8% in
    # the capillaries, radius 3 grid cells); the cross-links' fluxes, which choose the target, are 1-2% at most.
    assert sum(f for n, f in q.items() if n.startswith("capillary")) == pytest.approx(1.0, abs=0.1)
    assert max(abs(f) for n, f in q.items() if n.startswith("anastomosis")) < 0.05


def test_target_is_in_the_vessel_of_least_flux_that_keeps_clear_of_perfused_ones(small_world):
    spec, rule = RetinaSpec.small(), small_world.meta["target_rule"]
    net = generate(spec)
    fluxes = [abs(c["flux_over_inlet"]) for c in rule["candidates"]]
    assert fluxes == sorted(fluxes)
    first_clear = next(c for c in rule["candidates"] if (c["clearance"] or np.inf) >= spec.target_clearance)
    assert first_clear["vessel"] == rule["vessel"] and rule["vessel"].startswith("anastomosis")
    assert abs(first_clear["flux_over_inlet"]) < spec.target_max_flux
    vessel = next(v for v in net.vessels if v.name == rule["vessel"])
    assert np.allclose(small_world.target, vessel.middle()[0])
    assert np.linalg.norm(small_world.velocity_at(small_world.target)) < 0.2  # a swimmer at U = 0.2 gets in
    path = np.asarray(small_world.meta["target_path"])
    assert np.allclose(path[0], small_world.inlet) and np.allclose(path[-1], small_world.target)
    assert np.all(small_world.sdf_at(path) < 0)


def test_passive_tracers_from_the_inlet_flow_past_the_target_and_rarely_reach_it(small_world):
    from abf_ros.sde_params import SDEParams
    from sim_node.worlds.sde import SDEWorld

    n, params = 256, SDEParams(swim_speed=0.0, noise_D=0.0123, t_max=250.0)
    world = SDEWorld(small_world, params, n, seed=7)
    world.reset(np.broadcast_to(small_world.inlet, (n, 3)))
    reached, passed = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    for _ in range(params.max_steps):
        step = world.step(np.zeros((n, 3), dtype=np.float32))
        reached |= step.reached
        passed |= step.position[:, 0] > small_world.target[0] + 10.0
    # A tracer gets in about as often as the cross-link's share of the flux (0.3% here, 0.1% in "retina"); any
    # perfused capillary would take 8-17% of them.
    assert reached.mean() < 0.02
    assert passed.mean() > 0.5  # they did flow on downstream, past the cross-link


def test_cache_key_follows_every_input():
    a = {"spec": RetinaSpec.small().to_dict(), "stokes": {"rtol": 1e-8}}
    b = {"spec": RetinaSpec.small(seed=1).to_dict(), "stokes": {"rtol": 1e-8}}
    assert content_hash(a) == content_hash(dict(reversed(list(a.items()))))
    assert content_hash(a) != content_hash(b)


def test_cache_dir_default_and_override(monkeypatch, tmp_path):
    monkeypatch.delenv(CACHE_ENV, raising=False)
    assert cache_dir().parts[-2:] == (".cache", "abf-ros")
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    assert cache_dir() == tmp_path


def test_other_specs(tmp_path, small_world):
    assert set(WORLD_NAMES) >= {"retina", "retina-small", "toy-bifurcation"}
    assert get_world("toy-bifurcation").name == "toy-bifurcation"
    path = small_world.save(tmp_path / "mine.npz")
    assert get_world(str(path)).name == "retina-small"
    geometry = retina_geometry(RetinaSpec.small(spacing=4.0))
    geometry.save(tmp_path / "bare.npz")
    with pytest.raises(FlowError, match="abf-flow solve"):
        get_world(str(tmp_path / "bare.npz"))
    with pytest.raises(ConfigError, match="spec"):
        get_world("atlantis")
    assert isinstance(CapillaryFlow.load(path), CapillaryFlow)


def test_a_corrupt_cache_file_is_rebuilt_and_builds_are_reproducible(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    inputs = {"test": "corrupt-cache"}

    def build():
        return solve_world(retina_geometry(RetinaSpec.small(spacing=4.0)))

    first = cached(inputs, "tiny", build)
    (path,) = tmp_path.glob("tiny-*.npz")
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 3])
    again = cached(inputs, "tiny", build)
    assert np.array_equal(again.velocity, first.velocity)  # same inputs, same flow, bit for bit
    assert path.read_bytes() != good[: len(good) // 3]
