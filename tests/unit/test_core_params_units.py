"""Parameter tables, ranges and the unit mapping."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from abf_ros.errors import ConfigError, check_range
from abf_ros.params import Param, add_arguments, overrides_from_args, resolve
from abf_ros.sde_params import SDEParams
from abf_ros.units import D_SIM, PAPER_UNITS, UnitSystem, read_calibration, sde_from_calibration

TABLE = (Param("swim_speed", 0.2, "U", (0.0, 100.0)), Param("episodes", 1, "n", (1, 10)),
         Param("mode", "lockstep", "m", None, ("lockstep", "free")), Param("enabled", True, "on"))


def test_resolve_defaults_and_overrides():
    v = resolve(TABLE, {"swim_speed": "0.5", "episodes": 3, "enabled": "false"})
    assert v == {"swim_speed": 0.5, "episodes": 3, "mode": "lockstep", "enabled": False}


@pytest.mark.parametrize("name,value,fragment", [("swim_speed", -1, "[0, 100]"), ("swim_speed", math.nan, "finite"),
                                                 ("episodes", 11, "[1, 10]"), ("mode", "fast", "lockstep, free"),
                                                 ("enabled", "maybe", "true or false"), ("nope", 1, "one of")])
def test_bad_values_name_field_and_range(name, value, fragment):
    with pytest.raises(ConfigError) as e:
        resolve(TABLE, {name: value})
    assert name in str(e.value) and fragment in str(e.value)


def test_command_line_flags_mirror_parameters():
    parser = argparse.ArgumentParser()
    add_arguments(parser, TABLE)
    args = parser.parse_args(["--swim-speed", "0.3", "--no-enabled"])
    assert overrides_from_args(args, TABLE) == {"swim_speed": 0.3, "enabled": False}
    assert "[0, 100]" in parser.format_help()


def test_check_range_rejects_nan_and_bounds():
    assert check_range("x", 1, 0, 2) == 1.0
    for bad in (math.nan, -1, 3, "abc"):
        with pytest.raises(ConfigError):
            check_range("x", bad, 0, 2)
    with pytest.raises(ConfigError):
        check_range("x", 0, 0, 2, lo_open=True)


def test_paper_units_map_the_operating_point():
    assert PAPER_UNITS.time_s == pytest.approx(1e-3)  # 1 um / (1 mm/s)
    assert PAPER_UNITS.to_si_velocity(1.0) == pytest.approx(1e-3)
    # the paper's measured 542 um^2/s is 0.542 of our diffusivity units (README: the paper's 0.0123 differs)
    assert PAPER_UNITS.to_sim_diffusivity(542e-12) == pytest.approx(0.542)
    with pytest.raises(ConfigError):
        UnitSystem(length_m=0.0)


def test_calibration_converts_to_the_reduced_model():
    # the paper's calibration (U ~ 1 mm/s, D = 542 um^2/s as the slope against 6t): U = U_in, and sqrt(noise_D) xi
    # must add the measured 6 D t per axis, so noise_D = 6 x 0.542, 264 times the paper's D_sim
    p = sde_from_calibration(0.969e-3, 542e-12, SDEParams(dt=0.05))
    assert p.swim_speed == pytest.approx(0.969) and p.dt == 0.05
    assert p.noise_D == pytest.approx(3.252) and p.noise_D / D_SIM == pytest.approx(264.4, rel=1e-3)
    coarse = UnitSystem(length_m=2e-6)  # a 2 um unit: D in (2 um)^2 / (2 ms), half as many units
    assert sde_from_calibration(0.969e-3, 542e-12, units=coarse).noise_D == pytest.approx(3.252 / 2)
    with pytest.raises(ConfigError, match="diffusivity_m2_s"):
        sde_from_calibration(1e-3, -1e-13)


def test_a_calibration_record_is_the_sde_worlds_preset(tmp_path):
    # abf-sim --calibration FILE: the SDE world swims at the record's U and noise, the rest of sde.* as given
    from abf_ros.geometry.toy import bifurcation
    from sim_node.config import SimConfig, build_loop

    record = tmp_path / "calibration.json"
    record.write_text(json.dumps({"config": {"hematocrit": 0.1}, "result": {"U_m_s": 3.845e-4, "D_m2_s": 1.03e-11}}))
    loop = build_loop(SimConfig(calibration=str(record), sde=SDEParams(dt=0.05)), bifurcation())
    assert loop.world.params.swim_speed == pytest.approx(0.3845) and loop.world.params.dt == 0.05
    assert loop.world.params.noise_D == pytest.approx(6 * 1.03e-11 / 1e-9)  # 6 D in um^2/ms
    assert read_calibration(record)[:2] == (3.845e-4, 1.03e-11)
    record.write_text(json.dumps({"config": {}, "trials": []}))  # fewer than two trials: no result yet
    with pytest.raises(ConfigError, match="calibration"):
        build_loop(SimConfig(calibration=str(record)), bifurcation())


def test_integer_parameters_take_integral_floats_and_refuse_fractions():
    p = Param("episodes", 1, "episodes", (1, 10))
    assert p.validate("2.0") == 2 and p.validate(3.0) == 3 and isinstance(p.validate("2.0"), int)
    for bad in ("2.5", 2.5, "two", True):
        with pytest.raises(ConfigError, match="expected an integer in \\[1, 10\\]"):
            p.validate(bad)


def test_ros_args_are_checked_against_the_tables_before_rclpy(tmp_path):
    from abf_ros.params import ros_arg_overrides

    tables = {"a_node": (Param("speed", 0.2, "U", (0.0, 1.0)),), "b_node": (Param("count", 1, "n", (1, 9)),)}
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    speed: 0.5\n    other: 1\nb_node:\n  ros__parameters:\n"
                      "    count: 4.0\n")
    argv = ["--ros-args", "--params-file", str(params), "-p", "speed:=0.7", "-p", "use_sim_time:=true", "-r",
            "a:=b", "-p", "c_node:x:=1"]
    values, rest = ros_arg_overrides(argv, tables)
    assert values == {"speed": 0.7, "count": 4} and isinstance(values["count"], int)
    assert rest == ["--ros-args", "--params-file", str(params), "-p", "use_sim_time:=true", "-r", "a:=b", "-p",
                    "c_node:x:=1"]
    with pytest.raises(ConfigError, match="parameter='sped'"):
        ros_arg_overrides(["--ros-args", "-p", "sped:=1"], tables)
    with pytest.raises(ConfigError, match="count=10 is not allowed"):
        ros_arg_overrides(["--ros-args", "-p", "b_node:count:=10"], tables)
    params.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="--params-file"):
        ros_arg_overrides(["--ros-args", "--params-file", str(params)], tables)
