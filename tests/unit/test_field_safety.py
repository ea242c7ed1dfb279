"""Safety: input checks, the watchdog in simulated time, enable / disable / emergency stop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from abf_ros.errors import ConfigError, MessageRejected
from field_node.safety import FieldState, Safety, checked_direction, checked_time

TIMEOUT, RAMP = 0.1, 0.05


@pytest.mark.parametrize("p", [(math.nan, 0, 0), (0, math.inf, 0), (0, 0, -math.inf), (0.0, 0.0, 0.0),
                               (1e-12, 0, 0), (1.0, 2.0), ((1, 2, 3),), "abc", None, (1, 2, 3, 4)])
def test_bad_directions_are_rejected_with_a_reason(p):
    with pytest.raises(MessageRejected):
        checked_direction(p)


@pytest.mark.parametrize("p", [(1e308, 1e308, -1e308), (5e-9, 0, 0), (0, -3, 4)])
def test_huge_and_small_but_finite_directions_normalise_without_overflow(p):
    u = checked_direction(p)
    assert np.all(np.isfinite(u)) and np.linalg.norm(u) == pytest.approx(1.0)
    assert u @ np.asarray(p, float) > 0


@pytest.mark.parametrize("t", [math.nan, math.inf, "soon", None])
def test_bad_times_are_rejected(t):
    with pytest.raises(MessageRejected):
        checked_time(t)


def _fed(safety: Safety, until: float, dt: float = 1e-4, poses: bool = False) -> None:
    for k in range(int(round(until / dt)) + 1):
        if poses:
            safety.on_pose(k * dt)
        safety.on_direction(k * dt)


def test_watchdog_ramps_the_field_down_after_the_timeout_then_idles():
    s = Safety(TIMEOUT, RAMP)
    assert s.state is FieldState.IDLE
    _fed(s, 0.02)
    assert s.update(0.02) is FieldState.ACTIVE and s.envelope(0.02) == 1.0
    assert s.update(0.02 + TIMEOUT - 1e-6) is FieldState.ACTIVE
    t = 0.02 + TIMEOUT + RAMP / 2
    assert s.update(t) is FieldState.RAMPING_DOWN
    assert s.envelope(t) == pytest.approx(0.5)  # the ramp started at the deadline, not when we looked
    assert s.update(0.02 + TIMEOUT + RAMP + 1e-9) is FieldState.IDLE and s.envelope(1.0) == 0.0
    assert any(e.kind == "watchdog" and "controller" in e.detail for e in s.drain_events())
    s.on_direction(0.5)
    assert s.state is FieldState.ACTIVE and s.envelope(0.5) == 1.0


def test_a_late_check_finds_the_ramp_already_over():
    s = Safety(TIMEOUT, RAMP)
    s.on_direction(0.0)
    assert s.update(10.0) is FieldState.IDLE


def test_a_direction_during_the_watchdog_ramp_resumes_at_once():
    s = Safety(TIMEOUT, RAMP)
    s.on_direction(0.0)
    assert s.update(TIMEOUT + 0.01) is FieldState.RAMPING_DOWN
    s.on_direction(TIMEOUT + 0.02)
    assert s.state is FieldState.ACTIVE


def test_pose_watchdog_arms_with_the_first_pose_and_trips_when_tracking_stops():
    s = Safety(TIMEOUT, 0.0)
    _fed(s, 0.3)  # no tracker at all: directions alone keep the field on
    assert s.update(0.3) is FieldState.ACTIVE
    s.on_pose(0.3)
    for k in range(1, 2000):  # the controller goes on, the tracker has gone quiet
        s.on_direction(0.3 + k * 1e-4)
        if s.state is not FieldState.ACTIVE:
            break
    assert s.state is FieldState.IDLE  # ramp time 0: straight to zero
    assert 0.3 + k * 1e-4 == pytest.approx(0.3 + TIMEOUT, abs=1.1e-4)
    assert any(e.kind == "watchdog" and "tracker" in e.detail for e in s.drain_events())
    s.on_direction(0.5)  # a direction alone cannot bring the field back while tracking is lost
    assert s.state is FieldState.IDLE
    s.on_pose(0.5)
    s.on_direction(0.5)
    assert s.state is FieldState.ACTIVE


def test_estop_is_immediate_and_latched_until_reset_and_enable():
    s = Safety(TIMEOUT, RAMP)
    _fed(s, 0.01)
    assert s.estop()[0] and s.state is FieldState.ESTOP and s.envelope(0.01) == 0.0
    s.on_direction(0.011)
    assert s.update(0.011) is FieldState.ESTOP
    ok, msg = s.enable()
    assert not ok and "reset" in msg and s.state is FieldState.ESTOP
    assert s.reset()[0] and s.state is FieldState.DISABLED
    s.on_direction(0.012)
    assert s.state is FieldState.DISABLED  # reset alone does not re-enable
    assert s.enable()[0] and s.state is FieldState.IDLE
    s.on_direction(0.013)
    assert s.state is FieldState.ACTIVE


def test_disable_ramps_down_to_disabled_and_directions_do_not_resume():
    s = Safety(TIMEOUT, RAMP)
    _fed(s, 0.01)
    assert s.disable()[0] and s.state is FieldState.RAMPING_DOWN
    s.on_direction(0.01 + RAMP / 2)
    assert s.state is FieldState.RAMPING_DOWN and s.envelope(0.01 + RAMP / 2) == pytest.approx(0.5)
    s.on_direction(0.01 + RAMP)
    assert s.state is FieldState.DISABLED
    s.on_direction(0.07)
    assert s.state is FieldState.DISABLED
    assert s.enable()[0]
    s.on_direction(0.08)
    assert s.state is FieldState.ACTIVE


def test_enable_during_a_disable_ramp_lets_the_next_direction_resume():
    s = Safety(TIMEOUT, RAMP)
    _fed(s, 0.01)
    s.disable()
    assert s.enable()[0] and s.state is FieldState.RAMPING_DOWN
    s.on_direction(0.02)
    assert s.state is FieldState.ACTIVE


def test_starting_disabled_needs_enable():
    s = Safety(TIMEOUT, RAMP, enabled=False)
    s.on_direction(0.0)
    assert s.state is FieldState.DISABLED
    s.enable()
    s.on_direction(0.001)
    assert s.state is FieldState.ACTIVE


@pytest.mark.parametrize("kwargs,field", [({"watchdog_timeout_s": 0.0}, "watchdog_timeout_s"),
                                          ({"ramp_time_s": -1.0}, "ramp_time_s"),
                                          ({"watchdog_timeout_s": math.nan}, "watchdog_timeout_s")])
def test_bad_settings_name_the_field(kwargs, field):
    args = {"watchdog_timeout_s": TIMEOUT, "ramp_time_s": RAMP, **kwargs}
    with pytest.raises(ConfigError) as e:
        Safety(**args)
    assert e.value.field == field


def test_the_wall_clock_watchdog_takes_the_field_to_zero_while_the_stamps_clock_stands_still():
    """A lockstep loop whose policy died: no direction and no new stamp. On the steady clock the field falls to zero
    within max(2 control periods, 50 ms), and the currents follow in real time."""
    from field_node.driver import FieldDriver

    d = FieldDriver()
    for k in range(100):  # directions every 1 ms of wall time, 0.1 ms of simulated time
        d.on_direction([0.0, 1.0, 0.0], k * 1e-4, wall_s=k * 1e-3)
        d.sample(k * 1e-4, wall_s=k * 1e-3)
    frozen, last = 99e-4, 99e-3
    assert d.silence.period_s == pytest.approx(1e-3) and d.silence.timeout_s == pytest.approx(0.02)
    assert d.envelope(frozen, last + 0.019)[0] == 1.0
    g, state = d.envelope(frozen, last + 0.03)
    assert g == pytest.approx(0.5) and state.value == "RAMPING_DOWN"
    assert d.command_at(frozen, last + 0.03).magnitude_t == pytest.approx(0.5 * d.command.magnitude_t)
    peak = np.abs(d.sample(frozen, last).currents).max()
    for w in np.arange(last, last + 0.06, 0.005):
        s = d.sample(frozen, w)
    assert s.state.value == "IDLE" and np.abs(s.currents).max() == 0.0 < peak
    cmd = d.on_direction([0.0, 0.0, 1.0], frozen + 1e-4, wall_s=last + 0.1)  # the policy is back: at once
    assert cmd.magnitude_t == d.command.magnitude_t and d.envelope(frozen + 1e-4, last + 0.1)[1].value == "ACTIVE"


def test_a_slow_world_is_not_a_dead_controller():
    """Control steps minutes apart (a DPD world on a CPU): the watchdog's timeout follows the control period."""
    from field_node.safety import SilenceWatchdog

    w = SilenceWatchdog()
    for k in range(10):
        w.feed(k * 120.0)
    assert w.timeout_s == pytest.approx(120.0) and not w.tripped(9 * 120.0 + 100.0) and w.tripped(9 * 120.0 + 121)
