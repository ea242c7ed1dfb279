"""Rotating-field synthesis: B perpendicular to p, right-handed about p, phase-continuous across axis changes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from field_node.synthesis import FieldSynthesizer, angle_between, continuing_phase, rotate_about

AXES = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1), (1, 1, 1), (-1, 1e-9, 0),
        (-1, -1e-13, 1e-13), (0.3, -0.4, 0.866)]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _angle(u, v) -> float:
    return angle_between(_unit(u), _unit(v))


@pytest.mark.parametrize("axis", AXES)
def test_field_is_perpendicular_to_p_with_constant_magnitude_and_right_handed(axis):
    cmd = FieldSynthesizer(magnitude_t=2e-3, frequency_hz=50.0).update(np.array(axis, float), 0.0)
    p = _unit(axis)
    t = np.linspace(0.0, 0.04, 401)  # two periods
    b = cmd.sample(t)
    assert np.allclose(b @ p, 0.0, atol=1e-15)
    assert np.allclose(np.linalg.norm(b, axis=1), 2e-3, rtol=1e-12)
    # Right-handed about p: B x dB/dt points along +p, with |B|^2 omega.
    db = np.gradient(b, t, axis=0)
    spin = np.cross(b, db) @ p
    assert np.all(spin > 0)
    assert np.allclose(spin[1:-1], (2e-3) ** 2 * 2 * math.pi * 50.0, rtol=1e-3)


def test_first_command_starts_at_phase_zero_at_its_own_time():
    cmd = FieldSynthesizer().update(np.array([0.0, 2.0, 0.0]), 0.37)
    assert cmd.reference_time_s == 0.37 and cmd.phase_rad == 0.0
    assert cmd.axis == pytest.approx((0.0, 1.0, 0.0))
    assert (cmd.magnitude_t, cmd.frequency_hz) == (3e-3, 1e3)


def test_repeating_the_same_direction_reproduces_one_uninterrupted_rotation():
    synth = FieldSynthesizer(frequency_hz=1e3)
    p = np.array([0.2, -0.5, 0.7])
    first = synth.update(p, 0.0)
    for k in range(1, 50):
        cmd = synth.update(p, k * 1.37e-4)
    t = np.linspace(cmd.reference_time_s, cmd.reference_time_s + 3e-3, 97)
    assert np.allclose(cmd.sample(t), first.sample(t), atol=1e-15)


@pytest.mark.parametrize("p_old", AXES)
@pytest.mark.parametrize("p_new", AXES)
def test_axis_change_moves_b_by_no_more_than_the_axis_turn(p_old, p_new):
    synth = FieldSynthesizer(frequency_hz=1e3)
    old = synth.update(np.array(p_old, float), 0.0)
    t = 3.3e-4  # an arbitrary phase of the old rotation
    new = synth.update(np.array(p_new, float), t)
    b_old, b_new = old.sample(t), new.sample(t)
    assert abs(b_new @ _unit(p_new)) < 1e-15
    turn = _angle(p_old, p_new)
    assert _angle(b_old, b_new) <= turn + 1e-9
    # And the new command really rotates at the configured rate from there on.
    assert new.reference_time_s == t and 0.0 <= new.phase_rad < 2 * math.pi


def test_exact_reversal_keeps_b_and_reverses_the_sense():
    synth = FieldSynthesizer()
    old = synth.update(np.array([1.0, 0.0, 0.0]), 0.0)
    t = 1.23e-4
    new = synth.update(np.array([-1.0, 0.0, 0.0]), t)
    assert np.allclose(new.sample(t), old.sample(t), atol=1e-15)
    db_old = old.sample(t + 1e-7) - old.sample(t)
    db_new = new.sample(t + 1e-7) - new.sample(t)
    assert db_old @ db_new < 0  # the field now turns the other way round (right-handed about -e_x)


def test_when_the_old_field_lies_along_the_new_axis_the_field_is_carried_along():
    synth = FieldSynthesizer(frequency_hz=1e3)
    old = synth.update(np.array([1.0, 0.0, 0.0]), 0.0)  # B(0) = 3 mT e_y
    new = synth.update(np.array([0.0, 1.0, 0.0]), 0.0)  # ... which is the new axis
    b = new.sample(0.0)
    assert abs(b @ np.array([0.0, 1.0, 0.0])) < 1e-15
    # Parallel transport by the minimal rotation e_x -> e_y (about e_z) sends e_y to -e_x.
    assert np.allclose(b, -3e-3 * np.array([1.0, 0.0, 0.0]), atol=1e-15)
    assert np.allclose(old.sample(0.0), [0.0, 3e-3, 0.0])


def test_continuing_phase_finds_the_closest_point_of_the_new_circle():
    rng = np.random.default_rng(3)
    for _ in range(200):
        p_old, p_new = _unit(rng.normal(size=3)), _unit(rng.normal(size=3))
        b = _unit(np.cross(p_old, rng.normal(size=3)))
        phase = continuing_phase(b, p_old, p_new)
        best = RotatingField(tuple(p_new), 0.0, 1.0, 0.0, phase).sample(0.0)
        others = RotatingField(tuple(p_new), 0.0, 1.0, 0.0, 0.0).sample(0.0)
        candidates = [RotatingField(tuple(p_new), 0.0, 1.0, 0.0, ph).sample(0.0)
                      for ph in np.linspace(0, 2 * math.pi, 73)]
        assert np.linalg.norm(best - b) <= min(np.linalg.norm(c - b) for c in [others, *candidates]) + 1e-12


@pytest.mark.parametrize("target", [(0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (-1.0, 1e-8, 0.0), (0.0, -0.6, -0.8)])
def test_axis_rate_limit_slerps_towards_the_request_and_keeps_b_continuous(target):
    rate, dt = 100.0, 1e-3  # 0.1 rad per update
    synth = FieldSynthesizer(frequency_hz=1e3, max_axis_rate_rad_s=rate)
    cmd = synth.update(np.array([1.0, 0.0, 0.0]), 0.0)
    goal = _unit(target)
    for k in range(1, 60):
        t = k * dt
        prev = cmd
        cmd = synth.update(goal, t)
        turned = _angle(prev.axis, cmd.axis)
        assert turned <= rate * dt + 1e-9
        # Each step turns as far as allowed unless it arrives; and stays on the great circle towards the goal.
        assert turned == pytest.approx(min(rate * dt, _angle(prev.axis, goal)), abs=1e-9)
        assert _angle(prev.sample(t), cmd.sample(t)) <= turned + 1e-9
    assert np.allclose(cmd.axis, goal, atol=1e-12)


def test_rotate_about_is_right_handed_and_angles_are_accurate_near_zero():
    assert np.allclose(rotate_about(np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), math.pi / 2), [0, 1, 0])
    tiny = 1e-10
    assert angle_between(np.array([1.0, 0, 0]), np.array([math.cos(tiny), math.sin(tiny), 0])) == \
        pytest.approx(tiny, rel=1e-6)


@pytest.mark.parametrize("kwargs", [{"magnitude_t": -1e-3}, {"magnitude_t": math.nan}, {"frequency_hz": -1.0},
                                    {"frequency_hz": math.inf}, {"max_axis_rate_rad_s": -1.0}])
def test_bad_settings_are_config_errors_naming_the_field(kwargs):
    with pytest.raises(ConfigError) as e:
        FieldSynthesizer(**kwargs)
    assert e.value.field == next(iter(kwargs))


@pytest.mark.parametrize("p", [(0.0, 0.0, 0.0), (math.nan, 0.0, 1.0), (1.0, 2.0)])
def test_bad_directions_and_times_are_refused(p):
    with pytest.raises(ConfigError):
        FieldSynthesizer().update(np.array(p), 0.0)
    synth = FieldSynthesizer()
    synth.update(np.array([1.0, 0.0, 0.0]), 1.0)
    for t in (0.5, math.inf, math.nan):
        with pytest.raises(ConfigError) as e:
            synth.update(np.array([0.0, 1.0, 0.0]), t)
        assert e.value.field == "t_s"


def test_a_zero_magnitude_rotation_still_carries_its_phase():
    on, off = FieldSynthesizer(magnitude_t=3e-3), FieldSynthesizer(magnitude_t=0.0)
    rng = np.random.default_rng(5)
    for k in range(20):
        p, t = rng.normal(size=3), k * 1.1e-4
        a, b = on.update(p, t), off.update(p, t)
        assert b.magnitude_t == 0.0 and b.axis == a.axis
        assert b.phase_rad == pytest.approx(a.phase_rad, abs=1e-12)


@pytest.mark.parametrize("max_axis_rate", [0.0, 50.0])
def test_a_direction_answered_again_gives_the_same_command_bit_for_bit(max_axis_rate):
    """A resent pose is answered twice with the same direction and stamp: the second answer must be the first,
    not a continuation of it (which differs in the last bits of the phase), or a loaded machine's resends would
    change the trajectory."""
    rng = np.random.default_rng(3)
    once, twice = (FieldSynthesizer(max_axis_rate_rad_s=max_axis_rate) for _ in range(2))
    for k in range(400):
        p, t = rng.normal(size=3), 1e-3 * (k + 1)
        first = once.update(p, t)
        twice.update(p, t)
        for _ in range(k % 3):
            assert twice.update(p, t) == first
        assert twice.command == first
