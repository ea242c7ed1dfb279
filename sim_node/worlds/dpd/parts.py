"""The named parts a DPD ``Simulation`` is assembled from, in the manner of Mirheo's Python interface.

Particle sets (``Solvent``, ``FrozenParticles``, ``RigidBodies`` such as the ABF, ``BondedSet`` such as
``membrane.Membranes``), pair interactions (``DPD``, one per pair of sets) and others (``ForcePart`` such as
``contacts.MembraneContacts``), walls (``SDFWall``: frozen particles and bounce-back), body forces
(``ConstantForce``, ``ReversePoiseuilleForce``, ``PressureGradientForce``), the integrator (``VelocityVerlet``)
and the per-step actuator ``MagneticTorque``. Each is plain host data the engine turns into device tables when it
builds (``simulation.Simulation``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from abf_ros.errors import ConfigError, FlowError, GeometryError, check_range
from abf_ros.field import RotatingField, rotation_from_x
from abf_ros.frames import matrix_from_quaternion
from abf_ros.geometry.grid import Grid, trilinear
from abf_ros.geometry.world import CapillaryFlow
from sim_node.worlds.dpd import kernels as K
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem

if TYPE_CHECKING:
    from sim_node.worlds.dpd.simulation import Simulation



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


def maxwell_velocities(n: int, kBT: float, mass: float, rng: np.random.Generator) -> np.ndarray:
    """Velocities (n, 3) from the Maxwell-Boltzmann distribution at ``kBT``, less their mean (no net momentum)."""
    v = rng.normal(0.0, math.sqrt(kBT / mass), size=(n, 3))
    v -= v.mean(axis=0) if n else 0.0
    return v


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

    def stable_step(self, sim: Simulation, safety: float) -> float:
        """The largest time step that integrates this set's own forces stably, with ``safety`` on the stability
        limit, and accurately (``MultiRateVerlet``)."""
        raise NotImplementedError

    def substep_stages(self, sim: Simulation, substeps: int, lam: float) -> list[list[Callable[[], None]]]:
        """The recorded launches that move this set through one DPD step in ``substeps`` inner steps, taking the
        pair and body forces from ``sim.f`` (``MultiRateVerlet``); they leave in ``sim.f`` what makes
        ``Simulation.velocities`` give the velocity at the slow force's evaluation, as for the other sets."""
        raise NotImplementedError


class ForcePart:
    """A named interaction beyond the pair table (``contacts.MembraneContacts``): launches the simulation adds after
    the bonded forces, and after the integration (bounce-backs), built once the particle arrays exist."""

    name: str

    def build(self, sim: Simulation) -> None:
        raise NotImplementedError

    def force_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        """Launches that add forces to ``sim.state.f``, as groups run in sequence."""
        raise NotImplementedError

    def after_integration_stages(self, sim: Simulation) -> list[list[Callable[[], None]]]:
        """Launches run after the particles (and bodies) have moved; none by default."""
        return []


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
    """Acceleration (f - grad p) / rho from a Stokes solution (``CapillaryFlow.pressure`` and the uniform driving
    force density f, ``meta["body_force"]``, which a periodic pressure needs), scaled so that the DPD flow
    reaches ``mean_inlet_velocity`` (DPD units) where the Stokes flow has its unit inlet velocity.

    The Stokes pressure is taken in units of eta U_in / L (L: the flow grid's length unit), so in DPD units the
    force per unit mass is (f - grad p) eta U / (s^2 rho_m), with U the DPD inlet speed and s = ``grid_unit_length``
    DPD lengths per flow length unit; the field is sampled on the flow grid scaled by s."""

    mode = 3

    def __init__(self, flow: CapillaryFlow, params: DPDParams, mean_inlet_velocity: float,
                 grid_unit_length: float = 1.0) -> None:
        if flow.pressure is None:
            raise FlowError("flow has no pressure; use ConstantForce for analytic flows")
        g = flow.grid
        s = check_range("grid_unit_length", grid_unit_length, 0.0, None, lo_open=True)
        grads = np.gradient(flow.pressure.astype(float), g.spacing)
        # the solver's driving force density: the periodic pressure alone has no net push around the seam
        acc = np.asarray(flow.meta.get("body_force", (0.0, 0.0, 0.0)), dtype=float) - np.stack(grads, axis=-1)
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


class MultiRateVerlet(VelocityVerlet):
    """Velocity-Verlet of a ``BondedSet`` whose own (stiff) forces are advanced with ``substeps`` inner steps of
    dt / n per DPD step (RESPA, Tuckerman et al. 1992): the pair and body forces kick once per DPD step, the
    bonded forces, their viscosity and noise every sub-step. The published membrane moduli and viscosity need an
    inner step ~1000x below DPD's. ``substeps`` None: the smallest n whose inner step is at most ``safety`` of
    the set's stability limit at its initial shape and within its accuracy bound (``BondedSet.stable_step``)."""

    def __init__(self, name: str, substeps: int | None = None, safety: float = 0.5,
                 forcing: ConstantForce | ReversePoiseuilleForce | PressureGradientForce | None = None,
                 lam: float = 0.5) -> None:
        super().__init__(name, forcing, lam)
        if substeps is not None and (not isinstance(substeps, (int, np.integer)) or substeps < 1):
            raise ConfigError("substeps", substeps, "None (from the stability limit) or an integer >= 1")
        self.substeps = None if substeps is None else int(substeps)
        self.safety = check_range("safety", safety, 0.0, 1.0, lo_open=True)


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
