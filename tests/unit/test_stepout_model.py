"""Step-out: V(omega) calibrated at the paper's operating point; a field beyond step-out slows the ABF."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from field_node.driver import FieldDriver, FieldDriverConfig
from sim_node.worlds.sde import SDEWorld
from sim_node.worlds.stepout import StepOutModel, fit_step_out, rotation_rate, swim_speed

MHANNA = Path("/work/shared/reference/mhanna2014_speed_vs_frequency.csv")


def test_operating_point_gives_the_reduced_models_swim_speed():
    m = StepOutModel()
    assert swim_speed(RotatingField((1.0, 0.0, 0.0), 1e3, 3e-3), m) == pytest.approx(0.2, rel=1e-12)
    assert m.a == pytest.approx(0.2 / (2 * math.pi * 1e3))
    assert m.step_out_frequency_hz > 1e3


def test_speed_is_linear_in_step_continuous_at_step_out_and_falls_beyond():
    m = StepOutModel(step_out_frequency_hz=3e3)
    f = np.array([0.0, 500.0, 1e3, 2e3, 3e3])
    assert np.allclose(m.speed(f, 3e-3), 0.2 * f / 1e3)
    eps = 1e-6
    assert float(m.speed(3e3 * (1 + eps), 3e-3)) == pytest.approx(float(m.speed(3e3, 3e-3)), rel=1e-2)
    beyond = m.speed(np.linspace(3e3, 3e5, 200), 3e-3)
    assert np.all(np.diff(beyond) < 0)
    # Far beyond step-out: a omega_c^2 / (2 omega).
    w, wc = 2 * math.pi * 3e6, 2 * math.pi * 3e3
    assert float(m.speed(3e6, 3e-3)) == pytest.approx(m.a * wc**2 / (2 * w), rel=1e-5)


def test_step_out_frequency_is_proportional_to_the_field():
    m = StepOutModel(step_out_frequency_hz=3e3)
    assert float(m.critical_omega(1.5e-3)) == pytest.approx(2 * math.pi * 1.5e3)
    # At half the field, 2 kHz is already past step-out; at full field it is not.
    assert float(m.speed(2e3, 3e-3)) == pytest.approx(0.4)
    assert float(m.speed(2e3, 1.5e-3)) < float(m.speed(1.5e3, 1.5e-3))


def test_no_field_means_no_swimming():
    m = StepOutModel()
    assert swim_speed(None, m) == 0.0
    assert swim_speed(RotatingField((0.0, 1.0, 0.0), 1e3, 0.0), m) == 0.0
    assert swim_speed(RotatingField((0.0, 1.0, 0.0), 0.0, 3e-3), m) == 0.0


def test_the_root_has_the_corrected_sign():
    # omega > omega_c: the printed sqrt(omega_c^2 - omega^2) would be NaN here.
    assert float(rotation_rate(5.0, 3.0)) == pytest.approx(5.0 - 4.0)


@pytest.mark.parametrize("kwargs", [{"swim_speed": -0.1}, {"step_out_frequency_hz": 0.0},
                                    {"operating_magnitude_t": math.nan}, {"operating_frequency_hz": -1.0}])
def test_bad_parameters_name_the_field(kwargs):
    with pytest.raises(ConfigError) as e:
        StepOutModel(**kwargs)
    assert e.value.field == next(iter(kwargs))


def test_fit_recovers_synthetic_parameters_and_the_mhanna_step_out():
    f = np.linspace(1.0, 20.0, 40)
    a, fc = fit_step_out(f, 0.9 * rotation_rate(f, 11.0))
    assert (a, fc) == (pytest.approx(0.9, rel=1e-6), pytest.approx(11.0, rel=1e-6))
    # a wild sample past step-out moves the unweighted fit; given its large error it barely moves the weighted one
    v, sem = 0.9 * rotation_rate(f, 11.0), np.full(f.size, 0.01)
    v[-1], sem[-1] = 0.5 * v[-1], 1.0
    assert abs(fit_step_out(f, v, sem)[1] - 11.0) < 0.1 * abs(fit_step_out(f, v)[1] - 11.0)
    with pytest.raises(ConfigError, match="speed_sem"):
        fit_step_out(f, v, np.zeros(f.size))
    if not MHANNA.is_file():
        pytest.skip("reference data not present")
    data = np.loadtxt(MHANNA, delimiter=",", skiprows=1)
    a, fc = fit_step_out(data[:, 0], data[:, 1])
    assert 9.0 < fc < 9.6  # the paper's Fig. 2 ABF steps out between its 9 and 10 Hz samples
    assert 0.85 < a < 1.0  # um/s per Hz


def _advance_upstream(speed: float, steps: int = 20) -> float:
    """Distance a noiseless walker on the inlet's axis covers swimming upstream (-x) for ``steps`` steps."""
    world = SDEWorld(bifurcation(), SDEParams(noise_D=0.0), num_walkers=1)
    x0 = world.reset(np.array([[40.0, 40.0, 12.0]]))[0, 0]
    for _ in range(steps):
        x = world.step(np.array([[-1.0, 0.0, 0.0]]), swim_speed=speed).position[0, 0]
    return float(x0 - x)


def test_a_field_beyond_step_out_visibly_slows_the_abf_in_the_sde_world():
    m = StepOutModel()
    in_step = swim_speed(RotatingField((-1.0, 0.0, 0.0), 1e3, 3e-3), m)
    stepped_out = swim_speed(RotatingField((-1.0, 0.0, 0.0), 1e4, 3e-3), m)
    assert stepped_out < 0.5 * in_step
    against_flow = _advance_upstream(in_step) - _advance_upstream(stepped_out)
    # On the inlet axis the flow is uniform (2 U_in), so the gap is (V_1kHz - V_10kHz) * 20 dt (to float32).
    assert against_flow == pytest.approx((in_step - stepped_out) * 2.0, rel=5e-3)
    assert against_flow > 0.2


def test_the_field_nodes_frequency_matters_through_the_coils_and_step_out():
    """At 2.5 kHz the Helmholtz amplifiers cannot hold 3 mT, so the ABF steps out although 3 mT would not."""
    m = StepOutModel()
    p = np.array([1.0, 0.0, 0.0])
    speeds = {}
    for f in (1e3, 2e3, 2.5e3, 5e3):
        cmd = FieldDriver(FieldDriverConfig(frequency_hz=f)).on_direction(p, 0.0)
        speeds[f] = swim_speed(cmd, m)
    assert speeds[2e3] == pytest.approx(0.4, rel=1e-2)  # faster field, faster swimmer (in step)
    ideal = float(m.speed(2.5e3, 3e-3))  # 0.5 with an ideal source
    assert speeds[2.5e3] < 0.8 * ideal
    assert speeds[5e3] < speeds[2.5e3] < speeds[2e3]
