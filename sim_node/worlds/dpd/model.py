"""The DPD engine's data, split as in NVIDIA Warp's simulator: a ``Model`` (what no step changes) and a ``State``
(what a step changes), both structure-of-arrays on the simulation's device, filled by ``Simulation.build``; and
``CellLists``, the pair search's scratch.

N is the number of particles of all sets, in the engine's fixed order (a particle's index never changes; a set's
``indices`` say where its particles are); B is the number of rigid bodies, at least 1 (one unused slot without a
``RigidBodies`` set, so that every kernel has arrays to take). A checkpoint is the ``State``: ``arrays`` and
``assign`` are its save and load.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from abf_ros.errors import ConfigError
from sim_node.worlds.dpd import kernels


class Model:
    """Parameters, topology and layout of one assembled simulation: the per-kind tables, which particle is of
    which kind and body, the frozen wall's and the bodies' SDFs, and the cell lists' grid."""

    n: int
    """N, particles of all sets (wall and body particles included)."""
    kind: wp.array
    """(N,) int32: the particle's set (index into the per-kind tables)."""
    pid: wp.array
    """(N,) int32: global id that seeds the pair-symmetric random numbers."""
    body_of: wp.array
    """(N,) int32: the rigid body a particle belongs to, -1 for none."""
    local: wp.array
    """(N,) vec3: a body particle's offset from its body's com in the body frame (0 for others)."""
    nkinds: int
    """K, the number of particle sets."""
    pair: wp.array
    """(K K,) vec4: DPD (a, gamma, sigma, s) of each pair of sets, row-major; s = 0: no interaction."""
    kind_flags: wp.array
    """(K,) int32: the ``kernels.FLAG_*`` bits of each set."""
    kind_mass: wp.array
    """(K,) float32: particle mass of each set."""
    lam: float
    """Groot-Warren lambda of the velocity-Verlet integrator."""
    lower: wp.vec3
    """Lower corner of the periodic box."""
    box: wp.vec3
    """Edge lengths of the periodic box."""
    cell: wp.vec3
    """Edge lengths of one cell of the cell lists."""
    ncell: wp.vec3i
    """Cells along each axis."""
    ncells: int
    """Cells in all."""
    wall: kernels.GriddedSDF
    """The wall's SDF on its periodic grid (a 2^3 dummy without a wall)."""
    body_force: kernels.BodyForce
    """The body force per unit mass of the driven sets (mode 0 without one)."""
    num_bodies: int
    """B's used slots: 0 without a ``RigidBodies`` set."""
    body_inv_inertia: wp.array
    """(B,) mat33d: inverse inertia tensor in the body frame."""
    body_mass: wp.array
    """(B,) float64."""
    body_moment: wp.array
    """(B,) vec3d: magnetic moment in the body frame, simulation units."""
    body_shape: kernels.GriddedSDF
    """The body shape's SDF in its frame, on a bounded grid whose origin is relative to the com (set only with a
    ``RigidBodies`` set)."""
    body_radius: wp.array
    """(B,) float32: radius around the com beyond which no particle can be inside the body."""
    image_shifts: wp.array
    """(27,) vec3: the periodic image shifts a Verlet list's entries code (CPU list only)."""


