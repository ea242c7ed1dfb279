"""Contacts of red blood cell membranes as a named part of the DPD ``Simulation``: the repulsion that keeps cells
apart from each other, from the wall and from the ABF (``contact_kernels``).

    cells = sim.register(Membranes.from_rbc("rbc", rbc, units, centers, vertices=162))
    sim.register_forces(MembraneContacts("contacts", cells))

The vertices of all cells are binned into a cell list of their own every step (cells of edge >= the cutoff, the
engine's key, sort and gather kernels on the vertex positions), so a vertex meets only the few vertices near it.
The default range is the mesh's mean edge length: a vertex of one cell then cannot slip between three vertices
of another's triangle, which a range well below the edge would let it do.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import warp as wp

from abf_ros.errors import ConfigError, GeometryError, check_range
from sim_node.worlds.dpd import contact_kernels as CK
from sim_node.worlds.dpd import kernels as K
from sim_node.worlds.dpd.membrane import Membranes, run
from sim_node.worlds.dpd.parts import ForcePart, ParticleSet
from sim_node.worlds.dpd.rbc_mesh import RBCMesh
from sim_node.worlds.dpd.simulation import Simulation

#: 2^(1/6): the WCA cutoff in units of sigma.
WCA_CUT = 2.0 ** (1.0 / 6.0)


def contact_params(epsilon: float, cutoff: float, max_force: float) -> CK.ContactParams:
    """The kernels' struct: sigma = cutoff / 2^(1/6), and d_cap where the WCA force reaches ``max_force``."""
    p = CK.ContactParams()
    p.epsilon = check_range("epsilon", epsilon, 0.0, None, lo_open=True)
    p.cutoff = check_range("cutoff", cutoff, 0.0, None, lo_open=True)
    p.sigma = cutoff / WCA_CUT
    check_range("max_force", max_force, 0.0, None, lo_open=True)

    def force(d: float) -> float:
        s6 = (p.sigma / d) ** 6
        return 24.0 * epsilon * (2.0 * s6 * s6 - s6) / d

    lo, hi = 1e-3 * p.sigma, cutoff  # force decreases from huge to 0 on (lo, cutoff)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if force(mid) > max_force else (lo, mid)
    p.d_cap = hi
    s6 = (p.sigma / hi) ** 6
    p.u_cap = 4.0 * epsilon * (s6 * s6 - s6) + epsilon
    p.f_cap = force(hi)
    return p


def edge_lengths(mesh: RBCMesh) -> np.ndarray:
    """The lengths of the mesh's edges at its (resting) vertices."""
    return np.linalg.norm(mesh.vertices[mesh.edges[:, 0]] - mesh.vertices[mesh.edges[:, 1]], axis=1)


def mean_edge_length(mesh: RBCMesh) -> float:
    return float(edge_lengths(mesh).mean())


