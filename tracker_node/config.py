"""The tracker node's parameters (ROS parameters and command line)."""

from __future__ import annotations

from abf_ros.params import Param
from tracker_node.tracking import TrackerConfig

_T = TrackerConfig()

TRACKER_PARAMS: tuple[Param, ...] = (
    Param("calibration", "", "Camera calibration JSON (tracker_node.tracking; abf-calibrate writes one)"),
    Param("blob_sigma_px", _T.blob_sigma_px, "Expected width of the ABF's image (Gaussian sigma), pixels",
          (0.3, 100.0)),
    Param("min_snr", _T.min_snr, "A spot counts above this many robust noise levels", (1.0, 1e4)),
    Param("ambiguity_ratio", _T.ambiguity_ratio, "A second spot this strong relative to the first makes a frame "
          "ambiguous (nothing published)", (0.01, 1.0)),
    Param("time_source", "wall", "The clock frame stamps are checked against (msgs_schema.contract.TIME_RULE)",
          None, ("wall", "sim")),
)


def tracker_config(values: dict) -> TrackerConfig:
    return TrackerConfig(blob_sigma_px=float(values["blob_sigma_px"]), min_snr=float(values["min_snr"]),
                         ambiguity_ratio=float(values["ambiguity_ratio"]))
