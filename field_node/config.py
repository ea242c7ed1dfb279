"""The field node's parameters."""

from __future__ import annotations

from abf_ros.params import Param
from field_node.field import PAPER_FREQUENCY_HZ, PAPER_MAGNITUDE_T

FIELD_PARAMS: tuple[Param, ...] = (
    Param("magnitude", PAPER_MAGNITUDE_T, "Field magnitude B, tesla (paper: 3 mT)", (0.0, 0.1)),
    Param("frequency", PAPER_FREQUENCY_HZ, "Rotation frequency f, Hz (paper: 1 kHz)", (0.0, 1e5)),
    Param("enabled", True, "Whether the field is on; off means the ABF does not swim (a passive tracer)"),
)
