"""The coil driver's whole behaviour without ROS or I/O: set points in, limited currents and a safety state out.

The driver trusts nobody upstream: whatever arrives on /field/coils, what it sends the amplifier is within its
own hardware limits, checked in this order:

1. per coil current: |I_i| <= max_current_a[i];
2. total power: sum R_i I_i^2 <= max_power_w, by scaling every current alike (the field keeps its direction);
3. slew: |dI_i/dt| <= max_slew_a_s[i] from the last current sent, per tick.

States (``CoilDriverState``): DISABLED (zero until ``enable``), ACTIVE (following set points), IDLE (enabled,
but no fresh set point for ``input_timeout_s``: the currents slew to zero and come back with the next set
point), and three latched ones that send ZERO and need ``enable`` to leave: LINK_LOST (no measurement for
``link_timeout_s``, or the backend failed), TRIPPED (a coil's measured current left its set points by more than
``fault_tolerance_a`` for longer than ``fault_time_s``: a stuck, open or shorted coil) and ESTOP.

A healthy coil's current lies between the last ``FAULT_WINDOW`` set points it was given (it is on its way from
one to the next), so the fault check measures the distance to their range: the L/R lag of a coil following a
rotating field does not trip it, a coil that stopped following does, even one stuck at 0 A that a rotating set
point crosses twice a turn: it trips when ``FAULT_SHARE`` of the measurements over the last ``fault_time_s`` are
out of tolerance.
Times are the caller's monotone seconds.
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass

import numpy as np

from abf_ros.amplifier.protocol import SEQ_MOD, Measurement
from abf_ros.errors import ConfigError, MessageRejected, check_range


class CoilDriverState(enum.StrEnum):
    DISABLED = "DISABLED"
    IDLE = "IDLE"
    ACTIVE = "ACTIVE"
    LINK_LOST = "LINK_LOST"
    TRIPPED = "TRIPPED"
    ESTOP = "ESTOP"


LATCHED = (CoilDriverState.LINK_LOST, CoilDriverState.TRIPPED, CoilDriverState.ESTOP)
#: Set points a measurement is checked against: the one it answers and the two before. An amplifier answers a
#: SET with the current it measures as that SET arrives; two SETs that a stalled host sends back to back arrive
#: together, and the current is then still on its way from the set point before them. With only the last two,
#: seven processes on two cores tripped a healthy coil 1 s into a 10 Hz run (0.3 A steps at 200 ticks/s).
FAULT_WINDOW = 3
#: A coil trips when this share of its measurements over the last fault_time_s is out of tolerance. A stuck coil
#: is out for most of a rotating field's turn (in only near the zero crossings: 16% of it at 1 A and 0.25 A
#: tolerance); a healthy one is out only for a stale reading now and then. Requiring fault_time_s out without a
#: break would never trip a stuck coil (its crossings are breaks), and requiring fault_time_s back in to clear
#: (as before) tripped healthy coils on two loaded cores: one stale reading in a few kept the fault from clearing.
FAULT_SHARE = 0.5
#: ... and only once the measurements it judges span most of fault_time_s (not on the first few after a start).
FAULT_SPAN = 0.8


@dataclass(frozen=True)
class CoilLimits:
    """The hardware's limits, enforced by the driver whatever it is asked."""

    max_current_a: np.ndarray
    """Shape (N,): per-coil current rating, amperes."""
    max_slew_a_s: np.ndarray
    """Shape (N,): fastest current change, amperes per second."""
    resistance_ohm: np.ndarray
    """Shape (N,): winding resistance, ohms (for the power limit)."""
    max_power_w: float
    """Total dissipated power sum R I^2, watts."""

    def __post_init__(self) -> None:
        n = np.asarray(self.max_current_a).size
        for name in ("max_current_a", "max_slew_a_s", "resistance_ohm"):
            v = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (n,)).copy()
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ConfigError(name, v.tolist(), f"{n} finite positive values")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "max_power_w", check_range("max_power_w", self.max_power_w, 0.0, 1e7,
                                                            lo_open=True))

    def limit(self, target_a: np.ndarray, last_a: np.ndarray, dt_s: float) -> np.ndarray:
        """target within current, power and (from last_a over dt_s) slew limits."""
        a = np.clip(target_a, -self.max_current_a, self.max_current_a)
        power = float(np.sum(self.resistance_ohm * a * a))
        if power > self.max_power_w:
            a = a * np.sqrt(self.max_power_w / power)
        step = self.max_slew_a_s * max(dt_s, 0.0)
        return last_a + np.clip(a - last_a, -step, step)


