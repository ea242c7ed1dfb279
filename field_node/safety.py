"""What keeps the coils safe whatever the rest of the loop does: input checks, a watchdog, enable and e-stop.

States (``FieldState``):

* DISABLED: not enabled; zero field until ``enable()``.
* IDLE: enabled, waiting for a fresh direction (none yet, or the watchdog's ramp has finished).
* ACTIVE: the field follows the latest direction.
* RAMPING_DOWN: the field falls linearly to zero, at 1 / ``ramp_time_s`` of full scale per second, because the
  watchdog tripped (then IDLE; a fresh direction resumes at once) or ``disable()`` was called (then DISABLED).
* ESTOP: zero field at once (the amplifiers open), latched: only ``reset()`` (to DISABLED) then ``enable()``
  bring the field back.

The watchdog drops the field when the controller goes quiet (no direction for ``watchdog_timeout_s``) or the
tracker does (no pose for ``watchdog_timeout_s``, once a first pose has been seen, so a bench without a tracker
can still drive the coils). A ramp starts at the moment the deadline passed, not when somebody next looks.

Time is always the caller's (simulated or wall-clock seconds, monotone), so all of this is testable without ROS.
The service methods return (success, message), as std_srvs/Trigger and SetBool answer.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from abf_ros.errors import MessageRejected, check_range

#: Directions shorter than this carry no heading (a policy's zero output, or noise): they are rejected.
MIN_DIRECTION_NORM = 1e-9


class FieldState(enum.StrEnum):
    DISABLED = "DISABLED"
    IDLE = "IDLE"
    ACTIVE = "ACTIVE"
    RAMPING_DOWN = "RAMPING_DOWN"
    ESTOP = "ESTOP"


@dataclass(frozen=True)
class SafetyEvent:
    """Something the operator should see in the log: a rejected or clamped input, a state change."""

    t_s: float
    kind: str
    """One of: rejected, clamped, watchdog, state."""
    detail: str


def checked_direction(p: object) -> np.ndarray:
    """Unit p from whatever arrived, or MessageRejected saying why (wrong shape, NaN/inf, zero vector).

    Huge but finite components are fine: we divide by the largest component before the norm, so nothing
    overflows.
    """
    try:
        v = np.asarray(p, dtype=float)
    except (TypeError, ValueError):
        raise MessageRejected(f"direction {p!r} is not numeric") from None
    if v.shape != (3,):
        raise MessageRejected(f"direction has shape {v.shape}, expected (3,)")
    if not np.all(np.isfinite(v)):
        raise MessageRejected(f"direction {v.tolist()} is not finite")
    big = float(np.max(np.abs(v)))
    if big < MIN_DIRECTION_NORM:
        raise MessageRejected(f"direction {v.tolist()} is a zero vector (|p| < {MIN_DIRECTION_NORM:g})")
    v = v / big
    return v / np.linalg.norm(v)


def checked_time(t_s: object, name: str = "t_s") -> float:
    """A finite time stamp in seconds, or MessageRejected."""
    try:
        t = float(t_s)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise MessageRejected(f"{name}={t_s!r} is not a number") from None
    if not math.isfinite(t):
        raise MessageRejected(f"{name}={t} is not finite")
    return t


class Safety:
    """The state machine above; ``envelope(t)`` in [0, 1] is the share of the commanded field allowed at t."""

    def __init__(self, watchdog_timeout_s: float, ramp_time_s: float, enabled: bool = True,
                 max_events: int = 1000) -> None:
        self.watchdog_timeout_s = check_range("watchdog_timeout_s", watchdog_timeout_s, 0.0, None, lo_open=True)
        self.ramp_time_s = check_range("ramp_time_s", ramp_time_s, 0.0, None)
        self.state = FieldState.IDLE if enabled else FieldState.DISABLED
        self.now_s: float | None = None
        """The newest time seen from any caller."""
        self.last_direction_s: float | None = None
        self.last_pose_s: float | None = None
        self._ramp_start_s = 0.0
        self._ramp_from = 0.0
        self._after_ramp = FieldState.IDLE
        self.events: deque[SafetyEvent] = deque(maxlen=max_events)
        """Recent events, oldest first; ``drain_events`` hands them to a logger once."""

    # -- feeds ------------------------------------------------------------------------------------------------
    def on_direction(self, t_s: float) -> None:
        """An accepted direction stamped t_s: feeds the controller watchdog and (re)activates an enabled field."""
        self._advance(t_s)
        self.last_direction_s = t_s if self.last_direction_s is None else max(self.last_direction_s, t_s)
        fresh = self._deadline() is None or self._deadline() > self.now_s
        resumable = self.state is FieldState.IDLE or (
            self.state is FieldState.RAMPING_DOWN and self._after_ramp is FieldState.IDLE)
        if resumable and fresh:
            self._set(FieldState.ACTIVE, "fresh direction")

    def on_pose(self, t_s: float) -> None:
        """A pose stamped t_s: feeds the tracking watchdog (armed from the first pose on)."""
        self._advance(t_s)
        self.last_pose_s = t_s if self.last_pose_s is None else max(self.last_pose_s, t_s)

    def update(self, t_s: float) -> FieldState:
        """Bring the state up to time t_s (trip the watchdog, finish ramps) and return it."""
        self._advance(t_s)
        return self.state

    def envelope(self, t_s: float) -> float:
        """Share of the commanded field allowed at t_s, in [0, 1] (call ``update`` first)."""
        if self.state is FieldState.ACTIVE:
            return 1.0
        if self.state is FieldState.RAMPING_DOWN:
            return self._ramp_value(t_s)
        return 0.0

    # -- services ---------------------------------------------------------------------------------------------
    def enable(self) -> tuple[bool, str]:
        if self.state is FieldState.ESTOP:
            return False, "emergency stop is latched: reset first, then enable"
        if self.state is FieldState.DISABLED:
            self._set(FieldState.IDLE, "enabled")
            return True, "enabled; the field comes on with the next direction"
        if self.state is FieldState.RAMPING_DOWN:
            self._after_ramp = FieldState.IDLE
            return True, "enabled; the field comes back on with the next direction"
        return True, f"already enabled ({self.state.value})"

    def disable(self) -> tuple[bool, str]:
        if self.state is FieldState.ACTIVE:
            self._start_ramp(self.now_s or 0.0, 1.0, FieldState.DISABLED, "disabled")
            return True, f"disabled; ramping down over {self.ramp_time_s:g} s"
        if self.state is FieldState.RAMPING_DOWN:
            self._after_ramp = FieldState.DISABLED
            return True, "disabled; already ramping down"
        if self.state is FieldState.IDLE:
            self._set(FieldState.DISABLED, "disabled")
            return True, "disabled"
        return True, f"already off ({self.state.value})"

    def estop(self) -> tuple[bool, str]:
        self._set(FieldState.ESTOP, "emergency stop")
        return True, "emergency stop: field zero, latched until reset and enable"

    def reset(self) -> tuple[bool, str]:
        if self.state is FieldState.ESTOP:
            self._set(FieldState.DISABLED, "reset after emergency stop")
            return True, "reset; call enable to turn the field back on"
        return True, f"nothing to reset ({self.state.value})"

    def drain_events(self) -> list[SafetyEvent]:
        out = list(self.events)
        self.events.clear()
        return out

    def record(self, kind: str, detail: str) -> None:
        self.events.append(SafetyEvent(self.now_s if self.now_s is not None else math.nan, kind, detail))

    # -- internals --------------------------------------------------------------------------------------------
    def _deadline(self) -> float | None:
        """The time the watchdog trips unless fed again: the earlier of the two feeds' deadlines."""
        feeds = [t for t in (self.last_direction_s, self.last_pose_s) if t is not None]
        return min(feeds) + self.watchdog_timeout_s if feeds else None

    def _advance(self, t_s: float) -> None:
        self.now_s = t_s if self.now_s is None else max(self.now_s, t_s)
        if self.state is FieldState.ACTIVE:
            deadline = self._deadline()
            if deadline is not None and self.now_s >= deadline:
                quiet = "controller" if deadline == self.last_direction_s + self.watchdog_timeout_s else "tracker"
                self.record("watchdog", f"no message from the {quiet} for {self.watchdog_timeout_s:g} s")
                self._start_ramp(deadline, 1.0, FieldState.IDLE, "watchdog")
        if self.state is FieldState.RAMPING_DOWN and self._ramp_value(self.now_s) <= 0.0:
            self._set(self._after_ramp, "ramp finished")

    def _ramp_value(self, t_s: float) -> float:
        if self.ramp_time_s == 0.0:
            return 0.0
        return float(np.clip(self._ramp_from - (t_s - self._ramp_start_s) / self.ramp_time_s, 0.0, 1.0))

    def _start_ramp(self, t_s: float, start: float, after: FieldState, why: str) -> None:
        self._ramp_start_s, self._ramp_from, self._after_ramp = t_s, start, after
        self._set(FieldState.RAMPING_DOWN, why)
        if self._ramp_value(self.now_s if self.now_s is not None else t_s) <= 0.0:
            self._set(after, "ramp finished")

    def _set(self, state: FieldState, why: str) -> None:
        if state is not self.state:
            self.record("state", f"{self.state.value} -> {state.value} ({why})")
            self.state = state


