"""A DPD simulation assembled from named parts, in the manner of Mirheo's Python interface.

    sim = Simulation(Domain(box=(16, 16, 16)), dt=params.dt, device="cuda:0", seed=1)
    solvent = sim.register(Solvent("solvent", uniform_positions(sim.domain, params.number_density, rng)))
    dpd = DPD("dpd", params)
    sim.set_interaction(dpd, solvent, solvent)
    sim.set_integrator(VelocityVerlet("vv", forcing=ConstantForce((0.01, 0, 0))), solvent)
    sim.register_plugin(VelocityProfile("profile", solvent, ...))
    sim.run(1000)

Parts: particle sets (``Solvent``, ``FrozenParticles``, ``RigidBodies``, ``BondedSet`` such as
``membrane.Membranes``), pair interactions (``DPD``, one per pair
of sets), walls (``SDFWall``, with frozen particles and bounce-back), integrators (``VelocityVerlet`` with an
optional body force), per-step actuators (``MagneticTorque`` on rigid bodies) and plugins with a cadence
(``VelocityProfile``, ``Trajectory``, ``Stats``). RBC membranes (``membrane.Membranes``) are a ``BondedSet``: a
particle set with a mesh (vertices are its particles) whose bonded forces are added per mesh after the pair
forces, integrated by the same velocity-Verlet. Still to come: inner/outer fluids as two ``Solvent`` sets told
apart by a per-particle tag that bounce-back on the membrane maintains; the kind tables below already let each
pair of sets have its own DPD parameters (cytosol-plasma, plasma-membrane, ...).

On CUDA the steps between plugin calls run as one captured graph, so the host launches nothing per step. On the
CPU, where Warp runs a launch on one thread, each per-particle launch is cut into particle ranges run by
``threads`` threads (``abf_ros.parallel``); those kernels only gather, so a step's result is bitwise the same for
any number of threads or ranges, and the kernels that sum into shared entries (rigid-body force and torque) stay
one launch.
The CPU also walks the cells only when a Verlet list of skin ``skin`` needs rebuilding (``kernels``), the way LAMMPS
does; the list is a function of the positions at its build, which checkpoints carry, so a resumed run continues
bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from abf_ros.errors import ConfigError, FlowError, GeometryError, check_range
from abf_ros.field import RotatingField, rotation_from_x
from abf_ros.frames import matrix_from_quaternion
from abf_ros.geometry.grid import Grid, trilinear
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.parallel import LaunchPool, resolve_threads, split_range
from sim_node.worlds.dpd import kernels as K
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem

wp.config.quiet = True

#: Below this many particles per thread, splitting a CPU launch costs more than it saves.
MIN_PARTICLES_PER_THREAD = 2048
#: Particle ranges per thread that the threads take in turn (``LaunchPool``): a thread slowed by another
#: process's load, or ranges of frozen particles that need no force, leave their share to the others.
RANGES_PER_THREAD = 4
#: Verlet-list skin on the CPU (DPD length units): about 1/3 of the 27-cell candidates, a rebuild every ~10 steps.
CPU_SKIN = 0.3


@dataclass(frozen=True)
class Domain:
    """The periodic box (DPD length units); every axis wraps. Walls carve vessels out of it."""

    box: tuple[float, float, float]
    lower: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        box = tuple(float(b) for b in self.box)
        if len(box) != 3 or not all(b > 0 and math.isfinite(b) for b in box):
            raise ConfigError("box", self.box, "three finite lengths > 0")
        object.__setattr__(self, "box", box)
        object.__setattr__(self, "lower", tuple(float(v) for v in self.lower))

    @property
    def volume(self) -> float:
        return float(np.prod(self.box))

    @classmethod
    def of_grid(cls, grid: Grid) -> Domain:
        if not all(grid.periodic):
            raise GeometryError(f"a DPD domain is periodic along every axis; the grid's periodic={grid.periodic}")
        return cls(tuple(grid.lengths.tolist()), tuple(grid.lower.tolist()))


def uniform_positions(domain: Domain, number_density: float, rng: np.random.Generator) -> np.ndarray:
    """Uniformly random positions at the given number density, shape (round(rho V), 3)."""
    n = int(round(number_density * domain.volume))
    return np.asarray(domain.lower) + rng.random((n, 3)) * np.asarray(domain.box)


# -- particle sets -------------------------------------------------------------------------------------------------


class ParticleSet:
    """A named set of particles of one mass. ``positions`` (n, 3), ``velocities`` (n, 3) or None (Maxwell)."""

    flags = 0

    def __init__(self, name: str, positions: np.ndarray, mass: float = 1.0, kBT: float = 1.0,
                 velocities: np.ndarray | None = None) -> None:
        self.name = name
        self.positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        self.mass = check_range("mass", mass, 0.0, None, lo_open=True)
        self.kBT = check_range("kBT", kBT, 0.0, None)
        self.velocities = None if velocities is None else np.asarray(velocities, dtype=float).reshape(-1, 3)
        self.kind = -1  # set by Simulation.register
        self.indices: np.ndarray = np.zeros(0, dtype=np.int64)  # positions in the simulation's arrays

    @property
    def count(self) -> int:
        return len(self.positions)


class Solvent(ParticleSet):
    """Free DPD particles: integrated, bounced from rigid surfaces (and from the wall, if registered so)."""

    flags = K.FLAG_INTEGRATED | K.FLAG_BOUNCED | K.FLAG_NEEDS_FORCE | K.FLAG_BOUNCED_RIGID


class BondedSet(ParticleSet):
    """Particles with bonded forces of their own (membranes, ``membrane.Membranes``): integrated by
    velocity-Verlet like a solvent, with forces that ``bonded_stages`` adds after the pair and body forces."""

    flags = K.FLAG_INTEGRATED | K.FLAG_BOUNCED | K.FLAG_NEEDS_FORCE

    def build_bonded(self, sim: Simulation) -> None:
        """Device tables, once the simulation's arrays (and this set's ``indices`` in them) exist."""
        raise NotImplementedError

    def bonded_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        """The recorded launches that add this set's forces to ``sim.f``, as groups run in sequence."""
        raise NotImplementedError


