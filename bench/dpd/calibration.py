"""Calibration of the reduced-order model (supplementary, "Calibration of the simplified model"): the network ABF
at the centre of a periodic tube, turned by a field rotating about the tube's axis, over independent trials.

- ``tube_trial``: one trial (its own seed, so its own initial configuration); the ABF's axial position x(t).
- ``analyse``: U = slope of the mean displacement (least squares; standard error from the per-trial slopes), and
  D = slope of <dx^2> against 6t, dx = x - U t (the paper's definition), over the non-ballistic window
  (``msd_window``), with a bootstrap-over-trials standard error.
- ``paper_units``: U / (l omega) and D / (l^2 omega), the units the paper states its result in.

Shared by the tests (tiny, CPU) and ``bench/dpd_validation.py calibrate`` (resumable, one trial per piece).
The reduced model's parameters from a result: ``abf_ros.units.sde_from_calibration``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from abf_ros.errors import ConfigError, check_range
from abf_ros.field import RotatingField
from abf_ros.files import write_aside
from bench.dpd.experiments import FIG2_FIELD_T, rotation_angle, stokes_units, tube_grid
from sim_node.worlds.dpd.abf import NETWORK_ABF, HelixShape
from sim_node.worlds.dpd.blood import BloodSpec, blood_dt
from sim_node.worlds.dpd.membrane import Membranes
from sim_node.worlds.dpd.parts import SDFWall
from sim_node.worlds.dpd.plugins import Trajectory
from sim_node.worlds.dpd.simulation import Simulation
from sim_node.worlds.dpd.suspension import lumen_volume
from sim_node.worlds.dpd.swimmer import body_distance, build_abf_simulation
from sim_node.worlds.dpd.units import PLASMA_VISCOSITY_PA_S, DPDParams, DPDUnitSystem
from sim_node.worlds.dpd_loop import NETWORK_MOMENT_N_M_PER_T

#: The paper's calibration set-up: ABF length l (um), field frequency (Hz), tube radius (um), hematocrit, trials.
PAPER_ABF_LENGTH_UM = 18.37
PAPER_FREQUENCY_HZ = 1000.0
PAPER_TUBE_RADIUS_UM = 10.0
PAPER_HEMATOCRIT = 0.25
PAPER_TRIALS = 15
#: The paper's result: U = 8.40e-3 l omega (about 1 mm/s), D_sim = 2.56e-4 l^2 omega (about 542 um^2/s).
PAPER_U_L_OMEGA = 8.40e-3
PAPER_D_L2_OMEGA = 2.56e-4
#: Body temperature (K): the physical k_B T that a run's DPD k_B T is compared with.
BODY_TEMPERATURE_K = 310.0
BOLTZMANN_J_K = 1.380649e-23
#: The ballistic-to-diffusive threshold of ``msd_window``: the MSD's log-log slope is 2 ballistic, 1 diffusive.
BALLISTIC_SLOPE = 1.5


def l_omega_um_s(length_um: float = PAPER_ABF_LENGTH_UM, frequency_hz: float = PAPER_FREQUENCY_HZ) -> float:
    """l omega in um/s, the paper's speed unit (1.15e5 um/s at l = 18.37 um, 1 kHz)."""
    return length_um * 2 * math.pi * frequency_hz


def paper_units(speed_um_s: float, diffusivity_um2_s: float, length_um: float = PAPER_ABF_LENGTH_UM,
                frequency_hz: float = PAPER_FREQUENCY_HZ) -> tuple[float, float]:
    """(U / (l omega), D / (l^2 omega)) of a speed (um/s) and diffusion coefficient (um^2/s)."""
    lw = l_omega_um_s(length_um, frequency_hz)
    return speed_um_s / lw, diffusivity_um2_s / (lw * length_um)


