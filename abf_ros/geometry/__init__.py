"""Capillary geometry as a signed distance function (SDF) on a uniform grid, and the flow through it."""

from abf_ros.geometry.grid import Grid, trilinear
from abf_ros.geometry.world import CapillaryFlow

__all__ = ["CapillaryFlow", "Grid", "trilinear"]