class FrozenParticles(ParticleSet):
    """Particles that never move (wall layers). They exert DPD forces and feel none."""

    flags = 0

    def __init__(self, name: str, positions: np.ndarray, mass: float = 1.0) -> None:
        super().__init__(name, positions, mass, kBT=0.0, velocities=np.zeros_like(np.asarray(positions)))


class RigidBodies(ParticleSet):
    """Bodies of one shape, each a set of frozen particles moving rigidly (com, quaternion xyzw).

    ``shape`` provides ``interior_points(number_density, rng)`` (body frame), ``sdf_grid()`` -> (Grid, sdf,
    negative inside the solid) and ``bounding_radius``. Mass and inertia come from the frozen particles.
    """

    flags = K.FLAG_RIGID | K.FLAG_NEEDS_FORCE

    def __init__(self, name: str, shape, coms: np.ndarray, quats: np.ndarray, number_density: float,
                 rng: np.random.Generator, mass: float = 1.0) -> None:
        self.shape = shape
        self.coms = np.asarray(coms, dtype=float).reshape(-1, 3)
        self.quats = np.asarray(quats, dtype=float).reshape(-1, 4)
        if len(self.coms) != len(self.quats) or len(self.coms) < 1:
            raise ConfigError("coms/quats", (len(self.coms), len(self.quats)), "equal numbers >= 1 of bodies")
        local = shape.interior_points(number_density, rng)
        if len(local) < 4:
            raise GeometryError(f"{name}: only {len(local)} frozen particles at density {number_density}")
        self.body_origin = local.mean(axis=0)  # the com in the shape's frame
        self.local = local - self.body_origin  # particle offsets from the com, body frame
        self.per_body = len(local)
        inertia = mass * (np.sum(self.local**2) * np.eye(3) - self.local.T @ self.local)
        self.body_mass = mass * self.per_body
        self.inertia = inertia
        world = np.concatenate([c + _rotate(q, self.local) for c, q in zip(self.coms, self.quats, strict=True)])
        super().__init__(name, world, mass, kBT=0.0, velocities=np.zeros_like(world))

    @property
    def num_bodies(self) -> int:
        return len(self.coms)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by the unit quaternion q = (x, y, z, w)."""
    return v @ matrix_from_quaternion(q).T


# -- interactions, walls, forcing, integrators ------------------------------------------------------------------


class DPD:
    """A DPD pair interaction; parameters default to ``params`` (``a`` from its compressibility)."""

    def __init__(self, name: str, params: DPDParams, a: float | None = None, gamma: float | None = None,
                 kBT: float | None = None, power: float | None = None) -> None:
        self.name = name
        self.rc = params.rc
        self.a = params.a if a is None else check_range("a", a, 0.0, 1e4)
        self.gamma = params.gamma if gamma is None else check_range("gamma", gamma, 0.0, 1e4)
        self.kBT = params.kBT if kBT is None else check_range("kBT", kBT, 0.0, 100.0)
        self.power = params.power if power is None else check_range("power", power, 0.0, 4.0, lo_open=True)

    @property
    def sigma(self) -> float:
        return math.sqrt(2.0 * self.gamma * self.kBT)


class SDFWall:
    """A wall from a periodic signed distance field on a grid: fluid where sdf < 0, solid where sdf >= 0
    (the ``CapillaryFlow`` convention). Particles that cross the zero level are bounced back."""

    def __init__(self, name: str, grid: Grid, sdf: np.ndarray) -> None:
        if not all(grid.periodic):
            raise GeometryError(f"wall {name}: the sdf grid must be periodic along every axis, got {grid.periodic}")
        self.name = name
        self.grid = grid
        self.sdf = np.ascontiguousarray(sdf, dtype=np.float32)
        if self.sdf.shape != grid.shape:
            raise GeometryError(f"wall {name}: sdf shape {self.sdf.shape} != grid shape {grid.shape}")

    @classmethod
    def from_capillary_flow(cls, flow: CapillaryFlow, name: str = "wall") -> SDFWall:
        return cls(name, flow.grid, flow.sdf)

    def sdf_at(self, x: np.ndarray) -> np.ndarray:
        return trilinear(self.grid, self.sdf, x)

    def fill(self, number_density: float, thickness: float, rng: np.random.Generator,
             domain: Domain) -> tuple[np.ndarray, FrozenParticles]:
        """Fluid positions (sdf < 0) and a layer of frozen particles (0 <= sdf < thickness) from one uniform draw,
        so the network's SDF is sampled once for both; thickness must exceed the cutoff."""
        check_range("thickness", thickness, 1.0, None, lo_open=True)
        pts = uniform_positions(domain, number_density, rng)
        s = self.sdf_at(pts)
        return pts[s < 0], FrozenParticles(f"{self.name}_particles", pts[(s >= 0) & (s < thickness)])


class ConstantForce:
    """Uniform acceleration g (DPD units): periodic Poiseuille flow in a tube or channel."""

    mode = 1

    def __init__(self, g: tuple[float, float, float]) -> None:
        self.g = np.asarray(g, dtype=float).reshape(3)


