"""Validation set-ups of the DPD world, shared by the tests (tiny, CPU), the benchmark script and the loop world.

- ``reverse_poiseuille``: viscosity from two counter-flowing Poiseuille profiles in a periodic box.
- ``tube_poiseuille``: flow in a periodic tube with frozen-particle walls and bounce-back; profile, slip, leaks.
- ``abf_swimming``: the rigid ABF in a rotating field; swimming speed along the field's rotation axis.
- ``step_out_speed`` / ``fit_step_out``: the step-out ODE model V = a w (w <= w_c), a (w - sqrt(w^2 - w_c^2)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from abf_ros.geometry.grid import Grid
from field_node.field import RotatingField
from sim_node.worlds.dpd.abf import FIG2_ABF, HelixShape
from sim_node.worlds.dpd.simulation import (
    DPD,
    ConstantForce,
    Domain,
    MagneticTorque,
    ReversePoiseuilleForce,
    RigidBodies,
    SDFWall,
    Simulation,
    Solvent,
    Trajectory,
    VelocityProfile,
    VelocityVerlet,
    quat_to_matrix,
    uniform_positions,
)
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem
from sim_node.worlds.stepout import fit_step_out as stepout_fit
from sim_node.worlds.stepout import rotation_rate

#: Magnetic moment and field of the paper's Fig. 2 validation.
FIG2_MOMENT_N_M_PER_T = 1e-14
FIG2_FIELD_T = 3e-3


@dataclass
class ViscosityResult:
    viscosity: float
    """Measured eta (DPD units)."""
    predicted: float
    """eta the unit conversion uses (``DPDParams.viscosity``)."""
    z: np.ndarray
    u: np.ndarray
    fit: np.ndarray

    @property
    def ratio(self) -> float:
        return self.viscosity / self.predicted


def reverse_poiseuille(params: DPDParams, box: tuple[float, float, float] = (10.0, 10.0, 20.0), g: float = 0.05,
                       steps: int = 4000, equilibrate: int = 1000, device: str | None = None, seed: int = 0,
                       nbins: int = 40) -> ViscosityResult:
    """Force +g e_x for z < Lz/2 and -g e_x above; u(z) = s rho g zeta (Lz/2 - zeta) / (2 eta), zeta = z mod Lz/2."""
    rng = np.random.default_rng(seed)
    sim = Simulation(Domain(box), dt=params.dt, device=device, seed=seed)
    s = sim.register(Solvent("solvent", uniform_positions(sim.domain, params.number_density, rng), params.mass,
                             params.kBT))
    sim.set_interaction(DPD("dpd", params), s, s)
    sim.set_integrator(VelocityVerlet("vv", ReversePoiseuilleForce((g, 0.0, 0.0), axis=2)), s)
    prof = sim.register_plugin(VelocityProfile("profile", s, (1, 0, 0), 0.0, box[2], nbins, every=10, axis=2,
                                               start=equilibrate))
    sim.run(equilibrate + steps)
    z, u, _ = prof.result()
    half = 0.5 * box[2]
    zeta = np.mod(z, half)
    sign = np.where(z < half, 1.0, -1.0)
    basis = sign * zeta * (half - zeta)
    coef = float(np.sum(basis * u) / np.sum(basis * basis))
    eta = params.mass_density * g / (2.0 * coef)
    return ViscosityResult(eta, params.viscosity, z, u, coef * basis)


def tube_grid(radius: float, length: float, thickness: float, spacing: float = 0.25) -> tuple[Grid, np.ndarray]:
    """A periodic box with a tube along x of the given radius, centred in y and z; sdf = r - radius."""
    side = math.ceil(2 * (radius + thickness) + 1.0)
    shape = (int(round(length / spacing)), int(round(side / spacing)), int(round(side / spacing)))
    grid = Grid(shape, spacing, (0.0, 0.0, 0.0), (True, True, True))
    p = grid.points()
    r = np.hypot(p[..., 1] - side / 2, p[..., 2] - side / 2)
    return grid, (r - radius).astype(np.float32)


@dataclass
class TubeResult:
    r: np.ndarray
    u: np.ndarray
    analytic: np.ndarray
    """rho g (R^2 - r^2) / (4 eta) with eta = ``viscosity``."""
    viscosity: float
    slip_radius: float
    """Radius where a parabola fitted to the profile vanishes (no slip: the wall radius)."""
    max_relative_error: float
    """max |u - analytic| / u_centre over bins with samples, r < R."""
    inside_wall: int
    """Solvent particles with sdf >= 0 at the end (must be 0)."""
    solvent_count: tuple[int, int]
    bounces: int


def tube_poiseuille(params: DPDParams, radius: float = 4.0, length: float = 8.0, g: float = 0.02,
                    steps: int = 3000, equilibrate: int = 1000, thickness: float = 1.5, device: str | None = None,
                    seed: int = 0, viscosity: float | None = None, nbins: int = 16) -> TubeResult:
    rng = np.random.default_rng(seed)
    grid, sdf = tube_grid(radius, length, thickness)
    dom = Domain.of_grid(grid)
    wall = SDFWall("tube", grid, sdf)
    sim = Simulation(dom, dt=params.dt, device=device, seed=seed)
    pts = uniform_positions(dom, params.number_density, rng)
    pts = pts[wall.sdf_at(pts) < 0]
    s = sim.register(Solvent("solvent", pts, params.mass, params.kBT))
    frozen = sim.register(wall.frozen_particles(params.number_density, thickness, rng, dom))
    dpd = DPD("dpd", params)
    sim.set_interaction(dpd, s, s)
    sim.set_interaction(dpd, s, frozen)
    sim.register_wall(wall, bounce=[s])
    sim.set_integrator(VelocityVerlet("vv", ConstantForce((g, 0.0, 0.0))), s)
    c = 0.5 * dom.box[1]
    prof = sim.register_plugin(VelocityProfile("profile", s, (1, 0, 0), 0.0, radius, nbins, every=10, radial=True,
                                               center=(0.0, c, c), start=equilibrate))
    sim.run(equilibrate + steps)
    r, u, cnt = prof.result()
    eta = params.viscosity if viscosity is None else viscosity
    analytic = params.mass_density * g * (radius**2 - r**2) / (4.0 * eta)
    ok = cnt > 0
    # u = A (R_s^2 - r^2): linear least squares in (1, r^2)
    m = np.vstack([np.ones(ok.sum()), -r[ok] ** 2]).T
    (b0, a1), *_ = np.linalg.lstsq(m, u[ok], rcond=None)
    slip = math.sqrt(max(b0 / a1, 0.0)) if a1 > 0 else float("nan")
    err = float(np.max(np.abs(u[ok] - analytic[ok])) / analytic[0])
    x = sim.positions(s)
    inside = int(np.count_nonzero(wall.sdf_at(x) >= 0))
    return TubeResult(r, u, analytic, eta, slip, err, inside, (len(pts), len(x)), int(sim.bounces.numpy()[0]))


# -- the ABF ------------------------------------------------------------------------------------------------------


def build_abf_simulation(params: DPDParams, units: DPDUnitSystem, box: tuple[float, float, float],
                         shape: HelixShape = FIG2_ABF, com: tuple[float, float, float] | None = None,
                         quat: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
                         moment_n_m_per_t: float = FIG2_MOMENT_N_M_PER_T, device: str | None = None,
                         seed: int = 0, trajectory_every: int = 50, wall: SDFWall | None = None,
                         forcing=None, wall_thickness: float = 1.5) -> tuple[Simulation, RigidBodies, Trajectory]:
    """Solvent + one rigid ABF (moment along body e_y, perpendicular to the helix axis e_x), optionally in a
    wall with a body force. Solvent particles inside the ABF or the wall are removed."""
    rng = np.random.default_rng(seed)
    dom = Domain(box) if wall is None else Domain.of_grid(wall.grid)
    com = np.asarray(dom.lower) + 0.5 * np.asarray(dom.box) if com is None else np.asarray(com, dtype=float)
    sim = Simulation(dom, dt=params.dt, device=device, seed=seed)
    pts = uniform_positions(dom, params.number_density, rng)
    rot = quat_to_matrix(np.asarray(quat))
    d = pts - com
    d -= np.asarray(dom.box) * np.round(d / np.asarray(dom.box))
    keep = shape.grid_sdf_at(d @ rot) > 0
    if wall is not None:
        keep &= wall.sdf_at(pts) < 0
    s = sim.register(Solvent("solvent", pts[keep], params.mass, params.kBT))
    abf = sim.register(RigidBodies("abf", shape, com[None], np.asarray(quat)[None], params.number_density, rng,
                                   params.mass))
    dpd = DPD("dpd", params)
    sim.set_interaction(dpd, s, s)
    sim.set_interaction(dpd, s, abf)
    if wall is not None:
        frozen = sim.register(wall.frozen_particles(params.number_density, wall_thickness, rng, dom))
        sim.set_interaction(dpd, s, frozen)
        sim.set_interaction(dpd, abf, frozen)
        sim.register_wall(wall, bounce=[s])
    sim.set_integrator(VelocityVerlet("vv", forcing), s)
    sim.register_actuator(MagneticTorque("magnet", abf, (0.0, moment_n_m_per_t, 0.0), units))
    traj = sim.register_plugin(Trajectory("trajectory", abf, every=trajectory_every))
    return sim, abf, traj


@dataclass
class SwimResult:
    frequency_hz: float
    speed_um_s: float
    """Mean speed along the rotation axis over the measurement window, um/s."""
    rotation_hz: float
    """Mean rotation rate of the body about the axis, Hz (equals the field's below step-out)."""
    time_s: np.ndarray = field(repr=False)
    com_um: np.ndarray = field(repr=False)


def rotation_angle(quats: np.ndarray) -> np.ndarray:
    """Unwrapped angle of the body's e_y about the world x axis (for a body swimming along x)."""
    ey = np.array([quat_to_matrix(q)[:, 1] for q in quats])
    return np.unwrap(np.arctan2(ey[:, 2], ey[:, 1]))


def abf_swimming(frequency_hz: float, params: DPDParams, units: DPDUnitSystem,
                 box: tuple[float, float, float] = (40.0, 24.0, 24.0), shape: HelixShape = FIG2_ABF,
                 field_t: float = FIG2_FIELD_T, moment_n_m_per_t: float = FIG2_MOMENT_N_M_PER_T,
                 warmup_s: float = 0.05, measure_s: float | None = None, device: str | None = None,
                 seed: int = 0, record_every: int = 50) -> SwimResult:
    """The ABF starts aligned with the field's rotation axis e_x; speed = slope of com_x over the window
    (default window: two field periods, at least 0.25 s)."""
    sim, _, traj = build_abf_simulation(params, units, box, shape, moment_n_m_per_t=moment_n_m_per_t,
                                        device=device, seed=seed, trajectory_every=record_every)
    sim.set_field(RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=frequency_hz, magnitude_t=field_t))
    measure_s = max(2.0 / frequency_hz, 0.25) if measure_s is None else measure_s
    dt_s = units.time_s * params.dt
    n_warm = int(round(warmup_s / dt_s / record_every)) * record_every
    n_meas = int(round(measure_s / dt_s / record_every)) * record_every
    sim.run(n_warm + n_meas)
    t = np.asarray(traj.time) * units.time_s
    com = np.array([c[0] for c in traj.com]) * units.length_m * 1e6
    ang = rotation_angle(np.array([q[0] for q in traj.quat]))
    w = t >= t[0] + warmup_s - 1e-12
    speed = np.polyfit(t[w], com[w, 0], 1)[0]
    rot = np.polyfit(t[w], ang[w], 1)[0] / (2 * math.pi)
    return SwimResult(frequency_hz, float(speed), float(rot), t, com)


def step_out_speed(omega: np.ndarray, a: float, omega_c: float) -> np.ndarray:
    """V(w) = a w for w <= w_c, a (w - sqrt(w^2 - w_c^2)) above: ``sim_node.worlds.stepout``'s model in rad/s."""
    return a * rotation_rate(omega, omega_c)


def fit_step_out(frequency_hz: np.ndarray, speed: np.ndarray) -> tuple[float, float]:
    """Least-squares (a, w_c) of the step-out model to speeds at frequencies (Hz): a in speed units per rad/s."""
    a_per_hz, f_c = stepout_fit(frequency_hz, speed)
    return a_per_hz / (2 * math.pi), 2 * math.pi * f_c
