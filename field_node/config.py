"""The field node's parameters: one per ``FieldDriverConfig`` field, with its description, unit and range."""

from __future__ import annotations

import dataclasses

from abf_ros.params import Param
from field_node.driver import FieldDriverConfig


def _params() -> tuple[Param, ...]:
    defaults = FieldDriverConfig()
    return tuple(Param(f.name, getattr(defaults, f.name), f.metadata["description"], f.metadata.get("range"))
                 for f in dataclasses.fields(FieldDriverConfig))


FIELD_NODE = "field_node"
"""The node's ROS name (params files address it)."""

DRIVER_PARAMS: tuple[Param, ...] = _params()

FIELD_PARAMS: tuple[Param, ...] = DRIVER_PARAMS + (
    Param("time_source", "sim", "The clock that direction stamps are checked against (msgs_schema.contract."
          "TIME_RULE): sim, the simulator's /clock; wall, the system clock that a lab's tracker stamps with", None,
          ("sim", "wall")),
    Param("coil_rate", 0.0, "Also publish B(t) and the coil set points this many times a second on the "
          "steady clock, Hz (0: once per control step only). A coil driver needs a stream at many samples per "
          "field turn: hardware runs (time_source wall) use 200 Hz for a 10 Hz field", (0.0, 5000.0)),
)


def driver_config(values: dict) -> FieldDriverConfig:
    return FieldDriverConfig(**{p.name: values[p.name] for p in DRIVER_PARAMS})