class MembraneContacts(ForcePart):
    """Repulsion of the vertices of ``cells`` from other cells' vertices, from the simulation's wall (``walls``)
    and from its rigid bodies (``bodies``): the capped WCA potential of ``contact_kernels`` with strength
    ``epsilon`` (k_B T), range ``cutoff`` (default: the mesh's mean edge length) and force cap ``max_force``."""

    def __init__(self, name: str, cells: Membranes, epsilon: float = 1.0, cutoff: float | None = None,
                 max_force: float = 50.0, walls: bool = True, bodies: bool = True) -> None:
        self.name = name
        self.cells = cells
        self.params = contact_params(epsilon, mean_edge_length(cells.mesh) if cutoff is None else cutoff, max_force)
        self.walls = bool(walls)
        self.bodies = bool(bodies)
        self.reach = self.params.cutoff
        """The vertex grid's cells are at least this long: the farthest vertex a kernel looks for."""

    def build(self, sim: Simulation) -> None:
        if self.cells.kind < 0 or self.cells.model is None:
            raise ConfigError("cells", self.cells.name, "a Membranes set registered in the same simulation")
        dev = sim.device
        nm = self.cells.count
        box = np.asarray(sim.domain.box)
        bins = np.floor(box / self.reach).astype(int)
        if np.any(bins < 3):
            raise GeometryError(f"{self.name}: a box of {box} holds fewer than 3 vertex cells of "
                                f"{self.reach:.3g} along some axis")
        self.lower = wp.vec3(*sim.domain.lower)
        self.ncell = wp.vec3i(*bins.tolist())
        self.cell = wp.vec3(*(box / bins).tolist())
        self.num_cells = int(np.prod(bins))
        self.xm = wp.zeros(nm, dtype=wp.vec3, device=dev)
        self.keys = wp.zeros(2 * nm, dtype=wp.int32, device=dev)
        self.order = wp.zeros(2 * nm, dtype=wp.int32, device=dev)
        self.cell_start = wp.zeros(self.num_cells + 1, dtype=wp.int32, device=dev)
        self.xs = wp.zeros(nm, dtype=wp.vec4, device=dev)  # position and the cell (of blood) it belongs to
        self.vs = wp.zeros(nm, dtype=wp.vec3, device=dev)
        self.ps = wp.zeros(nm, dtype=wp.int32, device=dev)
        self.local = wp.array(np.arange(nm, dtype=np.int32), dtype=wp.int32, device=dev)
        self.moved = wp.zeros(1, dtype=wp.int32, device=dev)
        self.energy = wp.zeros(nm, dtype=wp.float64, device=dev)

    def grid_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        """Bin the vertices at the current positions: xs, ps in cell order, cell_start per vertex cell."""
        nm = self.cells.count
        vi = self.cells.model.vertex_index
        pieces = sim._pieces
        return [pieces(CK.gather_vertices, nm, [vi, sim.state.x, self.xm]),
                pieces(K.eval_cell_keys, nm, [self.xm, self.lower, self.cell, self.ncell, self.keys, self.order]),
                [lambda: wp.utils.radix_sort_pairs(self.keys, self.order, nm)],
                pieces(K.eval_cell_starts, self.num_cells + 1, [self.keys, nm, self.cell_start]),
                pieces(K.eval_gather, nm, [self.order, self.xm, self.xm, self.xm, self.cells.model.vertex_cell,
                                           self.local, sim.model.box, math.inf, self.xs, self.vs, self.ps,
                                           self.moved], extra=lambda _p: [0])]

    def _contact_stages(self, sim: Simulation, f: wp.array) -> list[list[Callable[[], None]]]:
        m, st = sim.model, sim.state
        nm = self.cells.count
        vi = self.cells.model.vertex_index
        stages = [*self.grid_stages(sim), sim._pieces(CK.eval_vertex_contacts, nm, [
            self.xs, self.ps, self.cell_start, self.lower, m.box, self.cell, self.ncell, self.params,
            int(self.walls and sim.wall is not None), m.wall, vi, f, self.energy])]
        if self.bodies and sim.rigid is not None:
            stages.append(sim._whole(CK.eval_body_contacts, nm, [
                vi, st.x, self.params, m.num_bodies, st.body_com, st.body_quat, m.body_radius, m.body_shape, m.box,
                f, st.body_force, st.body_torque, self.energy]))
        return stages

    def force_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        return self._contact_stages(sim, sim.state.f)

    def evaluate(self, sim: Simulation) -> tuple[np.ndarray, float]:
        """(force on each vertex (nm, 3), total contact energy) at the current positions, into scratch arrays (the
        bodies' force and torque sums do get the reaction)."""
        sim.build()
        f = wp.zeros(sim.model.n, dtype=wp.vec3, device=sim.device)
        run(self._contact_stages(sim, f))
        return f.numpy()[self.cells.indices].astype(float), float(self.energy.numpy().sum())


#: Bounce candidates come from a grid of cells this long (DPD lengths) listing the triangles whose swept box,
#: widened by BOUNCE_MARGIN (more than a particle moves in a step), overlaps them; triangles are taken to stretch
#: to at most BOUNCE_STRETCH times the mesh's longest rest edge.
TRIANGLE_CELL = 1.0
BOUNCE_STRETCH = 1.5
BOUNCE_MARGIN = 0.25


