"""The CPU step of the DPD engine: threaded it computes exactly what one thread does, and its Verlet list gives
the cell walk's forces and resumes from a checkpoint exactly."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from abf_ros.parallel import LaunchPool, resolve_threads, split_range
from bench.dpd.experiments import tube_grid
from sim_node.worlds.dpd import simulation
from sim_node.worlds.dpd.abf import HelixShape
from sim_node.worlds.dpd.model import State
from sim_node.worlds.dpd.parts import DPD, ConstantForce, Domain, SDFWall, Solvent, VelocityVerlet, uniform_positions
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.swimmer import build_abf_simulation
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem

SMALL = DPDParams(number_density=5.0)
TINY_ABF = HelixShape(helix_diameter=2.0, length=4.0, turns=1.0, cross_section=(0.8, 1.2))


def _abf_in_tube(threads: int, skin: float | None = None) -> Simulation:
    """Every kind of launch at once: solvent, frozen wall particles with bounce-back, a body force and a rigid ABF
    turned by a field."""
    grid, sdf = tube_grid(radius=3.0, length=8.0, thickness=1.5, spacing=0.5)
    sim, _, _ = build_abf_simulation(SMALL, DPDUnitSystem(params=SMALL), (0.0, 0.0, 0.0), TINY_ABF, device="cpu",
                                     seed=2, wall=SDFWall("tube", grid, sdf), forcing=ConstantForce((0.2, 0, 0)),
                                     threads=threads)
    if skin is not None:
        sim.skin = skin
    sim.set_field(RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=2e4, magnitude_t=5e-3))
    return sim


def _solvent(skin: float, threads: int = 1, box: tuple[float, float, float] = (6.0, 6.0, 7.0)) -> Simulation:
    params = DPDParams()
    sim = Simulation(Domain(box), dt=params.dt, device="cpu", seed=4, threads=threads, skin=skin)
    s = sim.register(Solvent("solvent", uniform_positions(sim.domain, params.number_density,
                                                          np.random.default_rng(1))))
    sim.set_interaction(DPD("dpd", params), s, s)
    sim.set_integrator(VelocityVerlet("vv"), s)
    return sim


@pytest.mark.parametrize(("threads", "skin", "min_share"), [(2, None, 2048), (3, None, 2048), (2, 0.0, 2048),
                                                             (2, None, 64)])
def test_threaded_step_is_bitwise_the_one_thread_step(threads, skin, min_share, monkeypatch):
    """Also with more particle ranges than threads (a small minimum share: 8 ranges taken in turn by 2)."""
    monkeypatch.setattr(simulation, "MIN_PARTICLES_PER_THREAD", min_share)
    one, many = _abf_in_tube(1, skin), _abf_in_tube(threads, skin)
    one.run(40)
    many.run(40)
    assert (one.threads, many.threads) == (1, threads)
    assert many._ranges == (8 if min_share == 64 else threads)
    if skin is None:  # the half list's pair forces: two pieces of force arrays, whatever the threads
        assert one._force_pieces == many._force_pieces == 2
    a, b = one.save_state(), many.save_state()
    for key in State.SAVED:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert one.bounce_counts() == many.bounce_counts()
    assert one.bounce_counts()[0] > 0


@pytest.mark.parametrize("cap", [None, 8])
def test_verlet_list_forces_are_the_cell_walks_between_builds(cap):
    """From the same state between two builds (x moved from where the list was built), the half list's pairs,
    each computed once for both particles, give the cell walk's forces to float32 rounding: none is missing or
    counted twice. With cap 8 every list overflows first and grows."""
    listed = _abf_in_tube(1)
    if cap is not None:
        listed.build()
        listed.cells.cap = cap  # far below the ~45 pairs a particle lists within r_c + skin at density 10
        listed.cells.neighbors = listed.cells.neighbors[: listed.model.n * cap]
        listed._stages = listed._record_step()
    listed.run(57)
    state = listed.save_state()
    assert not np.array_equal(state["x"], state["x_build"])
    walk = _abf_in_tube(1, skin=0.0)
    walk.load_state(state)
    listed.run(1)
    walk.run(1)
    assert listed.cells.cap > 20
    f = walk.state.f.numpy()
    np.testing.assert_allclose(listed.state.f.numpy(), f, rtol=0, atol=1e-5 * np.abs(f).max())


@pytest.mark.parametrize("world", ["abf_in_tube", "five_bins"])
def test_half_list_holds_each_pair_within_reach_once(world):
    """Against all pairs by brute force: each pair within r_c + skin of which a particle needs a force (not two
    frozen wall particles) is listed exactly once, also across the periodic seams, for rigid particles and with
    the fewest cells a list is built from (5 along x, where the cells 2 ahead and 2 behind are neighbours)."""
    sim = _abf_in_tube(1) if world == "abf_in_tube" else _solvent(0.3, box=(3.5, 4.0, 4.5))
    sim.run(1)
    assert sim.skin == 0.3
    if world == "five_bins":
        assert sim.model.ncell[0] == 5
    c, n = sim.cells, sim.model.n
    counts = c.count.numpy()
    entries = c.neighbors.numpy().reshape(n, c.cap)
    slot_to_index = c.order.numpy()[:n]
    slots = np.repeat(np.arange(n), counts)
    neighbor_slots = entries[np.arange(c.cap)[None, :] < counts[:, None]] // 32
    i, j = slot_to_index[slots], slot_to_index[neighbor_slots]
    listed = np.unique(np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1), axis=0)
    assert len(listed) == len(slots)  # none twice
    x = sim.state.x_build.numpy().astype(float) - np.asarray(sim.domain.lower)
    box = np.asarray(sim.domain.box)
    needs = (sim.model.kind_flags.numpy()[sim.model.kind.numpy()] & simulation.K.FLAG_NEEDS_FORCE) != 0
    reach = 1.0 + sim.skin
    tree = cKDTree(np.mod(x, box), boxsize=box)
    brute = tree.query_pairs(reach, output_type="ndarray")
    brute = brute[needs[brute[:, 0]] | needs[brute[:, 1]]]
    assert len(brute) > 10 * n
    differ = {tuple(p) for p in listed.tolist()} ^ {tuple(p) for p in np.sort(brute, axis=1).tolist()}
    near = tree.query_pairs(reach + 1e-5, output_type="set") - tree.query_pairs(reach - 1e-5, output_type="set")
    assert differ <= near  # float32 rounding at the reach only


def test_verlet_list_resumes_from_a_checkpoint_exactly():
    """The list is rebuilt from the positions of its build, which the state carries: a resumed run continues the
    uninterrupted one bit for bit across rebuilds."""
    ref = _solvent(0.3, threads=2)
    ref.run(13)
    saved = {k: v.copy() for k, v in ref.save_state().items()}
    ref.run(40)
    resumed = _solvent(0.3)
    resumed.load_state(saved)
    resumed.run(40)
    assert not np.array_equal(saved["x_build"], saved["x"])  # saved between two builds
    for key in ("x", "v", "f"):
        np.testing.assert_array_equal(ref.save_state()[key], resumed.save_state()[key], err_msg=key)


def test_default_threads_follow_the_cpus_but_not_below_a_minimum_share():
    assert resolve_threads(None, 10, 100) == 1
    assert resolve_threads(None, 10**9, 1) >= 1
    assert resolve_threads(5, 1, 100) == 5
    with pytest.raises(ConfigError, match="threads"):
        resolve_threads(0, 10, 1)
    assert split_range(10, 3) == [(0, 3), (3, 6), (6, 10)]
    out = []
    LaunchPool(3).run([lambda k=k: out.append(k) for k in range(5)])
    assert sorted(out) == list(range(5))