class ReversePoiseuilleForce:
    """+g in the lower half of the box along ``axis``, -g in the upper half: two counter-flowing Poiseuille
    profiles with no walls (Backer et al. 2005), the standard way to measure a particle fluid's viscosity."""

    mode = 2

    def __init__(self, g: tuple[float, float, float], axis: int) -> None:
        self.g = np.asarray(g, dtype=float).reshape(3)
        if axis not in (0, 1, 2) or self.g[axis] != 0:
            raise ConfigError("axis", axis, "0, 1 or 2, perpendicular to g")
        self.axis = axis


class PressureGradientForce:
    """Acceleration -grad p / rho from a Stokes pressure (``CapillaryFlow.pressure``), scaled so that the DPD flow
    reaches ``mean_inlet_velocity`` (DPD units) where the Stokes flow has its unit inlet velocity.

    The Stokes pressure is taken in units of eta U_in / L (L: the flow grid's length unit), so in DPD units the
    force per unit mass is -grad p * eta U / (s^2 rho_m), with U the DPD inlet speed and s = ``grid_unit_length``
    DPD lengths per flow length unit; the field is sampled on the flow grid scaled by s."""

    mode = 3

    def __init__(self, flow: CapillaryFlow, params: DPDParams, mean_inlet_velocity: float,
                 grid_unit_length: float = 1.0) -> None:
        if flow.pressure is None:
            raise FlowError("flow has no pressure; use ConstantForce for analytic flows")
        g = flow.grid
        s = check_range("grid_unit_length", grid_unit_length, 0.0, None, lo_open=True)
        grads = np.gradient(flow.pressure.astype(float), g.spacing)
        acc = -np.stack(grads, axis=-1)
        acc[flow.sdf >= 0] = 0.0
        self.grid = Grid(g.shape, g.spacing * s, tuple((g.lower * s).tolist()), g.periodic)
        self.field = acc.astype(np.float32)
        self.scale = params.viscosity * mean_inlet_velocity / (s**2 * params.mass_density)
        self.g = np.zeros(3)


class VelocityVerlet:
    """Groot-Warren modified velocity-Verlet (lam = 0.5 is the standard choice) with an optional body force."""

    def __init__(self, name: str, forcing: ConstantForce | ReversePoiseuilleForce | PressureGradientForce | None
                 = None, lam: float = 0.5) -> None:
        self.name = name
        self.forcing = forcing
        self.lam = check_range("lam", lam, 0.0, 1.0)


class MagneticTorque:
    """m x B(t) on every body of a ``RigidBodies`` set, m fixed in the body frame, B(t) from a ``RotatingField``
    command evaluated on the device at every DPD step (command times in seconds, mapped by ``units``)."""

    def __init__(self, name: str, bodies: RigidBodies, moment_body_n_m_per_t: tuple[float, float, float],
                 units: DPDUnitSystem) -> None:
        self.name = name
        self.bodies = bodies
        self.moment = np.asarray(moment_body_n_m_per_t, dtype=float).reshape(3)
        self.units = units
        self.command: RotatingField | None = None

    def packed(self, command: RotatingField | None) -> np.ndarray:
        """[B_sim, omega_sim, t0_sim, phase, R_x(p) (9)] per body (the layout ``kernels.field_at`` reads)."""
        if command is None:
            row = np.zeros(13)
        else:
            u = self.units
            row = np.concatenate([[u.to_sim_magnetic_field(command.magnitude_t), command.omega * u.time_s,
                                   u.to_sim_time(command.reference_time_s), command.phase_rad],
                                  rotation_from_x(np.asarray(command.axis)).reshape(9)])
        return np.tile(row, self.bodies.num_bodies)


# -- plugins ------------------------------------------------------------------------------------------------------


class Plugin:
    """Runs every ``every`` steps, between captured chunks of steps."""

    def __init__(self, name: str, every: int) -> None:
        if not isinstance(every, (int, np.integer)) or every < 1:
            raise ConfigError("every", every, "an integer >= 1")
        self.name = name
        self.every = int(every)

    def setup(self, sim: Simulation) -> None:
        pass

    def __call__(self, sim: Simulation) -> None:
        raise NotImplementedError


