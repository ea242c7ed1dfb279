"""The tracker node's configuration (ROS parameters and command line): the tracker's and the node's own."""

from __future__ import annotations

from dataclasses import dataclass

from abf_ros.params import Param, build, params_of, setting
from tracker_node.tracking import TrackerConfig


@dataclass(frozen=True)
class TrackerNodeConfig:
    """The calibration the node loads and the clock it checks frame stamps against."""

    calibration: str = setting("", "Camera calibration JSON (tracker_node.tracking; abf-calibrate writes one)")
    time_source: str = setting("wall", "The clock frame stamps are checked against (msgs_schema.contract."
                               "TIME_RULE)", choices=("wall", "sim"))


TRACKER_PARAMS: tuple[Param, ...] = params_of(TrackerNodeConfig) + params_of(TrackerConfig)


def tracker_config(values: dict) -> TrackerConfig:
    return build(TrackerConfig, values)
