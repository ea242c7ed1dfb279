"""Parameter tables, ranges and the unit mapping."""

from __future__ import annotations

import argparse
import math

import pytest

from abf_ros.errors import ConfigError, check_range
from abf_ros.params import Param, add_arguments, overrides_from_args, resolve
from abf_ros.units import PAPER_UNITS, UnitSystem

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