@dataclass
class Trial:
    seed: int
    t_s: np.ndarray
    """Sample times (s) from the start of the field."""
    x_um: np.ndarray
    """Axial displacement of the ABF's centre of mass from its start (um)."""
    r_um: np.ndarray
    """Distance of the centre of mass from the tube axis (um): how far the ABF drifted off the centre."""
    rotation_hz: float
    """Mean rotation rate about the axis: the field's frequency while the ABF turns in step."""
    cells: int = 0
    hematocrit: float = 0.0
    """Measured: the cells' mesh volume over the tube's lumen (``suspension.Suspension.hematocrit``)."""
    cell_wall_um: float = math.inf
    """At the end, the least distance of a membrane vertex from the wall (um; < 0: a vertex inside it)."""
    cell_abf_um: float = math.inf
    """At the end, the least distance of a membrane vertex from the ABF (um; < 0: a vertex inside it)."""


@dataclass
class TubeSetup:
    """One trial's set-up in DPD units (``tube_units`` sets the run's time unit)."""

    params: DPDParams
    units: DPDUnitSystem
    radius: float
    """Tube radius in r_c."""
    length: float
    """Periodic tube length in r_c."""
    shape: HelixShape
    steps_per_period: int
    samples_per_period: int
    blood: BloodSpec | None = None
    """The red cells in the tube (None: plasma); the step is then ``blood_dt``."""

    @property
    def thermal_energy_ratio(self) -> float:
        """The run's k_B T over the physical k_B T at body temperature: the Stokes time scaling (``stokes_units``)
        sets the energy unit, so the DPD fluid is this many times hotter than plasma (its thermal D too)."""
        return self.params.kBT * self.units.torque_n_m / (BOLTZMANN_J_K * BODY_TEMPERATURE_K)


def tube_setup(params: DPDParams, radius_um: float, length_um: float, rc_um: float = 1.0,
               rotation_rate: float = 0.2, samples_per_period: int = 8, frequency_hz: float = PAPER_FREQUENCY_HZ,
               shape: HelixShape = NETWORK_ABF, blood: BloodSpec | None = None) -> TubeSetup:
    """The tube and ABF at ``rc_um`` um per r_c, in plasma or with the red cells of ``blood`` (the step then
    ``blood_dt``, for the cytosol's gamma); the field turns at ``rotation_rate`` rad per DPD time (the period
    rounded to whole samples of whole steps), which sets the time unit (``stokes_units``)."""
    check_range("radius_um", radius_um, 0.0, 1e3, lo_open=True)
    if blood is not None:
        params = replace(params, dt=blood_dt(params, blood))
    body = shape if rc_um == 1.0 else shape.scaled(1.0 / rc_um)
    radius, length = radius_um / rc_um, length_um / rc_um
    if body.bounding_radius >= radius:
        # the helix axis is the tube's, so only the body's radial extent has to fit; bounding_radius is generous
        reach = max(body.head_radius, 0.5 * (body.helix_diameter + body.cross_section[0]))
        if reach >= radius:
            raise ConfigError("radius_um", radius_um, f"> {reach * rc_um:.2f} um: the ABF does not fit the tube")
    if length <= body.length + params.rc:
        raise ConfigError("length_um", length_um, f"> {(body.length + params.rc) * rc_um:.2f} um: the ABF and a "
                          "cutoff must fit the periodic length")
    n_period = max(samples_per_period, int(round(2 * math.pi / (rotation_rate * params.dt) / samples_per_period))
                   * samples_per_period)
    rate = 2 * math.pi / (n_period * params.dt)
    base = DPDUnitSystem(params=params, length_m=rc_um * 1e-6, viscosity_pa_s=PLASMA_VISCOSITY_PA_S)
    return TubeSetup(params, stokes_units(base, frequency_hz, rate), radius, length, body, n_period,
                     samples_per_period, blood)


