"""A node's ``Param`` table as ROS parameters (descriptors with description, units and range), and the command line
without its ``--ros-args`` part."""

from __future__ import annotations

from collections.abc import Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.node import Node

from abf_ros.errors import ConfigError
from abf_ros.params import Param

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def descriptor(p: Param, read_only: bool = True) -> ParameterDescriptor:
    unit = f" [{p.unit}]" if p.unit else ""
    d = ParameterDescriptor(name=p.name, type=_TYPES[type(p.default)], description=p.description + unit,
                            read_only=read_only)
    # A descriptor's range is inclusive: a low_open (lo, hi] is declared [lo, hi], and ``declare`` refuses lo
    # itself when it validates the value in force.
    if p.range is not None and isinstance(p.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]), to_value=float(p.range[1]))]
    elif p.range is not None and isinstance(p.default, int) and not isinstance(p.default, bool):
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    if p.choices:
        d.additional_constraints = f"one of: {', '.join(p.choices)}"
    return d


def declare(node: Node, params: Sequence[Param], read_only: bool = True) -> dict[str, object]:
    """Declare every parameter and return the values in force (validated again, for string choices)."""
    values: dict[str, object] = {}
    for p in params:
        node.declare_parameter(p.name, p.default, descriptor(p, read_only))
        values[p.name] = p.validate(node.get_parameter(p.name).value)
    return values


def own_args(argv: Sequence[str]) -> list[str]:
    """A command line without its ``--ros-args ... [--]`` parts: the flags argparse reads. rcl parses the ROS
    part to find its end; what it cannot parse is a ConfigError (one line), not rcl's traceback."""
    from rclpy.utilities import remove_ros_args

    try:
        return remove_ros_args(list(argv))
    except RuntimeError as e:  # rclpy's RCLInvalidROSArgsError
        ros = " ".join(argv[list(argv).index("--ros-args"):]) if "--ros-args" in argv else ""
        raise ConfigError("--ros-args", ros, f"arguments rcl can parse ({str(e).split(', at ')[0]})") from None
