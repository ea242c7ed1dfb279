"""Validation set-ups of the DPD world, shared by the tests (tiny, CPU) and ``bench/dpd_validation.py`` (full).

- ``reverse_poiseuille``: viscosity from two counter-flowing Poiseuille profiles in a periodic box.
- ``tube_poiseuille``: flow in a periodic tube with frozen-particle walls and bounce-back; profile, slip, leaks.
- ``abf_swimming``: the rigid ABF in a rotating field; swimming speed along the field's rotation axis, each
  frequency at the same DPD rotation rate (``stokes_units``); ``calibrate_moment``: the moment for a step-out.
- ``step_out_speed`` / ``fit_step_out``: the step-out ODE model V = a w (w <= w_c), a (w - sqrt(w^2 - w_c^2)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from abf_ros.field import RotatingField
from abf_ros.frames import matrix_from_quaternion
from abf_ros.geometry.grid import Grid
from sim_node.worlds.dpd.abf import FIG2_ABF, GriddedShape
from sim_node.worlds.dpd.parts import (
    DPD,
    ConstantForce,
    Domain,
    ReversePoiseuilleForce,
    SDFWall,
    Solvent,
    VelocityVerlet,
    uniform_positions,
)
from sim_node.worlds.dpd.plugins import VelocityProfile
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.swimmer import FIG2_CALIBRATED_MOMENT_N_M_PER_T, build_abf_simulation, wall_interaction
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem
from sim_node.worlds.stepout import fit_step_out as stepout_fit
from sim_node.worlds.stepout import rotation_rate

#: Magnetic moment and field of the paper's Fig. 2 validation, as the paper states them.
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


def momentum_diffusion_time(params: DPDParams, length: float) -> float:
    """rho L^2 / eta: the decay time of the slowest shear mode of wavenumber 1/L (DPD time units). A flow started
    from rest is steady only after a few of these; averaging earlier biases the measured profile low."""
    return params.mass_density * length**2 / params.kinetic_viscosity


def reverse_poiseuille(params: DPDParams, box: tuple[float, float, float] = (10.0, 10.0, 20.0), g: float = 0.05,
                       steps: int = 4000, equilibrate: int | None = None, device: str | None = None, seed: int = 0,
                       nbins: int = 40) -> ViscosityResult:
    """Force +g e_x for z < Lz/2 and -g e_x above; u(z) = s rho g zeta (Lz/2 - zeta) / (2 eta), zeta = z mod Lz/2.

    Sampling starts after ``equilibrate`` steps, by default six decay times of the slowest mode (wavenumber
    2 pi / Lz): with only 1000 steps in a 32-long box the profile was still 8% short of steady on average, which
    read as an 8.6% higher viscosity."""
    if equilibrate is None:
        equilibrate = int(math.ceil(6.0 * momentum_diffusion_time(params, box[2] / (2 * math.pi)) / params.dt))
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
    density: np.ndarray
    """Mean solvent number density per radial bin."""


def tube_poiseuille(params: DPDParams, radius: float = 4.0, length: float = 8.0, g: float = 0.02,
                    steps: int = 3000, equilibrate: int | None = None, thickness: float = 1.5,
                    device: str | None = None, seed: int = 0, viscosity: float | None = None,
                    nbins: int = 16) -> TubeResult:
    """Periodic Poiseuille flow in a tube of frozen wall particles (solvent-wall dissipation
    ``params.wall_gamma``) with bounce-back, sampled after ``equilibrate`` steps (default: six decay times of the
    slowest mode, rho R^2 / (2.405^2 eta))."""
    if equilibrate is None:
        equilibrate = int(math.ceil(6.0 * momentum_diffusion_time(params, radius / 2.405) / params.dt))
    rng = np.random.default_rng(seed)
    grid, sdf = tube_grid(radius, length, thickness)
    dom = Domain.of_grid(grid)
    wall = SDFWall("tube", grid, sdf)
    sim = Simulation(dom, dt=params.dt, device=device, seed=seed)
    pts, frozen = wall.fill(params.number_density, thickness, rng, dom)
    s = sim.register(Solvent("solvent", pts, params.mass, params.kBT))
    frozen = sim.register(frozen)
    dpd = DPD("dpd", params)
    sim.set_interaction(dpd, s, s)
    sim.set_interaction(wall_interaction(params), s, frozen)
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
    edges = np.linspace(0.0, radius, nbins + 1)
    samples = len(range(equilibrate, equilibrate + steps + 1, 10)) - (equilibrate % 10 != 0)
    density = cnt / (samples * math.pi * (edges[1:] ** 2 - edges[:-1] ** 2) * dom.box[0])
    return TubeResult(r, u, analytic, eta, slip, err, inside, (len(pts), len(x)), sim.bounce_counts()[0],
                      density)


def stokes_units(units: DPDUnitSystem, frequency_hz: float, rotation_rate: float) -> DPDUnitSystem:
    """The unit system in which a field of ``frequency_hz`` turns at ``rotation_rate`` rad per DPD time unit.

    While the Reynolds number is small the swimmer's motion depends only on omega / omega_c and its geometry, and
    omega_c = M m B grows with the time unit as omega does (the DPD torque unit shrinks with it), so each frequency
    may run at the same DPD rotation rate: the same Reynolds number and cost per period for every run, and a
    larger drive against the thermal noise at low frequencies (the Stokes-regime trick)."""
    return replace(units, time_s=rotation_rate / (2 * math.pi * frequency_hz))


def rotation_reynolds(params: DPDParams, rotation_rate: float, radius: float) -> float:
    """rho omega R^2 / eta of a body turning at ``rotation_rate`` (DPD units) with radius R (DPD lengths)."""
    return params.mass_density * rotation_rate * radius**2 / params.viscosity


@dataclass
class SwimResult:
    frequency_hz: float
    speed_um_s: float
    """Mean speed along the rotation axis over the measured field periods, um/s."""
    speed_sem_um_s: float
    """Standard error of that mean from the spread of the per-period speeds."""
    rotation_hz: float
    """Mean rotation rate of the body about the axis, Hz (equals the field's below step-out)."""
    lag_sine: float
    """Mean (m x B) . e_x / (m B): sin of the lag of the moment behind the field; in step, omega / omega_c."""
    reynolds: float
    """rho omega R^2 / eta of the run, R the helix radius (DPD units)."""
    time_unit_s: float
    """Seconds per DPD time unit of the run (``stokes_units``)."""
    steps: int
    period_speeds_um_s: np.ndarray = field(repr=False)
    time_s: np.ndarray = field(repr=False)
    com_um: np.ndarray = field(repr=False)

    @property
    def step_out_hz(self) -> float:
        """omega_c / 2 pi from this run: f / sin(lag) in step; from the slip rate Omega = omega - sqrt(omega^2 -
        omega_c^2) past step-out."""
        f, rot = self.frequency_hz, self.rotation_hz
        if rot > 0.97 * f:
            return f / self.lag_sine
        return math.sqrt(max(f**2 - (f - rot) ** 2, 0.0))


def rotation_angle(quats: np.ndarray) -> np.ndarray:
    """Unwrapped angle of the body's e_y about the world x axis (for a body swimming along x)."""
    ey = np.array([matrix_from_quaternion(q)[:, 1] for q in quats])
    return np.unwrap(np.arctan2(ey[:, 2], ey[:, 1]))


def abf_swimming(frequency_hz: float, params: DPDParams, units: DPDUnitSystem,
                 box: tuple[float, float, float] = (40.0, 24.0, 24.0), shape: GriddedShape = FIG2_ABF,
                 field_t: float = FIG2_FIELD_T, moment_n_m_per_t: float = FIG2_CALIBRATED_MOMENT_N_M_PER_T,
                 rotation_rate: float = 0.2, warmup_periods: int = 1, periods: int = 6, device: str | None = None,
                 seed: int = 0, samples_per_period: int = 16, surface_gamma: float | None = None) -> SwimResult:
    """The ABF starts aligned with the field's rotation axis e_x and runs ``warmup_periods`` + ``periods`` field
    periods at the DPD rotation rate ``rotation_rate`` (``stokes_units``; the period is rounded to a whole number
    of steps). Speed = displacement along e_x over each measured period (whole periods cancel the wobble)."""
    n_period = max(samples_per_period, int(round(2 * math.pi / (rotation_rate * params.dt) / samples_per_period))
                   * samples_per_period)
    rate = 2 * math.pi / (n_period * params.dt)
    run_units = stokes_units(units, frequency_hz, rate)
    every = n_period // samples_per_period
    sim, _, traj = build_abf_simulation(params, run_units, box, shape, moment_n_m_per_t=moment_n_m_per_t,
                                        device=device, seed=seed, trajectory_every=every,
                                        surface_gamma=surface_gamma)
    command = RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=frequency_hz, magnitude_t=field_t)
    sim.set_field(command)
    steps = (warmup_periods + periods) * n_period
    sim.run(steps)
    t = np.asarray(traj.time) * run_units.time_s
    com = np.array([c[0] for c in traj.com]) * run_units.length_m * 1e6
    quats = np.array([q[0] for q in traj.quat])
    k0 = warmup_periods * samples_per_period - 1  # sample index at the end of the warm-up (samples start at every)
    ends = com[k0::samples_per_period, 0]
    period_s = 1.0 / frequency_hz
    per_period = np.diff(ends) / period_s
    ang = rotation_angle(quats)
    w = slice(k0, None)
    rot = (ang[-1] - ang[k0]) / (2 * math.pi) / (t[-1] - t[k0])
    m_world = np.einsum("nij,j->ni", np.array([matrix_from_quaternion(q) for q in quats]), [0.0, 1.0, 0.0])
    b = np.array([command.sample(ti) for ti in t]) / field_t
    lag = float(np.mean(np.cross(m_world, b)[w, 0]))
    re = rotation_reynolds(params, rate, shape.axial_radius)
    return SwimResult(frequency_hz, float(per_period.mean()), float(per_period.std(ddof=1) / math.sqrt(periods)),
                      float(rot), lag, re, run_units.time_s, steps, per_period, t, com)


