"""Membrane contacts: the repulsion's forces are minus the gradient of its energy (cells, wall, ABF), the ABF gets
the reaction, and cells driven into each other or into a wall do not overlap it."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import GeometryError
from abf_ros.geometry.grid import Grid
from sim_node.worlds.dpd.abf import HelixShape
from sim_node.worlds.dpd.contacts import MembraneContacts
from sim_node.worlds.dpd.membrane import Membranes
from sim_node.worlds.dpd.parts import Domain, RigidBodies, SDFWall, VelocityVerlet
from sim_node.worlds.dpd.rbc_mesh import rbc_mesh, winding_numbers
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.units import MembraneSimParams

#: A soft cell for short dynamics at dt = 0.01 (unit masses), as in test_membrane_dynamics.
SOFT = MembraneSimParams(mu=10.0, k_alpha=10.0, kappa_b=0.0, a3=-2.0, a4=8.0, b1=0.7, b2=1.84, k_area=0.0,
                         k_local=0.0, k_volume=0.0, area=135.0, volume=94.0, k_ade=0.0, ade_target=0.0, gamma_c=5.0)
BOX = (24.0, 24.0, 24.0)
SMALL_ABF = HelixShape(helix_diameter=1.5, length=5.0, turns=2.0, cross_section=(0.6, 0.6), head_radius=0.0)


def _slab(half_width: float) -> SDFWall:
    """Fluid where |z - 12| < half_width: an SDF that trilinear sampling represents exactly (kinks on nodes)."""
    grid = Grid((48, 48, 48), 0.5, (0.0, 0.0, 0.0), (True, True, True))
    z = grid.points()[..., 2]
    return SDFWall("slab", grid, np.abs(z - 12.0) - half_width)


def _sim(centers, velocities=None, wall: SDFWall | None = None, abf_com=None, contacts: bool = True,
         cutoff: float | None = 1.0):
    mesh = rbc_mesh(42)
    sim = Simulation(Domain(BOX), dt=0.01, device="cpu", seed=2)
    v = None if velocities is None else np.repeat(np.asarray(velocities, float), mesh.num_vertices, axis=0)
    cells = sim.register(Membranes("rbc", mesh, SOFT, centers=centers, kBT=0.0,
                                   velocities=np.zeros((len(centers) * mesh.num_vertices, 3)) if v is None else v))
    sim.set_integrator(VelocityVerlet("vv"), cells)
    if wall is not None:
        sim.register_wall(wall, bounce=[])
    if abf_com is not None:
        sim.register(RigidBodies("abf", SMALL_ABF, np.asarray(abf_com)[None], np.array([[0.0, 0.0, 0.0, 1.0]]),
                                 10.0, np.random.default_rng(0)))
    part = sim.register_forces(MembraneContacts("contacts", cells, cutoff=cutoff)) if contacts else None
    sim.build()
    return sim, cells, part


def test_contact_forces_are_minus_the_energy_gradient():
    # two cells whose rims nearly touch, both on the slab's lower face, the ABF on the second
    sim, cells, part = _sim([(7.0, 12.0, 3.5), (15.1, 12.0, 3.5)], wall=_slab(10.0), abf_com=(15.0, 12.0, 5.7))
    rng = np.random.default_rng(1)
    x0 = sim.state.x.numpy().copy()
    x0[cells.indices] += 0.02 * rng.normal(size=(cells.count, 3))
    sim.state.x.assign(x0)
    f, e = part.evaluate(sim)
    assert e > 0.0
    active = np.flatnonzero(np.linalg.norm(f, axis=1) > 1e-3)
    assert len(active) >= 6
    h = 2e-3
    fd = np.zeros((len(active), 3))
    for r, v in enumerate(active):
        for a in range(3):
            ee = []
            for sgn in (1.0, -1.0):
                x = x0.copy()
                x[cells.indices[v], a] += sgn * h
                sim.state.x.assign(x)
                ee.append(part.evaluate(sim)[1])
            fd[r, a] = -(ee[0] - ee[1]) / (2 * h)
    assert np.abs(fd - f[active]).max() < 2e-2 * np.abs(f[active]).max()


def test_the_abf_takes_the_reaction():
    sim, cells, part = _sim([(12.0, 12.0, 12.0)], abf_com=(12.0, 12.0, 14.6), cutoff=1.0)
    sim.state.body_force.zero_()
    sim.state.body_torque.zero_()
    f, _ = part.evaluate(sim)
    total = f.sum(axis=0)
    assert np.linalg.norm(total) > 1.0  # the ABF is within reach of the cell
    assert np.allclose(sim.state.body_force.numpy()[0], -total, atol=1e-4 * np.abs(total).max())
    x = sim.positions(cells)
    com = sim.body_pose()[0][0]
    torque = np.cross(x - com, f).sum(axis=0)
    assert np.allclose(sim.state.body_torque.numpy()[0], -torque, atol=1e-3 * np.abs(torque).max())


def _closest(sim, cells) -> float:
    x = sim.positions(cells)
    n = cells.mesh.num_vertices
    d = np.linalg.norm(x[:n, None] - x[None, n:], axis=-1)
    return float(d.min())


def _inside_the_other(sim, cells) -> int:
    """Vertices of either cell inside the other (by its winding number)."""
    x = sim.positions(cells).reshape(2, -1, 3)
    tri = cells.mesh.triangles
    return int(np.sum(winding_numbers(x[0], x[1], tri) > 0.5) + np.sum(winding_numbers(x[1], x[0], tri) > 0.5))


@pytest.mark.parametrize("contacts", [True, False])
def test_cells_driven_together_do_not_overlap(contacts):
    sim, cells, part = _sim([(7.5, 12.0, 12.0), (16.5, 12.0, 12.0)], velocities=[(1.0, 0, 0), (-1.0, 0, 0)],
                            contacts=contacts, cutoff=None)
    closest, inside = [], []
    for _ in range(30):
        sim.run(10)
        closest.append(_closest(sim, cells))
        inside.append(_inside_the_other(sim, cells))
    if contacts:  # they meet (and, soft, squash each other) but stay the contact range apart
        assert min(closest) > 0.7 * part.params.sigma
        assert max(inside) == 0
    else:  # the same run without contacts passes one cell through the other
        assert min(closest) < 0.1
        assert max(inside) > 10


def test_a_cell_driven_into_the_wall_stays_out():
    wall = _slab(8.0)  # solid below z = 4
    sim, cells, part = _sim([(12.0, 12.0, 6.0)], velocities=[(0.0, 0.0, -1.0)], wall=wall,
                             cutoff=None)
    lowest = []
    for _ in range(30):
        sim.run(10)
        lowest.append(wall.sdf_at(sim.positions(cells)).max())
    assert max(lowest) < -0.5 * part.params.sigma


def test_a_box_too_small_for_the_vertex_grid_is_refused():
    with pytest.raises(GeometryError, match="vertex cells"):
        _sim([(12.0, 12.0, 12.0)], cutoff=9.0)
