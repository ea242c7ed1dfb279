"""DPD validation experiments (``bench/dpd``), short CPU versions of what ``bench/dpd_validation.py`` runs in full,
and that script's one-subcommand-per-experiment command line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.dpd.experiments import (
    SwimResult,
    fit_step_out,
    hydrodynamic_radius,
    reverse_poiseuille,
    rotational_drag,
    step_out_speed,
    stokes_units,
    tube_poiseuille,
)
from bench.dpd_validation import parser
from sim_node.worlds.dpd.abf import SphereShape
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem

SMALL = DPDParams(number_density=5.0)


def test_tube_walls_keep_every_particle_in_the_fluid():
    r = tube_poiseuille(SMALL, radius=2.5, length=4.0, g=0.05, steps=250, equilibrate=50, device="cpu")
    assert r.inside_wall == 0
    assert r.solvent_count[0] == r.solvent_count[1]
    assert r.bounces > 0
    assert np.all(r.u[np.isfinite(r.u)] < 1.0)


def test_tube_flow_with_the_calibrated_wall_is_poiseuille_without_slip():
    # bench/dpd_validation.py flow runs R = 6 and 8 on a GPU (1.9% at R = 8); here a short, noisier R = 3.
    # With the solvent's own gamma at the wall (10) this run is 31% off Poiseuille.
    r = tube_poiseuille(DPDParams(), radius=3.0, length=4.0, g=0.3, steps=2000, device="cpu", seed=0, nbins=6)
    assert r.inside_wall == 0
    assert abs(r.slip_radius - 3.0) < 0.1
    assert r.max_relative_error < 0.15


def test_stokes_units_keep_frequency_over_step_out_and_physical_speed():
    # one field frequency at two DPD rotation rates: omega / omega_c and the physical speed of V = a Omega must agree
    base = DPDUnitSystem(params=SMALL)
    ratios, speeds = [], []
    for rate in (0.1, 0.4):
        u = stokes_units(base, 5.0, rate)
        assert 2 * math.pi * 5.0 * u.time_s == pytest.approx(rate)
        ratios.append(rate / (1e-14 * u.to_sim_magnetic_field(3e-3)))
        speeds.append(u.to_si_velocity(0.3 * rate))
    assert ratios[0] == pytest.approx(ratios[1], rel=1e-12)
    assert speeds[0] == pytest.approx(speeds[1], rel=1e-12)


def test_step_out_fit_recovers_parameters():
    f = np.array([2, 4, 6, 8, 9, 10, 11, 13.0])
    v = step_out_speed(2 * math.pi * f, 0.15, 2 * math.pi * 9.3)
    a, wc = fit_step_out(f, v)
    assert a == pytest.approx(0.15, rel=1e-3) and wc / (2 * math.pi) == pytest.approx(9.3, rel=1e-3)


@pytest.mark.slow
def test_reverse_poiseuille_viscosity_matches_unit_conversion():
    # about 1 min on one CPU core; bench/dpd_validation.py flow runs the larger box on a GPU
    res = reverse_poiseuille(DPDParams(), box=(6.0, 6.0, 16.0), g=0.08, steps=2500, device="cpu",
                             nbins=16)
    assert res.ratio == pytest.approx(1.0, abs=0.05)


def test_sphere_drag_gives_back_its_radius():
    """The sphere experiment reads where the fluid sees a frozen-particle body's surface from a turned sphere's lag."""
    sphere = SphereShape(2.5)
    assert sphere.volume == pytest.approx(4 / 3 * math.pi * 2.5**3, rel=0.02)
    assert np.all(np.linalg.norm(sphere.interior_points(10.0, np.random.default_rng(0)), axis=1) < 2.5 + 0.1)
    eta, radius, f, moment = 1e-3, 2.5e-6, 5.0, 1e-14
    lag = 8 * math.pi * eta * radius**3 * 2 * math.pi * f / (moment * 3e-3)  # m B sin(lag) = 8 pi eta R^3 omega
    run = SwimResult(f, 0.0, 0.0, f, lag, 0.1, 1e-3, 100, np.zeros(2), np.zeros(2), np.zeros((2, 3)))
    assert hydrodynamic_radius(rotational_drag(run, moment, 3e-3), eta) == pytest.approx(radius)


def test_each_experiment_takes_only_its_own_flags():
    ap = parser()
    assert ap.parse_args(["stokes", "--stokes-spacings", "0.6", "0.5"]).stokes_spacings == [0.6, 0.5]
    assert ap.parse_args(["abf", "--moment", "2e-14", "--device", "cpu"]).moment == 2e-14
    for argv in (["stokes", "--device", "cpu"], ["flow", "--moment", "1e-14"], ["figure", "--sphere-radius", "2"],
                 ["sphere", "--wall-gammas", "10"], ["--part", "flow"]):
        with pytest.raises(SystemExit):
            ap.parse_args(argv)