def rotational_drag(run: SwimResult, moment_n_m_per_t: float, field_t: float = FIG2_FIELD_T) -> float:
    """Drag torque per unit rotation rate (N m s) of a body turning in step with the field: in step the magnetic
    torque m B sin(lag) balances the drag zeta omega."""
    return moment_n_m_per_t * field_t * run.lag_sine / (2 * math.pi * run.rotation_hz)


def hydrodynamic_radius(drag_n_m_s: float, viscosity_pa_s: float) -> float:
    """Radius (m) of the sphere with this rotational drag in a fluid of this viscosity: (zeta / 8 pi eta)^(1/3).
    For a frozen-particle sphere it says where the DPD fluid sees the body's surface: the geometric radius when
    the solvent-body interaction neither thickens the body (dissipation drags a fluid layer along) nor lets the
    fluid slip past it."""
    return (drag_n_m_s / (8 * math.pi * viscosity_pa_s)) ** (1 / 3)


def calibrate_moment(step_out_hz: float, params: DPDParams, units: DPDUnitSystem, trial_moment_n_m_per_t: float,
                     frequency_hz: float, **swim) -> tuple[float, SwimResult]:
    """The magnetic moment that puts this ABF's step-out at ``step_out_hz`` under the same field: one run with a
    trial moment gives omega_c (``SwimResult.step_out_hz``), and omega_c = M m B is linear in m."""
    run = abf_swimming(frequency_hz, params, units, moment_n_m_per_t=trial_moment_n_m_per_t, **swim)
    return trial_moment_n_m_per_t * step_out_hz / run.step_out_hz, run


def step_out_speed(omega: np.ndarray, a: float, omega_c: float) -> np.ndarray:
    """V(w) = a w for w <= w_c, a (w - sqrt(w^2 - w_c^2)) above: ``sim_node.worlds.stepout``'s model in rad/s."""
    return a * rotation_rate(omega, omega_c)


def fit_step_out(frequency_hz: np.ndarray, speed: np.ndarray,
                 speed_sem: np.ndarray | None = None) -> tuple[float, float]:
    """Least-squares (a, w_c) of the step-out model to speeds at frequencies (Hz), weighted by ``speed_sem``
    where given: a in speed units per rad/s."""
    a_per_hz, f_c = stepout_fit(frequency_hz, speed, speed_sem)
    return a_per_hz / (2 * math.pi), 2 * math.pi * f_c
