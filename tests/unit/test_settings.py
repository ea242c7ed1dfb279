"""One configuration mechanism: config dataclasses of ``setting`` fields give the ROS parameters (dotted names for
nested configs), the command-line flags and the params-file keys, all from the same fields."""

from __future__ import annotations

import argparse
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import pytest

from abf_ros.errors import ConfigError
from abf_ros.params import (
    Param,
    add_arguments,
    build,
    overrides_from_args,
    params_of,
    resolve,
    ros_arg_overrides,
    values_of,
)
from abf_ros.sde_params import SDEParams
from abf_ros.units import D_SIM
from sim_node.config import SIM_NODE, SIM_PARAMS, SimConfig
from sim_node.worlds.dpd.config import DPDWorldConfig

ROOT = Path(__file__).resolve().parents[2]


def test_nested_configs_give_dotted_names_with_the_nested_default():
    rows = {p.name: p for p in SIM_PARAMS}
    assert {"sde.swim_speed", "sde.noise_D", "sde.t_max", "dpd.box", "dpd.device", "world", "seed"} <= set(rows)
    assert not {"swim_speed", "noise_D", "dpd_box"} & set(rows)
    assert rows["sde.noise_D"].default == D_SIM != SDEParams().noise_D  # the simulator's blood noise, not training's
    assert rows["sde.swim_speed"].default == SDEParams().swim_speed and rows["dpd.box"].default == "24,16,16"
    assert rows["sde.swim_speed"].range == (0.0, 100.0) and rows["dpd.device"].choices == ("cpu", "cuda:0")
    assert [p.name for p in params_of(DPDWorldConfig, "dpd.")] == [n for n in rows if n.startswith("dpd.")]


def test_build_gives_the_typed_config_and_values_of_inverts_it():
    values = resolve(SIM_PARAMS, {"sde.swim_speed": "0.3", "dpd.density": 3, "episodes": 2})
    config = build(SimConfig, values)
    assert isinstance(config.sde, SDEParams) and isinstance(config.dpd, DPDWorldConfig)
    assert config.sde.swim_speed == 0.3 and config.sde.noise_D == D_SIM and config.dpd.density == 3.0
    assert config.episodes == 2 and values_of(config) == values
    assert build(SimConfig, resolve(SIM_PARAMS)) == SimConfig()


@pytest.mark.parametrize("text", [
    "sim_node:\n  ros__parameters:\n    episodes: 3\n    sde:\n      swim_speed: 0.3\n    dpd: {box: ''}\n",
    "/**:\n  ros__parameters:\n    episodes: 3\n    sde.swim_speed: 0.3\n    dpd.box: ''\n",
])
def test_a_params_file_nested_or_dotted_gives_the_same_values(tmp_path, text):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    values, rest = ros_arg_overrides(["--episodes", "1", "--ros-args", "--params-file", str(path)],
                                     {SIM_NODE: SIM_PARAMS})
    assert values == {"episodes": 3, "sde.swim_speed": 0.3, "dpd.box": ""}
    assert rest == ["--ros-args", "--params-file", str(path)]  # what rclpy still gets; our flags are argparse's


def test_a_dotted_ros_arg_is_checked_against_the_table():
    values, rest = ros_arg_overrides(["--ros-args", "-p", "sim_node:sde.t_max:=20", "-p", "sde.substeps:=4"],
                                     {SIM_NODE: SIM_PARAMS})
    assert values == {"sde.t_max": 20.0, "sde.substeps": 4} and rest == ["--ros-args"]
    with pytest.raises(ConfigError, match="parameter='swim_speed' is not allowed: expected one of .*sde.swim_speed"):
        ros_arg_overrides(["--ros-args", "-p", "swim_speed:=0.3"], {SIM_NODE: SIM_PARAMS})


def test_the_flag_of_a_dotted_name_and_its_help():
    parser = argparse.ArgumentParser()
    add_arguments(parser, SIM_PARAMS)
    args = parser.parse_args(["--sde.swim-speed", "0.3", "--sde.noise-D", "0.1", "--dpd.box", ""])
    assert overrides_from_args(args, SIM_PARAMS) == {"sde.swim_speed": 0.3, "sde.noise_D": 0.1, "dpd.box": ""}
    assert "--sde.t-max" in parser.format_help() and "--swim-speed" not in parser.format_help()


@pytest.mark.parametrize(("name", "value", "message"), [
    ("sde.substeps", 2.5, "sde.substeps=2.5 is not allowed: expected an integer in [1, 10000]"),
    ("sde.swim_speed", "fast", "sde.swim_speed='fast' is not allowed: expected a number in [0, 100]"),
    ("dpd.device", "gpu", "dpd.device='gpu' is not allowed: expected one of cpu, cuda:0"),
])
def test_a_wrong_value_names_the_dotted_field(name, value, message):
    with pytest.raises(ConfigError) as e:
        resolve(SIM_PARAMS, {name: value})
    assert str(e.value) == message


def test_descriptors_carry_unit_and_range():
    from rcl_interfaces.msg import ParameterType

    from abf_ros.ros.params import descriptor

    rows = {p.name: p for p in SIM_PARAMS}
    d = descriptor(rows["sde.swim_speed"])
    assert d.name == "sde.swim_speed" and d.type == ParameterType.PARAMETER_DOUBLE and "[U_in]" in d.description
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.0, 100.0)
    i = descriptor(rows["sde.substeps"])
    assert (i.integer_range[0].from_value, i.integer_range[0].to_value) == (1, 10_000)
    assert descriptor(rows["dpd.device"]).additional_constraints == "one of: cpu, cuda:0"


