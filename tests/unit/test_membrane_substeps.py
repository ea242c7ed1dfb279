"""Multi-rate (RESPA) membranes: the published moduli and viscosity at the DPD step through sub-steps chosen from
the stiffest elastic mode, the exact viscosity sweep's fluctuation-dissipation, and the coupling to a solvent."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from sim_node.worlds.dpd.membrane import VISCOUS_STEP_RATIO, Membranes, edge_colours
from sim_node.worlds.dpd.parts import DPD, Domain, MultiRateVerlet, Solvent, VelocityVerlet, uniform_positions
from sim_node.worlds.dpd.rbc_mesh import rbc_mesh
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem, RBCParameters, rbc_sim_params

SOFT = rbc_sim_params(RBCParameters(), DPDUnitSystem())
SOFT = replace(SOFT, mu=10.0, k_alpha=10.0, kappa_b=0.0, k_area=0.0, k_volume=0.0, gamma_c=5.0, area=135.0,
               volume=94.0)


def _cell(integrator, params=SOFT, kBT: float = 1.0, dt: float = 0.01, velocities=None, seed: int = 3,
          vertices: int = 42, mass: float = 1.0) -> tuple[Simulation, Membranes]:
    mesh = rbc_mesh(vertices)
    sim = Simulation(Domain((20.0, 20.0, 20.0)), dt=dt, device="cpu", seed=seed)
    v = np.zeros_like(mesh.vertices) if velocities is None else velocities
    cells = sim.register(Membranes("rbc", mesh, params, centers=[(10.0, 10.0, 10.0)], kBT=kBT, velocities=v,
                                   mass=mass))
    sim.set_integrator(integrator, cells)
    return sim, cells


def test_published_cell_is_stable_at_the_dpd_step():
    """Published moduli, penalties and eta_m (1 um per r_c, 5 ms per DPD time) at dt = 0.005 with k_B T: the
    explicit step limit of the viscosity alone is 6.7e-6 (measured: 5e-6 stable, 1e-5 blows up at 162
    vertices). Sub-steps: at unit vertex mass the viscous accuracy bound (gamma_c h / m <= 0.25) sets n = 919;
    at m = 100 (overdamped all the same: m / gamma_c = 2e-3) the elastic bound, n = 18, which runs here."""
    p = rbc_sim_params(RBCParameters(), DPDUnitSystem())
    sim, cells = _cell(MultiRateVerlet("mr"), params=p, dt=0.005)
    sim.build()
    assert sim.substeps[cells.kind] == int(np.ceil(0.005 * p.gamma_c / VISCOUS_STEP_RATIO))
    sim, cells = _cell(MultiRateVerlet("mr"), params=p, dt=0.005, mass=100.0)
    sim.build()
    n = sim.substeps[cells.kind]
    omega = cells.model.stiffest_frequency(cells.positions, sim.domain.box, cells.mass)
    assert n == int(np.ceil(0.005 / min(0.5 * 2.0 / omega, VISCOUS_STEP_RATIO * 100.0 / p.gamma_c)))
    assert 10 < n < 100
    temps = []
    for _ in range(8):
        sim.run(25)
        v = sim.velocities(cells)
        temps.append(100.0 * np.mean(np.sum((v - v.mean(axis=0)) ** 2, axis=1)) / 3.0)
    x = sim.positions(cells)
    assert np.isfinite(x).all()
    e = cells.energy(sim)
    assert e["area_value"][0] == pytest.approx(p.area, rel=2e-3)
    assert e["volume_value"][0] == pytest.approx(p.volume, rel=2e-3)
    assert np.mean(temps[2:]) == pytest.approx(1.0, rel=0.2)  # the edges' noise holds k_B T; no blow-up


def test_one_substep_without_viscosity_is_velocity_verlet():
    rng = np.random.default_rng(7)
    v0 = rng.normal(size=(42, 3))
    quiet = replace(SOFT, gamma_c=0.0)
    a, ca = _cell(VelocityVerlet("vv"), params=quiet, kBT=0.0, velocities=v0)
    b, cb = _cell(MultiRateVerlet("mr", substeps=1), params=quiet, kBT=0.0, velocities=v0)
    a.run(50)
    b.run(50)
    assert np.allclose(b.positions(cb), a.positions(ca), atol=1e-4)
    assert np.allclose(b.velocities(cb), a.velocities(ca), atol=1e-3)


def test_substeps_conserve_energy_better_than_one_step():
    """Without viscosity the inner steps integrate the elastic forces: the energy's spread over 100 steps falls
    as h^2 (measured 0.356, 0.084, 0.019 at 1, 2, 4 sub-steps of dt = 0.05)."""
    rng = np.random.default_rng(8)
    v0 = 0.3 * rng.normal(size=(42, 3))
    quiet = replace(SOFT, gamma_c=0.0)

    def drift(n: int) -> float:
        sim, cells = _cell(MultiRateVerlet("mr", substeps=n), params=quiet, kBT=0.0, velocities=v0, dt=0.05)
        energies = []
        for _ in range(10):
            sim.run(9)
            u = sum(float(e[0]) for k, e in cells.energy(sim).items() if not k.endswith("_value"))
            sim.run(1)  # velocities() is v at the last force evaluation, the positions u was taken at
            energies.append(0.5 * np.sum(sim.velocities(cells) ** 2) + u)
        return float(np.ptp(energies))

    coarse, fine = drift(1), drift(4)
    assert fine < 0.15 * coarse


def test_viscosity_sweep_holds_the_vertices_at_kbt():
    """The sweep solves each edge's Ornstein-Uhlenbeck velocity difference exactly: from rest it heats the
    3 nv - 6 internal degrees of freedom to k_B T, and keeps the momentum at zero."""
    sim, cells = _cell(MultiRateVerlet("mr", substeps=4))
    sim.run(300)
    temps, momenta = [], []
    for _ in range(40):
        sim.run(25)
        v = sim.velocities(cells)
        temps.append(np.mean(np.sum(v**2, axis=1)) / 3.0)
        momenta.append(np.abs(v.sum(axis=0)).max())
    n = cells.count
    assert np.mean(temps) == pytest.approx((3 * n - 6) / (3 * n), rel=0.08)
    assert max(momenta) < 1e-3


def test_edge_colours_never_share_a_vertex():
    mesh = rbc_mesh(162)
    colour = edge_colours(mesh.edges, mesh.num_vertices)
    assert colour.max() + 1 <= 9
    for c in range(colour.max() + 1):
        ends = mesh.edges[colour == c].reshape(-1)
        assert len(np.unique(ends)) == len(ends)


def test_a_substepped_cell_in_solvent_conserves_momentum_and_resumes_bit_for_bit():
    """The solvent's pair forces reach the vertices as the slow force: momentum is exchanged, not made."""
    params = DPDParams()

    def make() -> tuple[Simulation, Membranes, Solvent]:
        sim = Simulation(Domain((16.0, 16.0, 16.0)), dt=0.005, device="cpu", seed=5)
        rng = np.random.default_rng(2)
        solvent = sim.register(Solvent("plasma", uniform_positions(sim.domain, 3.0, rng)))
        mesh = rbc_mesh(42)
        cells = sim.register(Membranes("rbc", mesh, SOFT, centers=[(8.0, 8.0, 8.0)]))
        dpd = DPD("dpd", params)
        sim.set_interaction(dpd, solvent, solvent)
        sim.set_interaction(dpd, solvent, cells)
        sim.set_integrator(VelocityVerlet("vv"), solvent)
        sim.set_integrator(MultiRateVerlet("mr", substeps=3), cells)
        return sim, cells, solvent

    sim, cells, solvent = make()

    def momentum() -> np.ndarray:
        return sim.velocities(solvent).sum(axis=0) + sim.velocities(cells).sum(axis=0)

    sim.run(1)
    p0, cell0 = momentum(), sim.velocities(cells).sum(axis=0)
    sim.run(20)
    state = {k: v.copy() for k, v in sim.save_state().items()}
    assert np.abs(momentum() - p0).max() < 1e-2  # float32 sums of ~12k unit velocities
    assert np.abs(sim.velocities(cells).sum(axis=0) - cell0).max() > 0.1  # the solvent pushed the cell
    sim.run(10)
    again, _, _ = make()
    again.load_state(state)
    again.run(10)
    assert np.array_equal(again.state.x.numpy(), sim.state.x.numpy())


def test_multirate_needs_a_bonded_set_and_a_positive_count():
    sim = Simulation(Domain((8.0, 8.0, 8.0)), dt=0.01, device="cpu")
    s = sim.register(Solvent("s", np.zeros((4, 3))))
    with pytest.raises(ConfigError, match="BondedSet"):
        sim.set_integrator(MultiRateVerlet("mr"), s)
    with pytest.raises(ConfigError, match="substeps"):
        MultiRateVerlet("mr", substeps=0)