class VelocityProfile(Plugin):
    """Mean velocity along ``direction`` binned by a coordinate (``axis``) or by distance from a line through
    ``center`` along ``direction`` (``radial=True``), accumulated on the device after ``start`` steps."""

    def __init__(self, name: str, pset: ParticleSet, direction: tuple[float, float, float], lo: float, hi: float,
                 nbins: int, every: int = 10, axis: int = 0, radial: bool = False,
                 center: tuple[float, float, float] = (0.0, 0.0, 0.0), start: int = 0) -> None:
        super().__init__(name, every)
        self.pset = pset
        d = np.asarray(direction, dtype=float)
        self.direction = d / np.linalg.norm(d)
        self.lo, self.hi, self.nbins = float(lo), float(hi), int(nbins)
        self.axis, self.radial, self.center, self.start = int(axis), bool(radial), tuple(center), int(start)

    def setup(self, sim: Simulation) -> None:
        self.counts = wp.zeros(self.nbins, dtype=wp.float64, device=sim.device)
        self.sums = wp.zeros(self.nbins, dtype=wp.float64, device=sim.device)

    def __call__(self, sim: Simulation) -> None:
        if sim.step < self.start:
            return
        wp.launch(K.eval_profile, dim=sim.n, device=sim.device, inputs=[
            sim.x, sim.v, sim.kind, self.pset.kind, int(self.radial), self.axis, wp.vec3(*self.center),
            wp.vec3(*self.direction), self.lo, self.hi, self.nbins, self.counts, self.sums])

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(bin centres, mean velocity, samples per bin)."""
        c = self.counts.numpy()
        s = self.sums.numpy()
        edges = np.linspace(self.lo, self.hi, self.nbins + 1)
        return 0.5 * (edges[1:] + edges[:-1]), np.where(c > 0, s / np.maximum(c, 1), np.nan), c


class Trajectory(Plugin):
    """Records time, com (unwrapped) and quaternion (xyzw) of every body."""

    def __init__(self, name: str, bodies: RigidBodies, every: int = 50) -> None:
        super().__init__(name, every)
        self.bodies = bodies
        self.time: list[float] = []
        self.com: list[np.ndarray] = []
        self.quat: list[np.ndarray] = []

    def __call__(self, sim: Simulation) -> None:
        self.time.append(sim.time)
        self.com.append(sim.body_com.numpy().copy())
        self.quat.append(sim.body_quat.numpy().copy())


class Stats(Plugin):
    """Temperature and momentum of a set (host copies: for tests and logs, not for benchmarks)."""

    def __init__(self, name: str, pset: ParticleSet, every: int = 100) -> None:
        super().__init__(name, every)
        self.pset = pset
        self.rows: list[dict] = []

    def __call__(self, sim: Simulation) -> None:
        v = sim.velocities(self.pset)
        m = self.pset.mass
        p = m * v.sum(axis=0)
        vc = v - v.mean(axis=0)
        self.rows.append({"step": sim.step, "kBT": float(m * np.mean(np.sum(vc**2, axis=1)) / 3.0),
                          "momentum": p.tolist()})


# -- the simulation -----------------------------------------------------------------------------------------------


class Simulation:
    """Holds the parts, builds the device arrays on the first ``run`` and advances them.

    ``threads`` (CPU only): how many threads share each launch; by default as many as this process has CPUs, but
    no more than one per MIN_PARTICLES_PER_THREAD particles. ``skin`` (CPU only): the Verlet list's skin, default
    CPU_SKIN; 0 walks the cells every step as CUDA does (its list would need a host decision inside the graph),
    and so does a box shorter than 2.5 (r_c + skin) along some axis. The list takes ~100 int32 a particle.
    """

    def __init__(self, domain: Domain, dt: float, device: str | None = None, seed: int = 0,
                 graph_steps: int = 50, threads: int | None = None, skin: float | None = None) -> None:
        self.domain = domain
        self.dt = check_range("dt", dt, 0.0, 0.1, lo_open=True)
        self.device = wp.get_device(device)
        self.seed = int(seed) & 0x7FFFFFFF
        self.graph_steps = int(graph_steps)
        self._threads_arg = None if threads is None else resolve_threads(threads, 0, 1)
        self.threads = 1
        if skin is not None and self.device.is_cuda and skin != 0:
            raise ConfigError("skin", skin, "0 on CUDA (the cells are walked every step)")
        if skin is None:
            skin = CPU_SKIN if self.device.is_cpu else 0.0
        self.skin = check_range("skin", skin, 0.0, 1.0)
        self.sets: list[ParticleSet] = []
        self.interactions: dict[tuple[int, int], DPD] = {}
        self.integrators: dict[int, VelocityVerlet] = {}
        self.wall: SDFWall | None = None
        self.bounced: set[int] = set()
        self.rigid: RigidBodies | None = None
        self.bonded: list[BondedSet] = []
        self.magnetic: MagneticTorque | None = None
        self.plugins: list[Plugin] = []
        self.step = 0
        self.t0 = 0.0  # DPD time at step 0
        self._built = False
        self._graph = None
        self._capture_failed = False

    # -- assembly ---------------------------------------------------------------------------------------------
    def register(self, pset: ParticleSet) -> ParticleSet:
        self._check_open()
        if any(p.name == pset.name for p in self.sets):
            raise ConfigError("name", pset.name, "a name not yet registered")
        if isinstance(pset, RigidBodies):
            if self.rigid is not None:
                raise ConfigError("rigid", pset.name, "one RigidBodies set per simulation (it may hold many bodies)")
            self.rigid = pset
        if isinstance(pset, BondedSet):
            self.bonded.append(pset)
        pset.kind = len(self.sets)
        self.sets.append(pset)
        return pset

    def set_interaction(self, interaction: DPD, a: ParticleSet, b: ParticleSet) -> None:
        self._check_open()
        for p in (a, b):
            if p.kind < 0:
                raise ConfigError("particle set", p.name, "a registered set")
        if interaction.rc != 1.0:
            raise ConfigError("rc", interaction.rc, "1 (the cutoff is the length unit)")
        self.interactions[(a.kind, b.kind)] = interaction
        self.interactions[(b.kind, a.kind)] = interaction

    def set_integrator(self, integrator: VelocityVerlet, pset: ParticleSet) -> None:
        self._check_open()
        if not isinstance(pset, (Solvent, BondedSet)):
            raise ConfigError("particle set", pset.name,
                              "a Solvent or a BondedSet (frozen and rigid sets have their own motion)")
        self.integrators[pset.kind] = integrator

    def register_wall(self, wall: SDFWall, bounce: list[ParticleSet]) -> None:
        self._check_open()
        g = wall.grid
        if not np.allclose(g.lengths, self.domain.box) or not np.allclose(g.lower, self.domain.lower):
            raise GeometryError(f"wall grid spans {g.lower}+{g.lengths}, the domain {self.domain.lower}+"
                                f"{self.domain.box}")
        self.wall = wall
        self.bounced |= {p.kind for p in bounce}

    def register_actuator(self, actuator: MagneticTorque) -> None:
        self._check_open()
        if actuator.bodies is not self.rigid:
            raise ConfigError("bodies", actuator.bodies.name, "the registered RigidBodies set")
        self.magnetic = actuator

    def register_plugin(self, plugin: Plugin) -> Plugin:
        self.plugins.append(plugin)
        if self._built:
            plugin.setup(self)
        return plugin

    def _check_open(self) -> None:
        if self._built:
            raise ConfigError("simulation", "built", "parts registered before the first run")

    # -- build ------------------------------------------------------------------------------------------------
    def _build(self) -> None:
        if not self.sets:
            raise ConfigError("particle sets", 0, "at least one registered set")
        dev = self.device
        dom = self.domain
        ncell = np.floor(np.asarray(dom.box) / 1.0).astype(int)
        if np.any(ncell < 3):
            raise GeometryError(f"box {dom.box} needs at least 3 cutoff radii along every axis")
        bins = np.floor(np.asarray(dom.box) / (0.5 * (1.0 + self.skin))).astype(int)
        if np.any(bins < 5):  # no room for 5 cells of half the list's reach: walk cells of r_c every step
            self.skin = 0.0
        # with a list the cells serve its builds: the 5^3 around a particle's must hold every pair within its reach
        bins = bins if self.skin > 0 else ncell
        self._ncell = wp.vec3i(*bins.tolist())
        self._cell = wp.vec3(*(np.asarray(dom.box) / bins).tolist())
        self._lower = wp.vec3(*dom.lower)
        self._box = wp.vec3(*dom.box)
        rng = np.random.default_rng(self.seed + 7919)
        xs, vs, kinds, body_of, local = [], [], [], [], []
        for p in self.sets:
            x = np.asarray(dom.lower) + np.mod(p.positions - np.asarray(dom.lower), np.asarray(dom.box))
            if p.velocities is None:
                v = rng.normal(0.0, math.sqrt(p.kBT / p.mass), size=x.shape)
                v -= v.mean(axis=0) if len(v) else 0.0
            else:
                v = p.velocities
            xs.append(x)
            vs.append(v)
            kinds.append(np.full(len(x), p.kind))
            if isinstance(p, RigidBodies):
                body_of.append(np.repeat(np.arange(p.num_bodies), p.per_body))
                local.append(np.tile(p.local, (p.num_bodies, 1)))
            else:
                body_of.append(np.full(len(x), -1))
                local.append(np.zeros_like(x))
        x = np.concatenate(xs)
        # start in cell order so that the fixed-order arrays are read nearly contiguously
        c = np.clip(np.floor((x - np.asarray(dom.lower)) / (np.asarray(dom.box) / ncell)).astype(int), 0, ncell - 1)
        order = np.argsort((c[:, 2] * ncell[1] + c[:, 1]) * ncell[0] + c[:, 0], kind="stable")
        self.n = n = len(x)
        start = 0
        kinds_all = np.concatenate(kinds)
        inv = np.empty(n, dtype=np.int64)
        inv[order] = np.arange(n)
        for p in self.sets:
            p.indices = inv[start:start + p.count]
            start += p.count
        f32 = np.float32
        self.x = wp.array(x[order].astype(f32), dtype=wp.vec3, device=dev)
        v = np.concatenate(vs)[order].astype(f32)
        self.v = wp.array(v, dtype=wp.vec3, device=dev)
        self.vt = wp.array(v, dtype=wp.vec3, device=dev)
        self.f = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.kind = wp.array(kinds_all[order].astype(np.int32), dtype=wp.int32, device=dev)
        self.pid = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=dev)
        self.body_of = wp.array(np.concatenate(body_of)[order].astype(np.int32), dtype=wp.int32, device=dev)
        self.local = wp.array(np.concatenate(local)[order].astype(f32), dtype=wp.vec3, device=dev)
        # cell list buffers (radix sort needs 2n)
        self._keys = wp.zeros(2 * n, dtype=wp.int32, device=dev)
        self._order = wp.zeros(2 * n, dtype=wp.int32, device=dev)
        nc = int(np.prod(bins))
        self._ncells = nc
        self._cell_start = wp.zeros(nc + 1, dtype=wp.int32, device=dev)
        self._xs = wp.zeros(n, dtype=wp.vec4, device=dev)  # x and kind, in cell order
        self._vs = wp.zeros(n, dtype=wp.vec3, device=dev)
        self._ps = wp.zeros(n, dtype=wp.int32, device=dev)
        self._step = wp.zeros(1, dtype=wp.int32, device=dev)
        self.threads = resolve_threads(self._threads_arg, n, MIN_PARTICLES_PER_THREAD) if dev.is_cpu else 1
        self._pool = LaunchPool(self.threads)
        self._ranges = 1 if self.threads == 1 else min(RANGES_PER_THREAD * self.threads,
                                                        max(self.threads, n // (MIN_PARTICLES_PER_THREAD // 2)))
        # bounce counts: [rigid, wall (one slot per particle range)]
        self._bounces = wp.zeros(1 + self._ranges, dtype=wp.int32, device=dev)
        self._moved = wp.zeros(self._ranges, dtype=wp.int32, device=dev)  # a flag per range: rebuild the list
        if self.skin > 0:
            if n >= 2**31 // K.IMAGE_CODES:
                raise ConfigError("particles", n, f"< {2**31 // K.IMAGE_CODES} with a Verlet list (skin 0 for more)")
            self._x_build = wp.clone(self.x)
            self._count = wp.zeros(n, dtype=wp.int32, device=dev)
            self._cap = int(1.5 * n / dom.volume * 4.0 / 3.0 * math.pi * (1.0 + self.skin) ** 3) + 16
            self._neighbors = wp.zeros(n * self._cap, dtype=wp.int32, device=dev)
            codes = np.arange(27)
            images = np.stack([codes % 3 - 1, codes // 3 % 3 - 1, codes // 9 - 1], axis=1) * np.asarray(dom.box)
            self._image_shifts = wp.array(images.astype(np.float32), dtype=wp.vec3, device=dev)
            self._needs_build = True
        self._build_tables()
        self._build_forcing()
        self._build_rigid()
        for b in self.bonded:
            b.build_bonded(self)
        self._stages = self._record_step()
        self._built = True
        for p in self.plugins:
            p.setup(self)

    def _build_tables(self) -> None:
        nk = len(self.sets)
        tab = np.zeros((nk, nk, 4), dtype=np.float32)  # (a, gamma, sigma, s); s = 0: no interaction
        for (i, j), it in self.interactions.items():
            tab[i, j] = it.a, it.gamma, it.sigma, it.power
        flags = np.zeros(nk, dtype=np.int32)
        lam = 0.5
        for p in self.sets:
            fl = p.flags
            if p.kind in self.integrators:
                lam = self.integrators[p.kind].lam
            elif isinstance(p, (Solvent, BondedSet)):
                raise ConfigError("integrator", p.name, "an integrator for every Solvent and BondedSet")
            if p.kind not in self.bounced:
                fl &= ~K.FLAG_BOUNCED
            flags[p.kind] = fl
        self._lam = lam
        self._flags_np = flags
        dev = self.device
        self._nkinds = nk
        self._pair = wp.array(tab.reshape(-1, 4), dtype=wp.vec4, device=dev)
        self._kind_mass = wp.array(np.array([p.mass for p in self.sets], dtype=np.float32), dtype=float, device=dev)

    def _build_forcing(self) -> None:
        forcings = {id(it.forcing): it.forcing for it in self.integrators.values() if it.forcing is not None}
        if len(forcings) > 1:
            raise ConfigError("forcing", len(forcings), "one body force shared by all integrated sets")
        self.forcing = next(iter(forcings.values()), None)
        flags = self._flags_np.copy()
        if self.forcing is not None:
            for k, it in self.integrators.items():
                if it.forcing is not None:
                    flags[k] |= K.FLAG_DRIVEN
            if self.rigid is not None:
                flags[self.rigid.kind] |= K.FLAG_DRIVEN  # neutrally buoyant: the body feels the pressure gradient
        self._kind_flags = wp.array(flags, dtype=wp.int32, device=self.device)
        fz = self.forcing
        if isinstance(fz, PressureGradientForce):
            self._field = wp.array(fz.field, dtype=wp.vec3, device=self.device)
            g = fz.grid
            self._field_args = (wp.vec3(*g.lower), float(g.spacing), wp.vec3i(*g.shape),
                                wp.vec3i(*(int(p) for p in g.periodic)), float(fz.scale))
        else:
            self._field = wp.zeros((2, 2, 2), dtype=wp.vec3, device=self.device)
            self._field_args = (wp.vec3(0.0, 0.0, 0.0), 1.0, wp.vec3i(2, 2, 2), wp.vec3i(1, 1, 1), 0.0)
        if self.wall is not None:
            g = self.wall.grid
            self._wall_sdf = wp.array(self.wall.sdf, dtype=float, device=self.device)
            self._wall_args = (wp.vec3(*g.lower), float(g.spacing), wp.vec3i(*g.shape), wp.vec3i(1, 1, 1))
        else:
            self._wall_sdf = wp.zeros((2, 2, 2), dtype=float, device=self.device)
            self._wall_args = (wp.vec3(0.0, 0.0, 0.0), 1.0, wp.vec3i(2, 2, 2), wp.vec3i(1, 1, 1))

    def _build_rigid(self) -> None:
        dev = self.device
        rb = self.rigid
        nb = 0 if rb is None else rb.num_bodies
        self.num_bodies = nb
        nb1 = max(nb, 1)
        z3 = np.zeros((nb1, 3))
        self.body_com = wp.array(z3 if rb is None else rb.coms, dtype=wp.vec3d, device=dev)
        q0 = np.tile([0.0, 0.0, 0.0, 1.0], (nb1, 1)) if rb is None else rb.quats / np.linalg.norm(
            rb.quats, axis=1, keepdims=True)
        self.body_quat = wp.array(q0, dtype=wp.quatd, device=dev)
        self.body_vel = wp.array(z3, dtype=wp.vec3d, device=dev)
        self.body_angmom = wp.array(z3, dtype=wp.vec3d, device=dev)
        self.body_omega = wp.array(z3, dtype=wp.vec3d, device=dev)
        self.body_force = wp.array(z3, dtype=wp.vec3d, device=dev)
        self.body_torque = wp.array(z3, dtype=wp.vec3d, device=dev)
        self.body_magnetic_torque = wp.array(z3, dtype=wp.vec3d, device=dev)
        inv_i = np.tile(np.eye(3), (nb1, 1, 1)) if rb is None else np.tile(np.linalg.inv(rb.inertia), (nb1, 1, 1))
        self.body_inv_inertia = wp.array(inv_i, dtype=wp.mat33d, device=dev)
        self.body_mass = wp.array(np.full(nb1, 1.0 if rb is None else rb.body_mass), dtype=wp.float64, device=dev)
        mom = np.zeros((nb1, 3)) if self.magnetic is None else np.tile(self.magnetic.moment, (nb1, 1))
        self.body_moment = wp.array(mom, dtype=wp.vec3d, device=dev)
        self._field_cmd = wp.zeros(13 * nb1, dtype=wp.float64, device=dev)
        if rb is not None:
            grid, sdf = rb.shape.sdf_grid()
            # the body-frame sdf is sampled at offsets from the com: shift its origin by the com's position
            self._body_sdf = wp.array(np.ascontiguousarray(sdf, dtype=np.float32), dtype=float, device=dev)
            self._body_sdf_args = (wp.vec3(*(grid.lower - rb.body_origin)), float(grid.spacing),
                                   wp.vec3i(*grid.shape))
            self._body_radius = wp.array(np.full(nb1, rb.shape.bounding_radius + np.linalg.norm(rb.body_origin)
                                                 + 0.5), dtype=float, device=dev)

    # -- stepping ---------------------------------------------------------------------------------------------
    def _pieces(self, kernel, dim: int, inputs: list, extra: Callable[[int], list] | None = None
                ) -> list[Callable[[], None]]:
        """Recorded launches of ``kernel`` over [0, dim) cut into the step's ranges (the kernel's first argument is
        its range's start); ``extra(piece)`` appends per-piece arguments."""
        return [wp.launch(kernel, dim=b - a, device=self.device, record_cmd=True,
                          inputs=[a, *inputs, *(extra(p) if extra else [])]).launch
                for p, (a, b) in enumerate(split_range(dim, self._ranges)) if b > a]

    def _whole(self, kernel, dim: int, inputs: list) -> list[Callable[[], None]]:
        return [wp.launch(kernel, dim=dim, device=self.device, inputs=inputs, record_cmd=True).launch]

    def _record_step(self) -> list[list[Callable[[], None]]]:
        """One step as groups of launches run in sequence, a group's launches concurrently. Recorded once: what
        changes between steps lives in device arrays (the step counter, the field command); ``t0`` re-records.
        With a Verlet list, the step's gather and the list's build are ``_gather`` and ``_build_list`` (run by
        ``_launch_step``) and the returned groups start at the pair forces."""
        n = self.n
        pieces, whole = self._pieces, self._whole
        listed = self.skin > 0
        x_ref = self._x_build if listed else self.x
        bin_cells = [
            pieces(K.eval_cell_keys, n, [x_ref, self._lower, self._cell, self._ncell, self._keys, self._order]),
            [lambda: wp.utils.radix_sort_pairs(self._keys, self._order, n)],
            pieces(K.eval_cell_starts, self._ncells + 1, [self._keys, n, self._cell_start])]
        moved2 = (0.5 * self.skin) ** 2 if listed else math.inf

        def gather(x: wp.array) -> list[Callable[[], None]]:
            return pieces(K.eval_gather, n, [self._order, x, x_ref, self.vt, self.kind, self.pid, self._box, moved2,
                                             self._xs, self._vs, self._ps, self._moved], extra=lambda p: [p])

        forces = [self._xs, self._vs, self._ps, self._order]
        tables = [self._nkinds, self._pair, self._kind_flags, 1.0, self._step, self.seed, 1.0 / math.sqrt(self.dt)]
        if listed:  # the list from the build's positions (as saved in checkpoints), the forces from the current
            self._gather = [gather(self.x)]
            self._build_list = [*bin_cells, gather(x_ref), pieces(K.eval_neighbor_list, n, [
                self._xs, self._cell_start, self._lower, self._box, self._cell, self._ncell, self._kind_flags,
                1.0 + self.skin, 2, self._cap, self._count, self._neighbors])]
            stages = [pieces(K.eval_pair_forces_listed, n, [
                *forces, self._count, self._neighbors, self._cap, self._image_shifts, *tables, self.f])]
        else:
            stages = [*bin_cells, gather(self.x), pieces(K.eval_pair_forces, n, [
                *forces, self._cell_start, self._lower, self._box, self._cell, self._ncell, *tables, 9, self.f])]
        fz = self.forcing
        if fz is not None:
            stages.append(pieces(K.eval_body_forces, n, [
                self.x, self.kind, self._kind_flags, self._kind_mass, fz.mode, wp.vec3(*fz.g), getattr(fz, "axis", 0),
                self._lower, self._box, self._field, *self._field_args, self.f]))
        for b in self.bonded:
            stages.extend(b.bonded_stages(self))
        if self.rigid is not None:
            stages.append(whole(K.eval_rigid_reduce, n, [self.f, self.body_of, self.local, self.body_quat,
                                                         self.body_force, self.body_torque]))
            stages.append(whole(K.integrate_rigid, self.num_bodies, [
                self.body_com, self.body_quat, self.body_vel, self.body_angmom, self.body_force, self.body_torque,
                self.body_omega, self.body_inv_inertia, self.body_mass, self.body_moment, self._field_cmd,
                self._step, self.t0, self.dt, self.body_magnetic_torque]))
        stages.append(pieces(K.integrate_particles, n, [
            self.x, self.v, self.vt, self.f, self.kind, self._kind_flags, self._kind_mass, self.dt, self._lam,
            self._lower, self._box, int(self.wall is not None), self._wall_sdf, *self._wall_args, self._bounces],
            extra=lambda p: [1 + p]))
        if self.rigid is not None:
            stages.append(pieces(K.integrate_rigid_particles, n, [
                self.x, self.v, self.vt, self.body_of, self.local, self.body_com, self.body_quat, self.body_vel,
                self.body_omega, self._lower, self._box]))
            stages.append(whole(K.bounce_rigid, n, [
                self.x, self.v, self.vt, self.kind, self._kind_flags, self._kind_mass, self.num_bodies,
                self.body_com, self.body_quat, self.body_vel, self.body_omega, self._body_radius, self._body_sdf,
                *self._body_sdf_args, self.dt, self._lower, self._box, self.body_force, self.body_torque,
                self._bounces]))
        stages.append(whole(K.advance_step, 1, [self._step]))
        return stages

    def _run(self, groups: list[list[Callable[[], None]]]) -> None:
        for group in groups:
            self._pool.run(group)

    def _launch_step(self) -> None:
        if self.skin > 0:
            if self._needs_build:
                self._rebuild_list()
            self._run(self._gather)
            moved = self._moved.numpy()  # a view on the CPU
            if moved.any():
                moved[:] = 0
                wp.copy(self._x_build, self.x)
                self._rebuild_list()
                self._run(self._gather)
        self._run(self._stages)

    def _rebuild_list(self) -> None:
        """Bin and gather the build positions and list them; where a list overflows, grow all and list again."""
        self._run(self._build_list)
        most = int(self._count.numpy().max(initial=0))
        if most > self._cap:
            self._cap = int(1.2 * most) + 8
            self._neighbors = wp.zeros(self.n * self._cap, dtype=wp.int32, device=self.device)
            self._stages = self._record_step()
            self._run(self._build_list)
        self._needs_build = False

    def _run_chunk(self, k: int) -> None:
        if self.device.is_cuda and k == self.graph_steps and not self._capture_failed:
            if self._graph is None:
                try:
                    with wp.ScopedCapture(device=self.device) as cap:
                        for _ in range(k):
                            self._launch_step()
                    self._graph = cap.graph
                except Exception as e:  # noqa: BLE001 - fall back to eager launches, and say so
                    self._capture_failed = True
                    print(f"[dpd] CUDA graph capture failed ({e}); launching eagerly")
                    self._step.assign(np.array([self.step], dtype=np.int32))
                    for _ in range(k):
                        self._launch_step()
                    return
            wp.capture_launch(self._graph)
        else:
            for _ in range(k):
                self._launch_step()

    def run(self, nsteps: int) -> None:
        """Advance ``nsteps`` DPD steps, calling each plugin on its cadence."""
        if not self._built:
            self._build()
        if not isinstance(nsteps, (int, np.integer)) or nsteps < 0:
            raise ConfigError("nsteps", nsteps, "an integer >= 0")
        end = self.step + int(nsteps)
        while self.step < end:
            nxt = min([end] + [(self.step // p.every + 1) * p.every for p in self.plugins])
            k = nxt - self.step
            while k > 0:
                c = min(k, self.graph_steps)
                self._run_chunk(c)
                self.step += c
                k -= c
            for p in self.plugins:
                if self.step % p.every == 0:
                    p(self)

    def build(self) -> None:
        if not self._built:
            self._build()

    # -- queries and control ----------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        """DPD time of the current step."""
        return self.t0 + self.step * self.dt

    def positions(self, pset: ParticleSet) -> np.ndarray:
        return self.x.numpy()[pset.indices].astype(float)

    def velocities(self, pset: ParticleSet) -> np.ndarray:
        """v(t) of the set at the last force evaluation: the stored half-step velocity minus half a kick."""
        v = self.v.numpy()[pset.indices].astype(float)
        if isinstance(pset, (Solvent, BondedSet)):
            v -= 0.5 * self.dt * self.f.numpy()[pset.indices] / pset.mass
        return v

    def set_field(self, command: RotatingField | None) -> None:
        """The rotating-field command the magnetic actuator applies from now on (None: no field)."""
        if self.magnetic is None:
            raise ConfigError("magnetic actuator", None, "a registered MagneticTorque")
        self.build()
        self.magnetic.command = command
        self._field_cmd.assign(self.magnetic.packed(command))

    def bounce_counts(self) -> tuple[int, int]:
        """(wall, rigid-surface) bounce-backs since the build."""
        self.build()
        b = self._bounces.numpy()
        return int(b[1:].sum()), int(b[0])

    def body_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(com (nb, 3) unwrapped, quaternion xyzw (nb, 4)) of the rigid bodies."""
        return self.body_com.numpy()[: self.num_bodies].copy(), self.body_quat.numpy()[: self.num_bodies].copy()

    _STATE = ("x", "v", "vt", "f", "body_com", "body_quat", "body_vel", "body_angmom", "body_omega",
              "body_force", "body_torque")

    def state_dict(self) -> dict[str, np.ndarray]:
        """The state, with a Verlet list's build positions (``x_build``) from which the list is rebuilt."""
        self.build()
        d = {k: getattr(self, k).numpy() for k in self._STATE}
        if self.skin > 0:
            d["x_build"] = self._x_build.numpy()
        d["step"] = np.array([self.step], dtype=np.int64)
        d["t0"] = np.array([self.t0])
        d["n"] = np.array([self.n], dtype=np.int64)
        return d

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.build()
        if int(d["n"][0]) != self.n:
            raise ConfigError("checkpoint particles", int(d["n"][0]), f"{self.n} (the same simulation setup)")
        for k in self._STATE:
            getattr(self, k).assign(d[k])
        self.step = int(d["step"][0])
        self.t0 = float(d["t0"][0])
        self._step.assign(np.array([self.step], dtype=np.int32))
        if self.skin > 0:  # the same list as the saved run's; a checkpoint without one lists from x
            self._x_build.assign(d["x_build"] if "x_build" in d else d["x"])
            self._moved.zero_()
            self._needs_build = True
        self._stages = self._record_step()  # t0 is a launch argument
        self._graph = None