def test_own_args_leave_out_every_ros_args_part():
    from abf_ros.ros.params import own_args

    argv = ["--episodes", "2", "--ros-args", "-p", "sde.dt:=1", "--", "--seed", "3", "--ros-args", "-r", "a:=b"]
    assert own_args(argv) == ["--episodes", "2", "--seed", "3"]


def test_every_node_table_comes_from_a_config_dataclass():
    from coil_node.config import COIL_PARAMS, CoilConfig
    from field_node.config import FIELD_PARAMS, FieldNodeConfig
    from field_node.driver import FieldDriverConfig
    from policy_node.config import POLICY_PARAMS, PolicyConfig
    from sim_node.lab.config import LAB_PARAMS, LabConfig
    from tracker_node.config import TRACKER_PARAMS, TrackerNodeConfig
    from tracker_node.tracking import TrackerConfig

    assert SIM_PARAMS == params_of(SimConfig) and POLICY_PARAMS == params_of(PolicyConfig)
    assert FIELD_PARAMS == params_of(FieldDriverConfig) + params_of(FieldNodeConfig)
    assert COIL_PARAMS == params_of(CoilConfig) and LAB_PARAMS == params_of(LabConfig)
    assert TRACKER_PARAMS == params_of(TrackerNodeConfig) + params_of(TrackerConfig)
    assert {p.name for p in LAB_PARAMS} >= {"sde.noise_D", "sde.dt", "fps"}
    for table in (SIM_PARAMS, POLICY_PARAMS, FIELD_PARAMS, COIL_PARAMS, LAB_PARAMS, TRACKER_PARAMS):
        assert all(p.description and "\n" not in p.description for p in table)


def test_vracer_environment_fields_are_sdeparams_own():
    from policy_node.rl.config import SDE_FIELDS, VRacerConfig

    sde = {f.name: f for f in dataclasses.fields(SDEParams)}
    for f in dataclasses.fields(VRacerConfig):
        assert f.metadata["description"] and "\n" not in f.metadata["description"], f.name  # one-line docs
        if f.name in SDE_FIELDS:
            assert (f.default, dict(f.metadata)) == (sde[f.name].default, dict(sde[f.name].metadata)), f.name
    assert VRacerConfig(noise_D=0.3).sde_params() == SDEParams(noise_D=0.3)


def test_a_policy_file_loads_without_the_simulator():
    code = ("import sys; from policy_node.rl.policy import read_policy_file, SHIPPED_DIR; "
            "from policy_node.rl.config import VRacerConfig; "
            "d = read_policy_file(SHIPPED_DIR / 'retina-vracer.pt'); c = VRacerConfig.from_dict(d['config']); "
            "assert c.to_dict() == {**c.to_dict(), **d['config']}; "
            "assert not [m for m in sys.modules if m.split('.')[0] == 'sim_node'], 'sim_node imported'")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-2000:]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"dt": 0.0}, "dt=0.0 is not allowed: expected a number in (0, 1000]"),
    ({"substeps": 2.5}, "substeps=2.5 is not allowed: expected an integer in [1, 10000]"),
    ({"noise_D": "loud"}, "noise_D='loud' is not allowed: expected a number in [0, 1000]"),
])
def test_a_config_built_in_code_is_held_to_its_settings(kwargs, message):
    with pytest.raises(ConfigError) as e:
        SDEParams(**kwargs)
    assert str(e.value) == message
    assert SDEParams(target_radius=0.0).target_radius == 0.0  # a release from the target: allowed


def test_a_low_open_range_leaves_out_its_low_end():
    from abf_ros.ros.params import descriptor

    rate = Param("rate", 0.5, "A rate", (0.0, 1.0), low_open=True)
    assert rate.validate(1.0) == 1.0 and rate.validate("1e-9") == 1e-9
    with pytest.raises(ConfigError) as e:
        rate.validate(0.0)
    assert str(e.value) == "rate=0.0 is not allowed: expected a number in (0, 1]"
    d = descriptor(rate)  # a descriptor's range is inclusive; declare() refuses 0 when it validates
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.0, 1.0)
    count = Param("count", 1, "A count", (1, math.inf))
    assert count.validate(2**60 + 1) == 2**60 + 1  # exact, not through a float
    with pytest.raises(ConfigError, match=r"count=0 is not allowed: expected an integer in \[1, inf\)"):
        count.validate(0)


def test_a_config_holds_its_settings_types():
    assert type(SDEParams(substeps=10.0).substeps) is int and type(SDEParams(dt=1).dt) is float


def _configs():
    from abf_app.evaluation import EvalConfig
    from policy_node.rl.config import VRacerConfig
    from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem, RBCParameters
    from sim_node.worlds.starts import StartConfig

    return (SDEParams, VRacerConfig, StartConfig, EvalConfig, DPDParams, DPDUnitSystem, RBCParameters)


@pytest.mark.parametrize("cls", _configs(), ids=lambda c: c.__name__)
def test_every_range_of_a_config_is_its_settings(cls):
    """Just outside each setting's range (its low end itself where that is open) is refused, in one line naming
    the field, the value and the range: the rule lives in the setting, not in a hand-written check."""
    ranged = [f for f in dataclasses.fields(cls) if f.metadata.get("range")]
    assert ranged
    for f in ranged:
        lo, hi = f.metadata["range"]
        bad = [lo if f.metadata["low_open"] else lo - 1] + ([hi + 1] if hi < math.inf else [])
        for value in bad:
            with pytest.raises(ConfigError) as e:
                cls(**{f.name: value})
            assert e.value.field == f.name and e.value.value == value and "\n" not in str(e.value), f.name
            assert f"{lo:g}, {hi:g}" in str(e.value), str(e.value)
        assert "\n" not in f.metadata["description"], f.name