def tube_trial(setup: TubeSetup, periods: int, seed: int, frequency_hz: float = PAPER_FREQUENCY_HZ,
               field_t: float = FIG2_FIELD_T, moment_n_m_per_t: float = NETWORK_MOMENT_N_M_PER_T,
               device: str | None = None, thickness: float = 1.5, warmup_periods: int = 1,
               checkpoint: Path | None = None, deadline: float | None = None) -> Trial | None:
    """The ABF starts at the tube centre along its axis e_x; the field rotates about e_x for ``warmup_periods`` +
    ``periods``, and x(t), t count from the end of the warm-up: the fluid settles around the body and the lag
    behind the field sets in (a start from fresh fluid can kick the body by micrometres in its first steps).
    With ``setup.blood`` the cells are placed around the ABF in the tube (``swimmer.build_abf_simulation``'s
    blood), their own at each seed; the trial reports how many, the hematocrit they make and how close they came
    to the wall and the ABF by the end.

    ``checkpoint``: the trial is saved there after every field period (the simulation's state and the samples so
    far) and resumed from it when it exists, then removed at the end; past ``deadline`` (a ``time.time()``) the
    trial stops after the period in progress and returns None, so one trial can span several sittings."""
    check_range("periods", periods, 1, 10**6)
    check_range("warmup_periods", warmup_periods, 0, 10**6)
    rng = np.random.default_rng(seed)
    grid, sdf = tube_grid(setup.radius, setup.length, thickness)
    wall = SDFWall("tube", grid, sdf)
    side = grid.shape[1] * grid.spacing
    centre = (0.5 * setup.length, 0.5 * side, 0.5 * side)
    every = setup.steps_per_period // setup.samples_per_period
    sim, _, traj = build_abf_simulation(setup.params, setup.units, (0.0, 0.0, 0.0), setup.shape, com=centre,
                                        moment_n_m_per_t=moment_n_m_per_t, device=device,
                                        seed=int(rng.integers(2**31)), trajectory_every=every, wall=wall,
                                        wall_thickness=thickness, blood=setup.blood)
    sim.set_field(RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=frequency_hz, magnitude_t=field_t))
    total = (warmup_periods + periods) * setup.steps_per_period
    if checkpoint is not None and checkpoint.is_file():
        _resume(sim, traj, checkpoint, seed)
    while sim.state.step < total:
        sim.run(min(setup.steps_per_period, total - sim.state.step))
        if checkpoint is not None and sim.state.step < total:
            _save(sim, traj, checkpoint, seed)
            if deadline is not None and time.time() > deadline:
                return None
    if checkpoint is not None:
        checkpoint.unlink(missing_ok=True)
    time_s = np.concatenate([[0.0], np.asarray(traj.time) * setup.units.time_s])
    com = np.concatenate([np.asarray(centre)[None], np.array([c[0] for c in traj.com])])
    quats = np.array([q[0] for q in traj.quat])
    k0 = warmup_periods * setup.samples_per_period  # sample 0 is the start, k0 the end of the warm-up
    um = setup.units.length_m * 1e6
    t = time_s[k0:] - time_s[k0]
    x = (com[k0:, 0] - com[k0, 0]) * um
    r = np.hypot(com[k0:, 1] - centre[1], com[k0:, 2] - centre[2]) * um
    ang = rotation_angle(quats[max(k0 - 1, 0):])
    rot = float((ang[-1] - ang[0]) / (2 * math.pi) / (time_s[-1] - time_s[max(k0, 1)]))
    cells = next((p for p in sim.sets if isinstance(p, Membranes)), None)
    if cells is None:
        return Trial(seed, t, x, r, rot)
    v = sim.positions(cells)
    body_com, body_quat = sim.body_pose()
    to_abf = body_distance(setup.shape, body_com[0], body_quat[0], sim.domain.box)(v)
    hematocrit = cells.ncells * cells.mesh.volume / lumen_volume(sim.domain, wall)
    return Trial(seed, t, x, r, rot, cells.ncells, hematocrit, float(-wall.sdf_at(v).max()) * um,
                 float(to_abf.min()) * um)


def _save(sim: Simulation, traj: Trajectory, path: Path, seed: int) -> None:
    """The trial so far: the ``State``, its seed and the trajectory's samples (written aside, then renamed)."""
    d = sim.save_state()
    d.update(trial_seed=np.array(seed), traj_time=np.asarray(traj.time), traj_com=np.asarray(traj.com),
             traj_quat=np.asarray(traj.quat))
    write_aside(path, lambda f: np.savez(f, **d))