class SilenceWatchdog:
    """The safe state that needs no simulation time and no other node: on the steady wall clock, the field falls to
    zero within max(2 control periods, 2 ``min_timeout_s``) of the last fresh direction, in any mode (20 ms: so
    that with the node's 5 ms tick and the message's way out it is at zero within max(2 periods, 50 ms)).

    It trips once the controller has been silent for max(the control period, ``min_timeout_s``), the period
    estimated from the gaps between directions (so a slow world, whose control steps take minutes, is not
    mistaken for a dead controller), and then ramps the field linearly to zero over the same time. A fresh
    direction restores full field at once. Times are the caller's steady seconds.
    """

    def __init__(self, min_timeout_s: float = 0.02, smoothing: float = 0.2) -> None:
        self.min_timeout_s = check_range("min_timeout_s", min_timeout_s, 0.0, None, lo_open=True)
        self.smoothing = check_range("smoothing", smoothing, 0.0, 1.0, lo_open=True)
        self.period_s = 0.0
        """Smoothed gap between fresh directions, seconds (0 until two have arrived)."""
        self.last_s: float | None = None

    def feed(self, now_s: float) -> None:
        """A fresh direction arrived at steady time ``now_s``."""
        if self.last_s is not None:
            gap = max(0.0, now_s - self.last_s)
            self.period_s = gap if self.period_s == 0.0 else self.period_s + self.smoothing * (gap - self.period_s)
        self.last_s = now_s

    @property
    def timeout_s(self) -> float:
        return max(self.period_s, self.min_timeout_s)

    def envelope(self, now_s: float) -> float:
        """Share of the field allowed at ``now_s``: 1 until the trip, then down to 0 over ``timeout_s``."""
        if self.last_s is None:
            return 1.0
        silent = now_s - self.last_s - self.timeout_s
        return float(np.clip(1.0 - silent / self.timeout_s, 0.0, 1.0))

    def tripped(self, now_s: float) -> bool:
        return self.last_s is not None and now_s - self.last_s >= self.timeout_s
