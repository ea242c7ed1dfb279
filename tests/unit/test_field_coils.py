"""Coil models: Helmholtz numbers from first principles, inversion round trip, limits under adversarial input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from scipy.constants import mu_0

from abf_ros.coils import (
    DATA_DIR,
    CoilModel,
    CurrentAllocator,
    coaxial_mutual_inductance,
    coil_model,
    helmholtz_field_per_ampere,
    helmholtz_pairs,
    load_coil_model,
)
from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField

MODELS = ["helmholtz", "octomag-illustrative"]


def test_helmholtz_field_per_ampere_matches_two_loops_on_axis():
    # A loop of n turns, radius R, on its axis at distance z: mu0 n I R^2 / (2 (R^2 + z^2)^1.5).
    r, n = 0.05, 100
    loop = mu_0 * n * r**2 / (2.0 * (r**2 + (r / 2) ** 2) ** 1.5)
    assert helmholtz_field_per_ampere(r, n) == pytest.approx(2.0 * loop, rel=1e-12)
    assert helmholtz_field_per_ampere(r, n) == pytest.approx(1.798e-3, rel=1e-3)


def test_mutual_inductance_tends_to_the_dipole_limit_far_apart():
    r, n, d = 0.01, 10, 1.0
    dipole = mu_0 * math.pi * n**2 * r**4 / (2.0 * d**3)
    assert coaxial_mutual_inductance(r, n, d) == pytest.approx(dipole, rel=1e-3)


def test_builtin_helmholtz_numbers_are_the_documented_ones():
    m = helmholtz_pairs()
    assert np.allclose(np.diag(m.actuation) * 1e3, [2.25, 1.80, 1.50], atol=0.005)
    assert np.allclose(m.inductance_h * 1e3, [2.8, 3.8, 4.8], atol=0.05)
    assert np.count_nonzero(m.actuation - np.diag(np.diag(m.actuation))) == 0
    assert m.max_rotating_magnitude(np.array([1.0, 0, 0]), 1e3) == pytest.approx(5.97e-3, rel=1e-3)


@pytest.mark.parametrize("name", MODELS)
def test_least_squares_round_trip_is_exact_and_minimum_norm(name):
    m = coil_model(name)
    rng = np.random.default_rng(0)
    for b in rng.normal(scale=3e-3, size=(50, 3)):
        i = m.currents_for(b)
        assert np.allclose(m.field_of(i), b, rtol=0, atol=1e-15)
        ref, *_ = np.linalg.lstsq(m.actuation, b, rcond=None)  # numpy's minimum-norm solution
        assert np.allclose(i, ref, atol=1e-12)
    if m.n_coils > 3:  # no share of the currents is wasted in the null space of A
        null = np.linalg.svd(m.actuation)[2][3:]
        assert np.allclose(null @ m.currents_for(np.array([1e-3, -2e-3, 0.5e-3])), 0.0, atol=1e-9)


def test_the_example_calibration_is_labelled_illustrative_and_has_eight_coils():
    doc = json.loads((DATA_DIR / "octomag_illustrative.json").read_text())
    assert doc["illustrative"] is True and "ILLUSTRATIVE" in doc["description"]
    m = coil_model("octomag-illustrative")
    assert m.n_coils == 8 and len(set(m.coil_names)) == 8


def test_yaml_and_json_calibrations_load_the_same(tmp_path):
    doc = json.loads((DATA_DIR / "octomag_illustrative.json").read_text())
    path = tmp_path / "cal.yaml"
    path.write_text(yaml.safe_dump(doc))
    a, b = load_coil_model(path), coil_model("octomag-illustrative")
    assert np.array_equal(a.actuation, b.actuation) and np.array_equal(a.inductance_h, b.inductance_h)
    assert coil_model(str(path)).name == "octomag-illustrative"


@pytest.mark.parametrize("edit,field", [
    (lambda d: d["coils"][0].pop("inductance_h"), "coil_model"),
    (lambda d: d["coils"][0].__setitem__("inductance_h", -1.0), "inductance_h"),
    (lambda d: d["coils"][2].__setitem__("max_current_a", math.nan), "max_current_a"),
    (lambda d: [c.__setitem__("field_per_ampere_t_a", [1e-3, 0.0, 0.0]) for c in d["coils"]], "actuation"),
    (lambda d: d.__setitem__("coils", d["coils"][:2]), "actuation"),
])
def test_bad_calibrations_are_config_errors(tmp_path, edit, field):
    doc = json.loads((DATA_DIR / "octomag_illustrative.json").read_text())
    edit(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ConfigError) as e:
        load_coil_model(path)
    assert e.value.field == field


def test_unknown_model_name_is_a_config_error():
    with pytest.raises(ConfigError) as e:
        coil_model("no-such-model")
    assert e.value.field == "coil_model" and "helmholtz" in e.value.allowed


def _check_limits(m: CoilModel, prev: np.ndarray, a, dt: float) -> None:
    assert np.all(np.abs(a.currents_a) <= m.max_current_a)
    assert np.all(np.abs(a.currents_a - prev) <= m.max_slew_a_s * dt * (1 + 1e-12) + 1e-15)
    assert np.allclose(a.b_actual_t, m.actuation @ a.currents_a)


@pytest.mark.parametrize("name", MODELS)
def test_currents_stay_within_limits_whatever_field_is_asked(name):
    m = coil_model(name)
    alloc = CurrentAllocator(m)
    rng = np.random.default_rng(7)
    t = 0.0
    alloc.allocate(np.zeros(3), t)
    for k in range(3000):
        kind = k % 5
        scale = [1e-3, 1.0, 1e3, 0.0, 3e-3][kind]  # normal, huge, absurd, zero, flips
        b = rng.normal(size=3) * scale if kind != 4 else (-1) ** k * np.array([3e-3, 0.0, 0.0])
        t_prev, t = t, t + float(rng.choice([0.0, 1e-7, 1e-5, 1e-4, 1e-2]))
        prev = alloc.currents_a.copy()
        a = alloc.allocate(b, t)
        _check_limits(m, prev, a, t - t_prev)
        assert 0.0 <= a.scale <= 1.0
        if a.direction_kept:
            assert np.allclose(a.b_actual_t, a.scale * b, rtol=1e-9, atol=1e-15)
        assert np.linalg.norm(a.b_actual_t) <= max(np.linalg.norm(m.actuation @ prev), np.linalg.norm(b)) * \
            (1 + 1e-9) + 1e-15


def test_current_saturation_scales_the_whole_field_and_keeps_its_direction():
    m = helmholtz_pairs()
    alloc = CurrentAllocator(m)
    alloc.allocate(np.zeros(3), 0.0)
    b = np.array([2.0, 1.0, 0.5]) * m.actuation[0, 0] * m.max_current_a[0]  # x pair asked for 2 Imax
    a = alloc.allocate(b, 1.0)  # long enough for any slew
    assert a.scale == pytest.approx(0.5) and a.direction_kept
    assert np.allclose(a.b_actual_t, 0.5 * b)
    assert abs(a.currents_a[0]) == pytest.approx(m.max_current_a[0])


def test_slew_limit_ramps_a_step_at_v_over_l():
    m = helmholtz_pairs()
    alloc = CurrentAllocator(m)
    alloc.allocate(np.zeros(3), 0.0)
    b = np.array([0.0, 0.0, 3e-3])  # needs 2.0 A in the z pair
    need = 3e-3 / m.actuation[2, 2]
    dt = 1e-5
    currents = []
    for k in range(1, 12):
        currents.append(alloc.allocate(b, k * dt).currents_a[2])
    rise = m.max_slew_a_s[2] * dt
    n_ramp = int(need // rise)
    assert np.allclose(np.diff([0.0, *currents[:n_ramp]]), rise)
    assert currents[-1] == pytest.approx(need)


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("axis", [(1, 0, 0), (-1, 0, 0), (0, 1, 1), (0.3, -0.2, 0.9)])
def test_max_rotating_magnitude_is_the_edge_of_what_the_coils_can_follow(name, axis):
    m = coil_model(name)
    f = 2e3
    bmax = m.max_rotating_magnitude(np.array(axis, float), f)
    dt = 1.0 / f / 400
    times = np.arange(0.0, 3.0 / f, dt)
    limited = {}
    for factor in (0.999, 1.05):
        cmd = RotatingField(axis, f, factor * bmax)
        alloc = CurrentAllocator(m)
        alloc.allocate(cmd.sample(0.0), 0.0)  # start in step: currents already there
        alloc.currents_a = m.currents_for(cmd.sample(0.0))
        runs = [alloc.allocate(cmd.sample(t), t) for t in times[1:]]
        limited[factor] = any(a.scale < 1.0 - 1e-9 or not a.direction_kept for a in runs)
    assert limited == {0.999: False, 1.05: True}


def test_frequency_limits_the_rotating_field_through_the_slew_limit():
    m = helmholtz_pairs()
    p = np.array([1.0, 0.0, 0.0])
    b = [m.max_rotating_magnitude(p, f) for f in (0.0, 1e3, 2e3, 4e3)]
    assert b[0] == pytest.approx(m.max_current_a[2] * m.actuation[2, 2])  # static: the weaker pair's rating
    assert b[2] == pytest.approx(b[1] / 2) and b[3] == pytest.approx(b[1] / 4)  # slew-bound: B ~ 1/f


def test_allocator_refuses_non_finite_fields_and_time_going_backwards():
    alloc = CurrentAllocator(helmholtz_pairs())
    alloc.allocate(np.zeros(3), 1.0)
    with pytest.raises(ConfigError):
        alloc.allocate(np.array([math.nan, 0, 0]), 2.0)
    with pytest.raises(ConfigError) as e:
        alloc.allocate(np.zeros(3), 0.5)
    assert e.value.field == "t_s"
