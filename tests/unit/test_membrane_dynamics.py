"""Membranes in the Simulation: the edges' viscosity and its random force (fluctuation-dissipation), velocity-
Verlet with checkpoints, and the relaxed shape of the model against the Evans-Fung profile."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from abf_ros.errors import ConfigError, GeometryError
from sim_node.worlds.dpd.membrane import MembraneModel, Membranes, relax, run
from sim_node.worlds.dpd.parts import Domain, VelocityVerlet
from sim_node.worlds.dpd.rbc_mesh import RBC_DIAMETER_UM, evans_fung_height, rbc_mesh
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.units import DPDUnitSystem, MembraneSimParams, RBCParameters, rbc_sim_params

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
#: A soft cell for short dynamics at dt = 0.01 (unit masses): Lim holds the shape, gamma_c dt / m = 0.05.
SOFT = MembraneSimParams(mu=10.0, k_alpha=10.0, kappa_b=0.0, a3=-2.0, a4=8.0, b1=0.7, b2=1.84, k_area=0.0,
                         k_local=0.0, k_volume=0.0, area=135.0, volume=94.0, k_ade=0.0, ade_target=0.0, gamma_c=5.0)


def _cell_sim(device: str, kBT: float, params: MembraneSimParams = SOFT, seed: int = 3,
              velocities: np.ndarray | None = None) -> tuple[Simulation, Membranes]:
    mesh = rbc_mesh(42)
    sim = Simulation(Domain((20.0, 20.0, 20.0)), dt=0.01, device=device, seed=seed)
    cells = sim.register(Membranes("rbc", mesh.scaled(1.0), params, centers=[(10.0, 10.0, 10.0)], kBT=kBT,
                                   velocities=np.zeros_like(mesh.vertices) if velocities is None else velocities))
    sim.set_integrator(VelocityVerlet("vv"), cells)
    return sim, cells


@pytest.mark.parametrize("device", DEVICES)
def test_edge_viscosity_is_the_papers_pair_dissipation(device):
    mesh = rbc_mesh(42)
    n = mesh.num_vertices
    rng = np.random.default_rng(4)
    x = mesh.vertices + 20.0
    v = rng.normal(size=(n, 3))
    gamma = 7.0
    model = MembraneModel(mesh, 1, np.arange(n), replace(SOFT, mu=0.0, k_alpha=0.0, gamma_c=gamma), 0.0, device)
    f = wp.zeros(n, dtype=wp.vec3, device=device)
    run(model.force_stages(wp.array(x.astype(np.float32), dtype=wp.vec3, device=device),
                           wp.array(v.astype(np.float32), dtype=wp.vec3, device=device),
                           wp.array(np.arange(n, dtype=np.int32), device=device), f, wp.vec3(40.0, 40.0, 40.0),
                           wp.zeros(1, dtype=wp.int32, device=device), 0, 0.01))
    want = np.zeros((n, 3))
    for i, j in mesh.edges:
        e = (x[i] - x[j]) / np.linalg.norm(x[i] - x[j])
        fij = -gamma * np.dot(v[i] - v[j], e) * e
        want[i] += fij
        want[j] -= fij
    assert np.allclose(f.numpy(), want, atol=1e-4 * np.abs(want).max())


@pytest.mark.parametrize("device", DEVICES)
def test_edge_noise_and_dissipation_hold_the_vertices_at_kbt(device):
    """From rest, the edges' random and dissipative pair heat the 3 nv - 6 internal degrees of freedom (a closed
    triangulation is rigid: they are all coupled) to k_B T; the pairs keep momentum at zero."""
    sim, cells = _cell_sim(device, kBT=1.0)
    sim.run(500)  # many m / gamma_c = 0.2 relaxation times
    temps, momenta = [], []
    for _ in range(40):
        sim.run(50)
        v = sim.velocities(cells)
        temps.append(np.mean(np.sum(v**2, axis=1)) / 3.0)
        momenta.append(np.abs(v.sum(axis=0)).max())
    n = cells.count
    assert np.mean(temps) == pytest.approx((3 * n - 6) / (3 * n), rel=0.08)
    assert max(momenta) < 1e-3


def test_without_noise_the_viscosity_only_dissipates():
    rng = np.random.default_rng(5)
    v0 = rng.normal(size=(42, 3))
    v0 -= v0.mean(axis=0)
    sim, cells = _cell_sim("cpu", kBT=0.0, velocities=v0)
    sim.run(1)
    e = [np.sum(sim.velocities(cells) ** 2)]
    for _ in range(5):
        sim.run(40)
        e.append(np.sum(sim.velocities(cells) ** 2))
    assert all(b < a for a, b in zip(e, e[1:], strict=False))  # (rotation is kept: central pairs, no torque)
    assert e[-1] < 0.5 * e[0]


def test_membranes_resume_from_a_checkpoint_bit_for_bit():
    sim, _ = _cell_sim("cpu", kBT=1.0)
    sim.run(100)
    state = {k: v.copy() for k, v in sim.save_state().items()}  # on the CPU, views of the live arrays
    sim.run(100)
    again, _ = _cell_sim("cpu", kBT=1.0)
    again.load_state(state)
    again.run(100)
    assert np.array_equal(again.state.x.numpy(), sim.state.x.numpy())


def test_a_cell_needs_a_box_twice_its_size_and_an_integrator():
    sim = Simulation(Domain((12.0, 12.0, 12.0)), dt=0.01, device="cpu")
    cells = sim.register(Membranes("rbc", rbc_mesh(42), SOFT, centers=[(6.0, 6.0, 6.0)]))
    sim.set_integrator(VelocityVerlet("vv"), cells)
    with pytest.raises(GeometryError, match="extent"):
        sim.run(1)
    sim = Simulation(Domain((20.0, 20.0, 20.0)), dt=0.01, device="cpu")
    sim.register(Membranes("rbc", rbc_mesh(42), SOFT, centers=[(10.0, 10.0, 10.0)]))
    with pytest.raises(ConfigError, match="integrator"):
        sim.run(1)


def test_relaxed_cell_from_the_stress_free_spheroid_is_the_evans_fung_cell():
    """The published moduli (1 um per r_c), deflated from the v = 0.95 spheroid to V0 = 94 um^3 at A0 = 135 um^2:
    the equilibrium is biconcave, its height profile within 2% of D0 (rms) of Evans-Fung's, 1.2% measured at 162
    vertices. The penalties are 1/100 of the published (they only hold A and V, here within 0.01%) so that FIRE's
    stiffest mode allows its step."""
    mesh = rbc_mesh(162)
    p = rbc_sim_params(RBCParameters(), DPDUnitSystem())
    p = replace(p, k_area=0.01 * p.k_area, k_volume=0.01 * p.k_volume)
    model = MembraneModel(mesh, 1, np.arange(mesh.num_vertices), p, 0.0, "cpu")
    x, _ = relax(model, mesh.stress_free + 20.0, (40.0, 40.0, 40.0), max_steps=30000, dt_max=2e-3)
    x -= x.mean(axis=0)
    axis = np.linalg.eigh(np.cov(x.T))[1][:, 0]  # the thin direction
    z = x @ axis
    rho = np.linalg.norm(x - np.outer(z, axis), axis=1)
    err = np.abs(z) - evans_fung_height(rho)
    assert np.sqrt(np.mean(err**2)) < 0.02 * RBC_DIAMETER_UM
    assert 2 * rho.max() == pytest.approx(RBC_DIAMETER_UM, rel=0.02)
    centre = np.abs(z[rho < 0.5]).mean()
    assert centre < 0.5 * np.abs(z).max()  # dimpled: the spheroid started at 0.9 of its maximum there
