"""Parameter tables shared by a node's ROS parameters and its command line.

A node declares its configuration once, as a dataclass of ``setting`` fields (nested config dataclasses give
dotted names such as ``sde.swim_speed``); ``params_of`` turns it into ``Param`` rows. The ROS side
(``abf_ros.ros.params``) declares them with descriptors so rclpy itself enforces the ranges; the command line
(``add_arguments``) offers the same names as ``--flags`` and a params file the same keys, nested or dotted, so
``abf-sim --sde.swim-speed 0.3``, ``abf-sim --ros-args -p sde.swim_speed:=0.3`` and
``sim_node: {ros__parameters: {sde: {swim_speed: 0.3}}}`` mean the same. Plain data: no rclpy here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from abf_ros.errors import ConfigError


@dataclass(frozen=True)
class Param:
    name: str
    default: float | int | str | bool
    description: str
    """What it means, with units."""
    range: tuple[float, float] | None = None
    """[lo, hi] for numbers, inclusive unless ``low_open``; hi = math.inf for no upper bound."""
    choices: tuple[str, ...] | None = None
    """Allowed values for strings."""
    unit: str = ""
    """The unit of a number ("" where it has none or the description says it)."""
    low_open: bool = False
    """The range leaves out its low end, (lo, hi]: a rate, a step or a scale that must be positive."""

    @property
    def flag(self) -> str:
        """The command-line spelling: ``sde.swim_speed`` is ``--sde.swim-speed``."""
        return "--" + self.name.replace("_", "-")

    def validate(self, value: object) -> float | int | str | bool:
        kind = type(self.default)
        if kind is bool:
            if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
                value = value.lower() in ("true", "1")
            if not isinstance(value, bool):
                raise ConfigError(self.name, value, "true or false")
            return value
        if kind in (int, float):
            what = "an integer" if kind is int else "a number"
            try:
                if isinstance(value, bool):
                    raise TypeError
                x = float(value)  # "2.0" and 2.0 are the integer 2; 2.5 is no integer
                if kind is float:
                    v = x
                elif x.is_integer():
                    v = int(value) if hasattr(value, "__index__") else int(x)  # an integer stays exact
                else:
                    v = None
            except (TypeError, ValueError, OverflowError):
                v = None
            if v is None:
                raise ConfigError(self.name, value, f"{what}{self._range_text()}")
            if kind is float and v != v:
                raise ConfigError(self.name, value, f"a finite number{self._range_text()}")
            lo, hi = self.range or (-math.inf, math.inf)
            if not (lo < v if self.low_open else lo <= v) or v > hi:
                raise ConfigError(self.name, value, f"{what}{self._range_text()}")
            return v
        v = str(value)
        if self.choices is not None and v not in self.choices:
            raise ConfigError(self.name, value, f"one of {_choices_text(self.choices)}")
        return v

    def _range_text(self) -> str:
        if self.range is None:
            return ""
        lo, hi = self.range
        return f" in {'(' if self.low_open else '['}{lo:g}, {hi:g}{')' if hi == math.inf else ']'}"


def _choices_text(choices: Sequence[str]) -> str:
    return ", ".join(c or "''" for c in choices)  # an allowed empty string shows as ''


def setting(default: Any, description: str, unit: str = "", range: tuple[float, float] | None = None,  # noqa: A002
            choices: tuple[str, ...] | None = None, low_open: bool = False) -> Any:
    """A config dataclass field that is also a parameter: its metadata is what ``params_of`` turns into a
    ``Param`` row (the ROS descriptor, the ``--flag`` and the params-file key all come from it). ``range``:
    [lo, hi] (hi = math.inf: no upper bound), (lo, hi] with ``low_open``."""
    metadata = {"description": description, "unit": unit, "range": range, "choices": choices, "low_open": low_open}
    return dataclasses.field(default=default, metadata=metadata)


def setting_of(cls: type, name: str) -> Any:
    """The ``setting`` field ``name`` of the config dataclass ``cls`` again (its default, description, unit and
    range), for a config that must keep a flat field of its own (a saved file's format) without repeating it."""
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return setting(f.default, **f.metadata)


def params_of(cls: type, prefix: str = "", defaults: object | None = None) -> tuple[Param, ...]:
    """One ``Param`` per ``setting`` field of the config dataclass ``cls``; a field whose default is itself a
    config dataclass contributes its own rows under ``name.`` with that default's values (ROS 2 params files
    nest those keys). ``defaults``: the instance whose values are the rows' defaults (``cls()``)."""
    rows: list[Param] = []
    defaults = cls() if defaults is None else defaults
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            rows += params_of(type(value), f"{prefix}{f.name}.", value)
        elif "description" in f.metadata:
            m = f.metadata
            rows.append(Param(prefix + f.name, value, m["description"], m.get("range"), m.get("choices"),
                              m.get("unit", ""), m.get("low_open", False)))
    return tuple(rows)


def build(cls: type, values: dict[str, object], prefix: str = "", defaults: object | None = None) -> Any:
    """The config dataclass ``cls`` from ``resolve``d values keyed as ``params_of(cls, prefix)`` names them; a
    name not in ``values`` keeps its default."""
    defaults = cls() if defaults is None else defaults
    kwargs: dict[str, object] = {}
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            kwargs[f.name] = build(type(value), values, f"{prefix}{f.name}.", value)
        elif prefix + f.name in values:
            kwargs[f.name] = values[prefix + f.name]
    return dataclasses.replace(defaults, **kwargs)


def check_settings(config: object) -> None:
    """ConfigError (one line) for the first ``setting`` field of ``config`` outside its type, range or choices:
    a config dataclass's ``__post_init__``, so a config built in code is held to its parameters' rules. A value
    is kept as its setting's type (an integer setting given 2.0 holds 2). Nested configs check themselves; a
    setting of a tuple (layer widths, noise levels) is its config's own rule."""
    for f in dataclasses.fields(config):
        m = f.metadata
        if "description" in m and isinstance(f.default, (bool, int, float, str)):
            p = Param(f.name, f.default, m["description"], m["range"], m["choices"], m["unit"], m["low_open"])
            object.__setattr__(config, f.name, p.validate(getattr(config, f.name)))


def values_of(config: object, prefix: str = "") -> dict[str, object]:
    """The inverse of ``build``: a config dataclass as the dotted name -> value mapping of its settings."""
    out: dict[str, object] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update(values_of(value, f"{prefix}{f.name}."))
        elif "description" in f.metadata:
            out[prefix + f.name] = value
    return out


def add_arguments(parser: argparse.ArgumentParser, params: Sequence[Param]) -> None:
    """One ``--flag`` per parameter, with its description, default and range in the help."""
    for p in params:
        flag = p.flag
        extra = p._range_text() if p.range else (f" (one of: {_choices_text(p.choices)})" if p.choices else "")
        unit = f", {p.unit}" if p.unit else ""
        help_text = f"{p.description}{unit}{extra}. Default: {p.default if p.default != '' else 'empty'}."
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


#: Parameters rclpy declares on every node itself.
ROS_OWN_PARAMS = ("use_sim_time",)


def ros_arg_overrides(argv: Sequence[str], tables: dict[str, Sequence[Param]]) -> tuple[dict[str, object], list[str]]:
    """Validated values for the nodes' parameters (``tables``: node name -> its Param table) from the
    ``--ros-args`` part of ``argv``: ``--params-file FILE`` first, then each ``-p [node:]name:=value``, as rcl
    applies them; and the ``--ros-args`` part without the ``-p`` items so read (what rclpy still gets).

    Checked here, against the tables, so that a wrong type or range is one line naming the parameter instead of
    rclpy's 25-line exception; the values are of the declared type and reach the nodes as overrides, which take
    precedence over rcl's own reading of a params file. A ``-p`` for a name no table has is refused (a typo would
    otherwise be ignored); a file may hold other nodes' parameters too.
    """
    from_file: dict[str, object] = {}
    from_p: dict[str, object] = {}
    rest: list[str] = []
    in_ros = False
    it = iter(argv)
    for arg in it:
        if arg in ("--ros-args", "--"):
            in_ros = arg == "--ros-args"
            if in_ros:
                rest.append(arg)
            continue
        if not in_ros:
            continue  # the node's own flags: argparse reads those
        if arg in ("-p", "--param"):
            item = next(it, "")
            name, sep, text = item.partition(":=")
            node, _, name = name.rpartition(":")
            mine = [n for n in tables if not node or node.strip("/").split("/")[-1] == n]
            if not sep or not name:
                raise ConfigError("--ros-args -p", item, "name:=value")
            if name in ROS_OWN_PARAMS or not mine:
                rest += [arg, item]
                continue
            if not any(p.name == name for n in mine for p in tables[n]):
                names = sorted({p.name for n in mine for p in tables[n]})
                raise ConfigError("parameter", name, f"one of {', '.join(names)}")
            try:
                from_p[name] = yaml.safe_load(text) if text else ""
            except yaml.YAMLError:
                from_p[name] = text
            continue
        elif arg == "--params-file":
            path = next(it, "")
            rest += [arg, path]
            for n, table in tables.items():
                known = {p.name for p in table}
                from_file.update({k: v for k, v in _params_file(path, n).items() if k in known})
            continue
        rest.append(arg)
    by_name = {p.name: p for table in tables.values() for p in table}
    return {k: by_name[k].validate(v) for k, v in {**from_file, **from_p}.items()}, rest


def _params_file(path: str, node: str) -> dict[str, object]:
    """The ``ros__parameters`` of the file's sections that apply to ``node`` (``/**``, ``node``, ``/ns/node``),
    nested keys flattened to dotted names as rcl does (``sde: {swim_speed: 0.3}`` is ``sde.swim_speed``)."""
    allowed = "a readable YAML file of '<node or /**>: ros__parameters: {name: value}'"
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        why = getattr(e, "strerror", None) or type(e).__name__
        raise ConfigError("--params-file", path, f"{allowed} ({why})") from None
    if not isinstance(data, dict):
        raise ConfigError("--params-file", path, allowed)
    out: dict[str, object] = {}
    for key, section in data.items():
        last = str(key).strip("/").split("/")[-1]
        if last in ("**", node) and isinstance(section, dict):
            values = section.get("ros__parameters", {})
            if not isinstance(values, dict):
                raise ConfigError("--params-file", path, allowed)
            out.update(_flatten(values))
    return out


def _flatten(values: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in values.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