class MembraneBounce(ForcePart):
    """Bounce-back of the particles of ``solvents`` from the membranes of ``contacts.cells`` (``contacts`` must
    be registered first: the bounce takes the step's starting vertex positions from it), so that plasma stays
    outside the cells and cytosol inside. Per step: each triangle's swept box, the boxes binned into a grid of
    TRIANGLE_CELL, and each particle tested against the triangles of its cell (``contact_kernels``).

    Why bounce-back: the membrane's DPD forces alone let particles through it (its vertices are sparse and the
    conservative force is soft), which mixes cytosol into plasma within a few hundred steps. Reflecting every
    particle that crosses a triangle, relative to the triangle's velocity at the crossing, is what Fedosov et al.
    (2010) and Mirheo (Alexeev et al. 2020) do for red cells; with the momentum handed to the triangle's vertices
    it conserves momentum and, with the DPD forces of the vertices, gives no slip at the membrane."""

    def __init__(self, name: str, contacts: MembraneContacts, solvents: list[ParticleSet]) -> None:
        self.name = name
        self.contacts = contacts
        self.solvents = list(solvents)
        self.widest = BOUNCE_STRETCH * float(edge_lengths(contacts.cells.mesh).max()) + 2.0 * BOUNCE_MARGIN
        """The widest swept box the triangle grid is sized for."""

    def build(self, sim: Simulation) -> None:
        if self.contacts not in sim.forces or sim.forces.index(self.contacts) > sim.forces.index(self):
            raise ConfigError("contacts", self.contacts.name, "a MembraneContacts registered before the bounce")
        for p in self.solvents:
            if p.kind < 0:
                raise ConfigError("solvents", p.name, "a registered set")
        dev = sim.device
        cells = self.contacts.cells
        bounced = np.zeros(len(sim.sets), dtype=np.int32)
        bounced[[p.kind for p in self.solvents]] = 1
        self.bounced = wp.array(bounced, dtype=wp.int32, device=dev)
        tri = cells.model.triangles.numpy()
        box = np.asarray(sim.domain.box)
        bins = np.maximum(np.floor(box / TRIANGLE_CELL).astype(int), 1)
        self.ncell = wp.vec3i(*bins.tolist())
        self.cell = wp.vec3(*(box / bins).tolist())
        self.span = int(min(math.ceil(self.widest / float(np.min(box / bins))) + 1, int(bins.max())))
        self.cell_first = wp.zeros(int(np.prod(bins)) + 1, dtype=wp.int32, device=dev)
        self.cursor = wp.zeros(int(np.prod(bins)), dtype=wp.int32, device=dev)
        self.entries = wp.zeros(len(tri) * self.span**3, dtype=wp.int32, device=dev)
        nt = len(tri)
        self.tri_centre = wp.zeros(nt, dtype=wp.vec3, device=dev)
        self.tri_half = wp.zeros(nt, dtype=wp.vec3, device=dev)
        n = sim.model.n
        self.hit_triangle = wp.full(n, -1, dtype=wp.int32, device=dev)
        self.hit_weights = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.hit_impulse = wp.zeros(n, dtype=wp.vec3, device=dev)

    def force_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        return []

    def after_integration_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        m, st, c = sim.model, sim.state, self.contacts
        cells = c.cells
        n = m.n
        tri = cells.model.triangles
        nt = tri.shape[0]
        return [sim._pieces(CK.eval_triangle_boxes, nt, [
                    st.x, c.xm, cells.model.vertex_index, tri, m.box, self.tri_centre, self.tri_half]),
                sim._whole(CK.bin_triangles, 1, [
                    nt, self.tri_centre, self.tri_half, BOUNCE_MARGIN, m.lower, self.cell, self.ncell, self.span,
                    self.cell_first, self.cursor, self.entries]),
                sim._pieces(CK.bounce_membranes, n, [
                    st.x, st.v, st.vt, m.kind, self.bounced, sim.dt, m.lower, m.box, self.cell, self.ncell,
                    self.cell_first, self.entries, c.xm, cells.model.vertex_index, tri, self.tri_centre,
                    self.tri_half, self.hit_triangle, self.hit_weights, self.hit_impulse]),
                sim._whole(CK.push_membranes, n, [
                    self.hit_triangle, self.hit_weights, self.hit_impulse, m.kind, m.kind_mass,
                    cells.model.triangles, cells.model.vertex_index, float(cells.mass), st.v, st.vt])]

    def last_hits(self) -> int:
        """Particles bounced in the last step."""
        return int(np.count_nonzero(self.hit_triangle.numpy() >= 0))
