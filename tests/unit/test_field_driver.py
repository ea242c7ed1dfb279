"""FieldDriver: the composed field node; no command or current past the limits, whatever arrives."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from abf_ros.coils import DATA_DIR
from abf_ros.errors import ConfigError
from field_node.driver import FieldDriver, FieldDriverConfig
from field_node.safety import FieldState

DT = 1e-4  # the simulated loop's control step in seconds (0.1 time units of 1 ms)


def test_config_fields_are_simple_types_with_units_and_ranges_for_ros_parameters():
    for f in dataclasses.fields(FieldDriverConfig):
        assert f.type in ("float", "int", "str", "bool"), f.name
        assert "unit" in f.metadata and len(f.metadata["description"]) > 10, f.name
        if f.type == "float":
            lo, hi = f.metadata["range"]
            assert lo <= f.default <= hi, f.name
    c = FieldDriverConfig()
    assert (c.magnitude_t, c.frequency_hz, c.coil_model) == (3e-3, 1e3, "helmholtz")


@pytest.mark.parametrize("name,value", [("magnitude_t", -1e-3), ("magnitude_t", 0.5), ("frequency_hz", math.nan),
                                        ("frequency_hz", 1e9), ("watchdog_timeout_s", 0.0), ("ramp_time_s", -1.0),
                                        ("max_axis_rate_rad_s", math.inf), ("max_field_t", "big"),
                                        ("start_enabled", 1), ("coil_model", ""), ("max_field_t", True)])
def test_bad_config_values_are_config_errors_naming_field_and_range(name, value):
    with pytest.raises(ConfigError) as e:
        FieldDriverConfig(**{name: value})
    assert e.value.field == name
    if name in ("magnitude_t", "frequency_hz", "watchdog_timeout_s", "ramp_time_s"):
        assert "[" in e.value.allowed  # the range is in the message


def test_magnitude_above_the_field_cap_is_refused():
    with pytest.raises(ConfigError) as e:
        FieldDriverConfig(magnitude_t=5e-3, max_field_t=4e-3)
    assert e.value.field == "magnitude_t" and "max_field_t" in e.value.allowed


def test_missing_calibration_file_is_a_config_error():
    with pytest.raises(ConfigError) as e:
        FieldDriver(FieldDriverConfig(coil_model="/nonexistent/cal.json"))
    assert e.value.field == "coil_model"


@pytest.mark.parametrize("model", ["helmholtz", "octomag-illustrative", str(DATA_DIR / "octomag_illustrative.json")])
def test_default_operating_point_runs_on_the_coil_model_and_the_currents_make_the_field(model):
    d = FieldDriver(FieldDriverConfig(coil_model=model))
    p = np.array([0.6, 0.8, 0.0])
    for k in range(40):
        cmd = d.on_direction(p, k * DT)
        s = d.sample(k * DT)
    assert cmd.magnitude_t == pytest.approx(3e-3) and cmd.frequency_hz == 1e3
    assert s.state is FieldState.ACTIVE and s.scale == pytest.approx(1.0)
    assert s.currents.shape == (d.coils.n_coils,)
    assert np.allclose(s.b_actual, s.b_commanded, atol=1e-15)
    assert np.allclose(s.b_commanded, cmd.sample(k * DT))
    assert abs(s.b_actual @ p) < 1e-12


def test_a_frequency_beyond_the_amplifiers_lowers_the_commanded_field_and_says_so():
    d = FieldDriver(FieldDriverConfig(frequency_hz=5e3))
    p = np.array([1.0, 0.0, 0.0])
    cmd = d.on_direction(p, 0.0)
    assert cmd.magnitude_t == pytest.approx(d.coils.max_rotating_magnitude(p, 5e3)) and cmd.magnitude_t < 3e-3
    assert any(e.kind == "clamped" and "lowered" in e.detail for e in d.drain_events())
    for k in range(1, 200):
        d.on_direction(p, k * 1e-6)
        s = d.sample(k * 1e-6)
    assert s.scale == pytest.approx(1.0)  # the lowered field is one the coils can follow


def test_watchdog_through_the_driver_ramps_the_currents_to_zero():
    cfg = FieldDriverConfig(watchdog_timeout_s=1e-3, ramp_time_s=1e-3)
    d = FieldDriver(cfg)
    for k in range(20):
        d.on_direction([0.0, 0.0, 1.0], k * DT)
        d.sample(k * DT)
    t_last = 19 * DT
    mid = d.sample(t_last + 1e-3 + 0.5e-3)
    assert mid.state is FieldState.RAMPING_DOWN
    assert np.linalg.norm(mid.b_commanded) == pytest.approx(1.5e-3, rel=1e-6)
    end = d.sample(t_last + 2.5e-3)
    assert end.state is FieldState.IDLE and np.all(end.currents == 0.0)


def test_watchdog_ticks_announce_every_step_of_the_ramp_and_then_the_idle_field_once():
    """A lockstep loop whose policy died: the stamps' clock stands still, the steady clock goes on. The ticks say
    when the node must tell the world, and command_at is what it tells: the ramp, then a field of zero."""
    d = FieldDriver()
    for k in range(100):  # directions every 1 ms of wall time
        d.on_direction([0.0, 1.0, 0.0], k * DT, wall_s=k * 1e-3)
        assert not d.watchdog_tick(k * DT, k * 1e-3 + 5e-4), "an active field needs no announcement"
    frozen, last = 99 * DT, 99e-3
    full = d.command.magnitude_t
    told = [(w, d.watchdog_tick(frozen, w)) for w in last + np.arange(0.0, 0.08, 0.005)]
    ramp = [w for w, due in told if 0.02 < w - last < 0.04]
    assert ramp and all(due for w, due in told if w in ramp)
    magnitudes = [d.command_at(frozen, w).magnitude_t for w in ramp]
    assert magnitudes == sorted(magnitudes, reverse=True) and 0.0 < magnitudes[-1] < magnitudes[0] < full
    after = [due for w, due in told if w - last >= 0.04]
    assert after == [True] + [False] * (len(after) - 1), "the idle field once, then quiet"
    assert d.told_state is FieldState.IDLE and d.command_at(frozen, last + 0.08).magnitude_t == 0.0
    d.estop()
    assert d.watchdog_tick(frozen, last + 0.1) and not d.watchdog_tick(frozen, last + 0.105)
    assert d.told_state is FieldState.ESTOP


def test_estop_zeroes_the_currents_at_once_and_commands_carry_zero_field():
    d = FieldDriver()
    for k in range(10):
        d.on_direction([1.0, 0.0, 0.0], k * DT)
        d.sample(k * DT)
    assert np.any(d.sample(9 * DT).currents != 0)
    d.estop()
    s = d.sample(9 * DT)  # same instant: faster than any slew limit would allow
    assert s.state is FieldState.ESTOP and np.all(s.currents == 0.0) and np.all(s.b_actual == 0.0)
    cmd = d.on_direction([1.0, 0.0, 0.0], 10 * DT)
    assert cmd is not None and cmd.magnitude_t == 0.0
    assert not d.enable()[0]
    assert d.reset()[0] and d.enable()[0]
    assert d.on_direction([1.0, 0.0, 0.0], 11 * DT).magnitude_t == pytest.approx(3e-3)


def test_rejected_inputs_return_none_and_are_reported():
    d = FieldDriver()
    assert d.on_direction([1.0, 0.0, 0.0], 1.0) is not None
    for p, t in [([math.nan, 0, 0], 1.1), ([0, 0, 0], 1.2), ([1, 0, 0], math.inf), ([1, 0, 0], 0.5), ("x", 1.3)]:
        assert d.on_direction(p, t) is None
    d.on_pose(math.nan)
    rejected = [e for e in d.drain_events() if e.kind == "rejected"]
    assert len(rejected) == 6
    assert d.drain_events() == []


def test_a_lasting_axis_rate_clamp_is_reported_once():
    d = FieldDriver(FieldDriverConfig(max_axis_rate_rad_s=100.0))
    d.on_direction([1.0, 0.0, 0.0], 0.0)
    for k in range(1, 400):  # pi at 0.01 rad per step
        d.on_direction([-1.0, 0.0, 0.0], k * DT)
    clamps = [e.detail for e in d.drain_events() if e.kind == "clamped"]
    assert clamps == ["axis turn limited to 100 rad/s", "axis no longer clamped"]
    assert np.allclose(d.command.axis, [-1.0, 0.0, 0.0])


def _limits_hold(d: FieldDriver, prev: np.ndarray, s, dt: float) -> None:
    m, cfg = d.coils, d.config
    assert np.all(np.abs(s.currents) <= m.max_current_a)
    assert np.all(np.abs(s.currents - prev) <= m.max_slew_a_s * dt * (1 + 1e-12) + 1e-15) or \
        (s.state is FieldState.ESTOP and np.all(s.currents == 0))
    assert np.linalg.norm(s.b_commanded) <= cfg.max_field_t * (1 + 1e-12)
    assert np.linalg.norm(s.b_actual) <= cfg.max_field_t * (1 + 1e-9)
    assert np.all(np.isfinite(s.currents)) and 0.0 <= s.scale <= 1.0


@pytest.mark.parametrize("model", ["helmholtz", "octomag-illustrative"])
@pytest.mark.parametrize("frequency_hz", [1e3, 8e3])
def test_no_adversarial_stream_gets_a_command_or_current_past_the_limits(model, frequency_hz):
    cfg = FieldDriverConfig(coil_model=model, frequency_hz=frequency_hz, magnitude_t=0.02, max_field_t=0.02,
                            watchdog_timeout_s=2e-3, ramp_time_s=1e-3)
    d = FieldDriver(cfg)
    rng = np.random.default_rng(11)
    t = 0.0
    prev_t, prev = 0.0, np.zeros(d.coils.n_coils)
    garbage = [[math.nan, 1, 0], [math.inf, 0, 0], [0, 0, 0], [1e308, -1e308, 1e308], [1e-300, 0, 0], "p", None,
               [1, 2], [-1e-200, 1e-200, 0]]
    for k in range(3000):
        t += float(rng.choice([0.0, 1e-6, 1e-5, 1e-4, 3e-3]))
        r = rng.random()
        if r < 0.25:
            p = garbage[k % len(garbage)]
        elif r < 0.5:
            p = [(-1) ** k, 0.0, 0.0]  # flips every message
        else:
            p = rng.normal(size=3) * 10.0 ** rng.integers(-8, 8)
        stamp = t if rng.random() > 0.05 else t - 1e-3  # a few stale stamps
        cmd = d.on_direction(p, stamp)
        if cmd is not None:
            assert 0.0 <= cmd.magnitude_t <= cfg.max_field_t
            assert cmd.magnitude_t <= d.coils.max_rotating_magnitude(np.asarray(cmd.axis), frequency_hz) * (1 + 1e-12)
        if rng.random() < 0.3:
            d.on_pose(t)
        service = rng.random()
        if service < 0.01:
            d.estop()
        elif service < 0.02:
            d.reset()
        elif service < 0.04:
            d.enable()
        elif service < 0.05:
            d.disable()
        s = d.sample(t)
        _limits_hold(d, prev, s, t - prev_t)
        prev_t, prev = t, s.currents
    states = {e.detail.split("-> ")[-1].split(" ")[0] for e in d.drain_events() if e.kind == "state"}
    assert {"ACTIVE", "ESTOP", "DISABLED"} <= states  # the stream really went through the state machine
