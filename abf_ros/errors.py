"""One error hierarchy, so callers can catch everything of ours at once and users read the offending value."""

from __future__ import annotations

from typing import Any


class AbfError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(AbfError, ValueError):
    """A configuration value is out of its allowed range; the message names field, value and range."""

    def __init__(self, field: str, value: Any, allowed: str) -> None:
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}={value!r} is not allowed: expected {allowed}")


class GeometryError(AbfError):
    """A geometry (SDF, mesh, mask) cannot become a usable world."""


class FlowError(AbfError):
    """The Stokes flow cannot be computed or loaded."""


class MessageRejected(AbfError):
    """A ROS message failed validation; nodes count it by ``reason``, log it (throttled) and keep running."""

    def __init__(self, detail: str, reason: str = "invalid") -> None:
        self.reason = reason
        """A short, fixed key (non-finite, frame, stale, ahead, order, ...): rejections are counted per reason."""
        super().__init__(detail)


class RecordingError(AbfError):
    """A recording cannot be written or read."""


class LoopError(AbfError):
    """The closed loop cannot proceed (for example, an answer never arrived in lockstep mode)."""


class Interrupted(AbfError):
    """Ctrl-C or SIGTERM asked the run to stop; raised between steps of long work (``abf_ros.interrupt``)."""


def check_range(field: str, value: float, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False) -> float:
    """Validate a scalar against an interval and return it as float, raising ConfigError otherwise."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(field, value, _interval(lo, hi, lo_open, hi_open)) from None
    bad = v != v  # NaN
    if lo is not None:
        bad |= v <= lo if lo_open else v < lo
    if hi is not None:
        bad |= v >= hi if hi_open else v > hi
    if bad:
        raise ConfigError(field, value, _interval(lo, hi, lo_open, hi_open))
    return v


def _interval(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    a = "-inf" if lo is None else f"{lo:g}"
    b = "inf" if hi is None else f"{hi:g}"
    return f"a finite number in {left}{a}, {b}{right}"