@dataclass(frozen=True)
class CoilDriverConfig:
    input_timeout_s: float = 0.05
    """No set point for this long and the currents slew to zero (IDLE)."""
    link_timeout_s: float = 0.1
    """No measurement for this long and the driver latches LINK_LOST."""
    fault_tolerance_a: float = 0.25
    """How far a measured current may lie outside its last FAULT_WINDOW set points, amperes."""
    fault_time_s: float = 0.05
    """The window over which the share of out-of-tolerance measurements is judged, seconds."""
    start_enabled: bool = False
    """Hardware starts disabled: the first currents flow after a deliberate ``enable``."""

    def __post_init__(self) -> None:
        check_range("input_timeout_s", self.input_timeout_s, 1e-4, 100.0)
        check_range("link_timeout_s", self.link_timeout_s, 1e-4, 100.0)
        check_range("fault_tolerance_a", self.fault_tolerance_a, 0.0, 1e4, lo_open=True)
        check_range("fault_time_s", self.fault_time_s, 0.0, 100.0)


class CoilDriver:
    def __init__(self, coil_names: tuple[str, ...], limits: CoilLimits, config: CoilDriverConfig | None = None,
                 t_s: float = 0.0) -> None:
        self.coil_names = tuple(coil_names)
        self.n = len(self.coil_names)
        if limits.max_current_a.size != self.n:
            raise ConfigError("max_current_a", limits.max_current_a.tolist(), f"{self.n} values, one per coil")
        self.limits = limits
        self.config = config or CoilDriverConfig()
        self.state = CoilDriverState.ACTIVE if self.config.start_enabled else CoilDriverState.DISABLED
        self.reason = ""
        """Why the driver is in a latched state (for the log, /diagnostics and the service answers)."""
        self._target = np.zeros(self.n)
        self._target_s: float | None = None
        self._sent = np.zeros(self.n)
        self._sent_s = t_s
        self._history: dict[int, np.ndarray] = {}  # seq -> set points sent (the last few), for the fault check
        self._seq = 0
        self._last_measurement_s = t_s
        self._checks: deque[tuple[float, bool]] = deque()  # (time, out of tolerance) over the last fault_time_s
        self.measured: Measurement | None = None
        self.events: list[str] = []
        """State changes and refusals since the last drain, for the node's log."""

    # -- inputs --------------------------------------------------------------------------------------------
    def on_setpoints(self, names: tuple[str, ...], currents_a: np.ndarray, t_s: float) -> None:
        """Set points from /field/coils, arrived at t_s; MessageRejected when they do not fit these coils."""
        if tuple(names) != self.coil_names:
            raise MessageRejected(f"set points for coils {list(names)[:8]}, this driver drives "
                                  f"{list(self.coil_names)}", "wrong coils")
        a = np.asarray(currents_a, dtype=float)
        if a.shape != (self.n,) or not np.all(np.isfinite(a)):
            raise MessageRejected(f"set points {a.tolist()[:8]} are not {self.n} finite currents", "non-finite")
        self._target, self._target_s = a, t_s
        if self.state is CoilDriverState.IDLE:
            self._set(CoilDriverState.ACTIVE, "set points resumed")

    def on_measurement(self, m: Measurement, t_s: float) -> None:
        """A MEAS from the amplifier, read at t_s: feeds the link watchdog and the coil fault check."""
        self._last_measurement_s = t_s
        self.measured = m
        sent = self._history.get(m.seq)
        if sent is None or self.state in LATCHED:
            return
        recent = [sent, *(h for k in range(1, FAULT_WINDOW) if (h := self._history.get((m.seq - k) % SEQ_MOD))
                          is not None)]
        lo, hi = np.min(recent, axis=0), np.max(recent, axis=0)
        off = np.maximum(lo - m.currents_a, m.currents_a - hi)
        bad = np.flatnonzero(off > self.config.fault_tolerance_a)
        self._checks.append((t_s, bad.size > 0))
        while t_s - self._checks[0][0] > self.config.fault_time_s:
            self._checks.popleft()
        share = sum(b for _, b in self._checks) / len(self._checks)
        if bad.size and t_s - self._checks[0][0] >= FAULT_SPAN * self.config.fault_time_s and share >= FAULT_SHARE:
            k = int(bad[0])
            self._latch(CoilDriverState.TRIPPED,
                        f"coil {self.coil_names[k]} measured {m.currents_a[k]:.4g} A against set points "
                        f"{lo[k]:.4g}..{hi[k]:.4g} A, out of tolerance in {share:.0%} of the measurements of the "
                        f"last {self.config.fault_time_s:g} s (tolerance {self.config.fault_tolerance_a:g} A, trip "
                        f"at {FAULT_SHARE:.0%}): stuck, open or shorted")

    def link_opened(self, t_s: float) -> None:
        """The backend (re)connected at t_s: the link watchdog counts from here, not from before the handshake."""
        self._last_measurement_s = max(self._last_measurement_s, t_s)

    def link_failed(self, reason: str) -> None:
        self._latch(CoilDriverState.LINK_LOST, reason)

    # -- the tick --------------------------------------------------------------------------------------------
    def tick(self, t_s: float) -> tuple[int, np.ndarray | None]:
        """(seq, currents to send; None = ZERO) for the tick at t_s, after the watchdogs have had their say."""
        if self.state not in LATCHED and t_s - self._last_measurement_s > self.config.link_timeout_s:
            self._latch(CoilDriverState.LINK_LOST, f"no measurement from the amplifier for "
                        f"{t_s - self._last_measurement_s:.3g} s (link_timeout {self.config.link_timeout_s:g} s)")
        if self.state is CoilDriverState.ACTIVE and (
                self._target_s is None or t_s - self._target_s > self.config.input_timeout_s):
            self._set(CoilDriverState.IDLE, "no set point for "
                      f"{'ever' if self._target_s is None else f'{t_s - self._target_s:.3g} s'} "
                      f"(input_timeout {self.config.input_timeout_s:g} s): currents to zero")
        self._seq = (self._seq + 1) % SEQ_MOD
        if self.state in LATCHED:
            sent = None
            self._sent = np.zeros(self.n)
        else:
            goal = self._target if self.state is CoilDriverState.ACTIVE else np.zeros(self.n)
            self._sent = self.limits.limit(goal, self._sent, t_s - self._sent_s)
            sent = self._sent
        self._sent_s = t_s
        self._history[self._seq] = self._sent.copy()
        self._history.pop((self._seq - 8) % SEQ_MOD, None)
        return self._seq, sent

    @property
    def sent(self) -> np.ndarray:
        """The currents last sent, amperes (zero after a ZERO)."""
        return self._sent.copy()

    # -- services (std_srvs/Trigger: success, message) --------------------------------------------------------
    def enable(self, t_s: float) -> tuple[bool, str]:
        """Clear a latch and follow set points again (the link must be answering)."""
        if t_s - self._last_measurement_s > self.config.link_timeout_s:
            return False, f"refused: no measurement from the amplifier for {t_s - self._last_measurement_s:.3g} s"
        was = self.state
        self._checks.clear()
        self._set(CoilDriverState.ACTIVE, f"enabled (was {was.value}{': ' + self.reason if self.reason else ''})")
        self.reason = ""
        return True, f"enabled (was {was.value})"

    def disable(self) -> tuple[bool, str]:
        if self.state in LATCHED:
            return True, f"already at zero ({self.state.value}: {self.reason})"
        self._set(CoilDriverState.DISABLED, "disabled")
        return True, "disabled"

    def estop(self) -> tuple[bool, str]:
        self._latch(CoilDriverState.ESTOP, "emergency stop")
        return True, "emergency stop: ZERO sent, latched until enable"

    def drain_events(self) -> list[str]:
        out, self.events = self.events, []
        return out

    def _latch(self, state: CoilDriverState, reason: str) -> None:
        if self.state in LATCHED:
            return
        self.reason = reason
        self._set(state, reason)

    def _set(self, state: CoilDriverState, why: str) -> None:
        if state is not self.state:
            self.events.append(f"{self.state.value} -> {state.value}: {why}")
            self.state = state
