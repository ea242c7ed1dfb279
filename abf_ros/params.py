"""Parameter tables shared by a node's ROS parameters and its command line.

A node lists its parameters once as ``Param`` rows (name, default, description with units, range). The ROS side
(``abf_ros.ros.params``) declares them with descriptors so rclpy itself enforces the ranges; the command line
(``add_arguments``) offers the same names as ``--flags`` so ``abf-sim --swim-speed 0.3`` and
``abf-sim --ros-args -p swim_speed:=0.3`` mean the same. Plain data: no rclpy here.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass

from abf_ros.errors import ConfigError


@dataclass(frozen=True)
class Param:
    name: str
    default: float | int | str | bool
    description: str
    """What it means, with units."""
    range: tuple[float, float] | None = None
    """Inclusive [lo, hi] for numbers."""
    choices: tuple[str, ...] | None = None
    """Allowed values for strings."""

    def validate(self, value: object) -> float | int | str | bool:
        kind = type(self.default)
        if kind is bool:
            if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
                value = value.lower() in ("true", "1")
            if not isinstance(value, bool):
                raise ConfigError(self.name, value, "true or false")
            return value
        if kind in (int, float):
            try:
                v = kind(value)
            except (TypeError, ValueError):
                raise ConfigError(self.name, value, f"a number{self._range_text()}") from None
            if kind is float and v != v:
                raise ConfigError(self.name, value, f"a finite number{self._range_text()}")
            if self.range is not None and not self.range[0] <= v <= self.range[1]:
                raise ConfigError(self.name, value, f"a number{self._range_text()}")
            return v
        v = str(value)
        if self.choices is not None and v not in self.choices:
            raise ConfigError(self.name, value, f"one of {', '.join(self.choices)}")
        return v

    def _range_text(self) -> str:
        return "" if self.range is None else f" in [{self.range[0]:g}, {self.range[1]:g}]"


def add_arguments(parser: argparse.ArgumentParser, params: Sequence[Param]) -> None:
    """One ``--flag`` per parameter, with its description, default and range in the help."""
    for p in params:
        flag = "--" + p.name.replace("_", "-")
        extra = p._range_text() if p.range else (f" (one of: {', '.join(p.choices)})" if p.choices else "")
        help_text = f"{p.description}{extra}. Default: {p.default if p.default != '' else 'empty'}."
        if isinstance(p.default, bool):
            parser.add_argument(flag, dest=p.name, action=argparse.BooleanOptionalAction, default=None,
                                help=help_text)
        else:
            parser.add_argument(flag, dest=p.name, default=None, help=help_text,
                                metavar=p.name.upper(), choices=p.choices)


def overrides_from_args(args: argparse.Namespace, params: Sequence[Param]) -> dict[str, object]:
    """Validated values for the flags the user actually gave."""
    out: dict[str, object] = {}
    for p in params:
        v = getattr(args, p.name, None)
        if v is not None:
            out[p.name] = p.validate(v)
    return out


def resolve(params: Sequence[Param], overrides: dict[str, object] | None = None) -> dict[str, object]:
    """Defaults with validated overrides: the configuration a library-side caller (no ROS) sees."""
    overrides = dict(overrides or {})
    known = {p.name for p in params}
    unknown = set(overrides) - known
    if unknown:
        raise ConfigError("parameter", sorted(unknown)[0], f"one of {', '.join(sorted(known))}")
    return {p.name: p.validate(overrides.get(p.name, p.default)) for p in params}
