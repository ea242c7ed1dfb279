"""Blood in the DPD simulation: the cytosol's gamma gives 5x the plasma's viscosity, the fluid inside the cells
at build is the cytosol, and bounce-back keeps cytosol in and plasma out as the cells move (without it they
mix), conserving momentum."""

from __future__ import annotations

import numpy as np
import pytest

from sim_node.worlds.dpd.blood import BloodSpec, add_blood, blood_dt, inside_cells
from sim_node.worlds.dpd.contacts import MembraneContacts
from sim_node.worlds.dpd.membrane import Membranes
from sim_node.worlds.dpd.parts import DPD, Domain, Solvent, VelocityVerlet, uniform_positions
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem, MembraneSimParams, RBCParameters

#: Reduced size: cells of 5 um (the published shape scaled by 0.64) in a 12 um box.
SCALE = 5.0 / 7.82
RBC = RBCParameters(diameter_um=5.0, area_um2=135.0 * SCALE**2, volume_um3=94.0 * SCALE**3)
#: Moduli the blood's step integrates without membrane sub-steps (the published ones need ~1e-4).
MEMBRANE = MembraneSimParams(mu=20.0, k_alpha=20.0, kappa_b=20.0, a3=-2.0, a4=8.0, b1=0.7, b2=1.84, k_area=500.0,
                             k_local=0.0, k_volume=500.0, area=RBC.area_um2, volume=RBC.volume_um3, k_ade=0.0,
                             ade_target=0.0, gamma_c=20.0)
PARAMS = DPDParams()
UNITS = DPDUnitSystem(params=PARAMS)
BOX = (12.0, 12.0, 12.0)
DT = blood_dt(PARAMS, BloodSpec(0.1))


def _blood(seed: int = 0, hematocrit: float = 0.07, threads: int | None = None):
    rng = np.random.default_rng(seed)
    sim = Simulation(Domain(BOX), dt=DT, device="cpu", seed=seed, threads=threads)
    blood = add_blood(sim, BloodSpec(hematocrit, membrane=MEMBRANE, rbc=RBC), uniform_positions(sim.domain, 10.0, rng),
                      PARAMS, UNITS, rng, VelocityVerlet("vv"))
    return sim, blood


def _wrong_side(sim, plasma, cytosol, cells) -> tuple[int, int]:
    """(cytosol particles outside every cell, plasma particles inside one), by the cells' current meshes."""
    x = sim.positions(cells).reshape(cells.ncells, -1, 3)
    box = np.asarray(BOX)
    return (int(np.sum(~inside_cells(sim.positions(cytosol), x, cells.mesh.triangles, box))),
            int(np.sum(inside_cells(sim.positions(plasma), x, cells.mesh.triangles, box))))


def test_the_cytosol_is_five_times_as_viscous():
    cyto = PARAMS.with_viscosity_ratio(5.0)
    assert cyto.kinetic_viscosity == pytest.approx(5.0 * PARAMS.kinetic_viscosity)
    assert cyto.gamma > PARAMS.gamma


def test_the_fluid_inside_the_cells_is_the_cytosol():
    sim, blood = _blood()
    n = blood.suspension.count
    assert n == round(0.07 * 12.0**3 / blood.cells.mesh.volume) == 5
    volume = n * blood.cells.mesh.volume
    assert blood.cytosol.count == pytest.approx(10.0 * volume, rel=0.08)
    assert blood.plasma.count == pytest.approx(10.0 * (np.prod(BOX) - volume), rel=0.02)
    sim.build()
    assert _wrong_side(sim, blood.plasma, blood.cytosol, blood.cells) == (0, 0)
    tab = sim.model.pair.numpy().reshape(len(sim.sets), len(sim.sets), 4)
    c, p = blood.cytosol.kind, blood.plasma.kind
    assert tab[c, c, 1] == pytest.approx(blood.cytosol_params.gamma)
    assert tab[p, p, 1] == tab[p, c, 1] == PARAMS.gamma


def test_bounce_back_keeps_cytosol_in_and_plasma_out():
    sim, blood = _blood(seed=1)
    sim.build()
    p0 = _momentum(sim)
    hits = 0
    for _ in range(10):
        sim.run(10)
        hits += blood.bounce.last_hits()
    assert hits > 0
    cyto_out, plasma_in = _wrong_side(sim, blood.plasma, blood.cytosol, blood.cells)
    assert cyto_out + plasma_in <= 2  # of ~1200 cytosol particles (a particle right on a triangle may read wrong)
    assert np.allclose(_momentum(sim), p0, atol=0.5)  # ~25k particles at unit thermal speed
    v = sim.velocities(blood.cytosol)
    assert np.mean(np.sum(v**2, axis=1)) / 3.0 == pytest.approx(1.0, abs=0.1)


def _momentum(sim) -> np.ndarray:
    return sum(s.mass * sim.velocities(s).sum(axis=0) for s in sim.sets)


def test_without_bounce_back_they_mix():
    """The control: the same blood with the membrane's DPD forces and contacts alone."""
    _, blood = _blood(seed=1)
    sim = Simulation(Domain(BOX), dt=DT, device="cpu", seed=1)
    plasma = sim.register(Solvent("plasma", blood.plasma.positions))
    cytosol = sim.register(Solvent("cytosol", blood.cytosol.positions))
    cells = sim.register(Membranes("rbc", blood.cells.mesh, MEMBRANE, blood.suspension.centers,
                                   blood.suspension.quats))
    dpd = DPD("dpd", PARAMS)
    for a, b in ((plasma, plasma), (plasma, cytosol), (cells, plasma), (cells, cytosol)):
        sim.set_interaction(dpd, a, b)
    sim.set_interaction(DPD("cytosol", blood.cytosol_params), cytosol, cytosol)
    for s in (plasma, cytosol, cells):
        sim.set_integrator(VelocityVerlet("vv"), s)
    sim.register_forces(MembraneContacts("contacts", cells, cutoff=blood.contacts.params.cutoff))
    sim.run(100)
    assert sum(_wrong_side(sim, plasma, cytosol, cells)) > 20


def test_blood_steps_the_same_on_any_number_of_threads():
    """Contacts and bounce gather per vertex or particle, and sum shared entries in one launch: bit for bit."""
    runs = []
    for threads in (1, 2):
        sim, blood = _blood(seed=2, threads=threads)
        sim.run(15)
        runs.append(sim.state.x.numpy().copy())
        assert sim.threads == threads
    np.testing.assert_array_equal(runs[0], runs[1])