def _resume(sim: Simulation, traj: Trajectory, path: Path, seed: int) -> None:
    """Continue the trial saved at ``path`` (``_save``) in ``sim``, built anew from the same seed."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    if int(d.pop("trial_seed")) != seed:
        raise ConfigError(f"{path}: trial seed", seed, "the seed of the trial saved there (remove the file to "
                          "start that trial afresh)")
    traj.time[:] = d.pop("traj_time").tolist()
    traj.com[:] = list(d.pop("traj_com"))
    traj.quat[:] = list(d.pop("traj_quat"))
    sim.load_state(d)


@dataclass
class CalibrationResult:
    trials: int
    speed_um_s: float
    """U: least-squares slope of the mean displacement against time."""
    speed_sem_um_s: float
    """Standard error of U from the spread of the per-trial slopes (std / sqrt(N))."""
    diffusivity_um2_s: float
    """D: least-squares slope of <dx^2> against 6t over the window, dx = x - U t."""
    diffusivity_sem_um2_s: float
    """Standard deviation of D over bootstrap resamples of the trials (U and D re-estimated in each)."""
    window_s: tuple[float, float]
    """The MSD fit window (``msd_window``)."""
    window_rule: str
    t_s: np.ndarray = field(repr=False)
    mean_x_um: np.ndarray = field(repr=False)
    msd_um2: np.ndarray = field(repr=False)
    per_trial_speeds_um_s: np.ndarray = field(repr=False)
    msd_intercept_um2: float = 0.0

    @property
    def paper_units(self) -> dict[str, float]:
        """U, D and their errors in l omega and l^2 omega (``paper_units``)."""
        u, d = paper_units(self.speed_um_s, self.diffusivity_um2_s)
        ue, de = paper_units(self.speed_sem_um_s, self.diffusivity_sem_um2_s)
        return {"U_l_omega": u, "U_sem_l_omega": ue, "D_l2_omega": d, "D_sem_l2_omega": de}


def _slope(t: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of the least-squares line y = a t + b."""
    a, b = np.polyfit(t, y, 1)
    return float(a), float(b)


def msd_window(t: np.ndarray, msd: np.ndarray) -> tuple[int, str]:
    """First index of the non-ballistic part: the first sample (after t = 0) where the MSD's log-log slope from
    t/2 to t is below ``BALLISTIC_SLOPE`` (2 while ballistic, 1 once diffusive); the last half of the samples when
    none is (a trajectory too short to leave the ballistic regime). The window runs from there to the end."""
    rule = (f"from the first t with d ln MSD / d ln t (between t/2 and t) < {BALLISTIC_SLOPE} to the end; "
            "else the last half")
    for k in range(2, len(t)):
        h = int(np.searchsorted(t, 0.5 * t[k]))
        if 0 < h < k and msd[h] > 0 and msd[k] > 0:
            if math.log(msd[k] / msd[h]) / math.log(t[k] / t[h]) < BALLISTIC_SLOPE:
                return min(k, len(t) - 3), rule
    return len(t) // 2, rule


def _estimate(t: np.ndarray, x: np.ndarray, start: int | None) -> tuple[float, float, float, int, str]:
    """(U, D, MSD intercept, window start, rule) of trials x (N, T) at times t; the window is chosen when
    ``start`` is None."""
    u, _ = _slope(t, x.mean(axis=0))
    msd = np.mean((x - u * t) ** 2, axis=0)
    rule = ""
    if start is None:
        start, rule = msd_window(t, msd)
    d, c = _slope(6.0 * t[start:], msd[start:])
    return u, d, c, start, rule


def analyse(t_s: np.ndarray, x_um: np.ndarray, bootstrap: int = 1000, seed: int = 0) -> CalibrationResult:
    """U and D of trials ``x_um`` (N, T) sampled at common times ``t_s`` (T,), as the paper defines them."""
    x = np.asarray(x_um, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] != t.size or t.size < 6:
        raise ConfigError("x_um", x.shape, f"(trials >= 2, {t.size} samples >= 6)")
    u, d, c, start, rule = _estimate(t, x, None)
    slopes = np.array([_slope(t, xi)[0] for xi in x])
    rng = np.random.default_rng(seed)
    boot = [_estimate(t, x[rng.integers(0, len(x), len(x))], start)[1] for _ in range(bootstrap)]
    msd = np.mean((x - u * t) ** 2, axis=0)
    return CalibrationResult(len(x), u, float(slopes.std(ddof=1) / math.sqrt(len(x))), d, float(np.std(boot, ddof=1)),
                             (float(t[start]), float(t[-1])), rule, t, x.mean(axis=0), msd, slopes, c)