class State:
    """What one step changes; ``step`` is also the counter of the counter-based random numbers (a pair's random
    force is a hash of (seed, step, the two particle ids)), so a run restored from a ``State`` continues bit for bit.
    """

    x: wp.array
    """(N,) vec3 float32: positions, wrapped into the periodic box."""
    v: wp.array
    """(N,) vec3: half-step velocities (the leapfrog form of velocity-Verlet)."""
    vt: wp.array
    """(N,) vec3: predicted velocities, the ones the dissipative force sees."""
    f: wp.array
    """(N,) vec3: forces of the last evaluation."""
    x_build: wp.array | None
    """(N,) vec3: positions at the Verlet list's last build (CPU list only; the list is rebuilt from them)."""
    body_com: wp.array
    """(B,) vec3d: centre of mass, unwrapped."""
    body_quat: wp.array
    """(B,) quatd: orientation, xyzw."""
    body_vel: wp.array
    """(B,) vec3d: velocity of the com."""
    body_angmom: wp.array
    """(B,) vec3d: angular momentum, world frame."""
    body_omega: wp.array
    """(B,) vec3d: angular velocity, world frame."""
    body_force: wp.array
    """(B,) vec3d: force of the last evaluation."""
    body_torque: wp.array
    """(B,) vec3d: torque of the last evaluation."""
    body_magnetic_torque: wp.array
    """(B,) vec3d: m x B of the last step (a read-out; the next step recomputes it, so no checkpoint needs it)."""
    step_counter: wp.array
    """(1,) int32: ``step`` on the device, advanced by the last kernel of a step (CUDA graphs read it there)."""
    step: int
    """DPD steps since ``t0``."""
    t0: float
    """DPD time at step 0."""

    SAVED = ("x", "v", "vt", "f", "body_com", "body_quat", "body_vel", "body_angmom", "body_omega", "body_force",
             "body_torque")

    def __init__(self) -> None:
        self.step = 0
        self.t0 = 0.0
        self.x_build = None

    def arrays(self) -> dict[str, np.ndarray]:
        """The state as host arrays (on the CPU, views of the live ones), with ``x_build`` where there is a list,
        ``step``, ``t0`` and ``n``: the checkpoint."""
        d = {k: getattr(self, k).numpy() for k in self.SAVED}
        if self.x_build is not None:
            d["x_build"] = self.x_build.numpy()
        d["step"] = np.array([self.step], dtype=np.int64)
        d["t0"] = np.array([self.t0])
        d["n"] = np.array([len(self.x)], dtype=np.int64)
        return d

    def assign(self, d: dict[str, np.ndarray]) -> None:
        """Take a checkpoint of ``arrays`` (one without ``x_build`` lists from ``x``)."""
        if int(d["n"][0]) != len(self.x):
            raise ConfigError("checkpoint particles", int(d["n"][0]), f"{len(self.x)} (the same simulation setup)")
        for k in self.SAVED:
            getattr(self, k).assign(d[k])
        self.step = int(d["step"][0])
        self.t0 = float(d["t0"][0])
        self.step_counter.assign(np.array([self.step], dtype=np.int32))
        if self.x_build is not None:
            self.x_build.assign(d["x_build"] if "x_build" in d else d["x"])


class CellLists:
    """The engine's scratch for finding pairs: cell lists (every step on CUDA) and the CPU's Verlet list, all
    rebuilt from the ``State``, so no checkpoint holds them. C cells, R particle ranges (``Simulation``)."""

    keys: wp.array
    """(2N,) int32: each particle's cell (the radix sort needs 2N)."""
    order: wp.array
    """(2N,) int32: particle indices in cell order."""
    cell_start: wp.array
    """(C + 1,) int32: each cell's first slot in ``order``."""
    xs: wp.array
    """(N,) vec4: positions with the kind as 4th component, in cell order."""
    vs: wp.array
    """(N,) vec3: predicted velocities in cell order."""
    ps: wp.array
    """(N,) int32: particle ids in cell order."""
    moved: wp.array
    """(R,) int32: a flag per range, set where a particle moved skin/2 from the list's build."""
    count: wp.array
    """(N,) int32: listed candidates per particle (Verlet list only)."""
    neighbors: wp.array
    """(N cap,) int32: the listed candidates, image coded (Verlet list only)."""
    cap: int
    """Candidates a particle's list holds; grown when one overflows."""
    f_pieces: wp.array
    """(P N,) vec3: the pair forces of each of the P pieces of the listed pair-force launch, in slot order
    (Verlet list only)."""
    needs_build: bool
    """The Verlet list must be built before the next step."""
