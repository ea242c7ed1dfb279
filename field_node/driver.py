"""The field node's whole behaviour without ROS: direction in, rotating-field command and coil currents out.

``FieldDriver`` is assembled from three named parts: ``FieldSynthesizer`` (directions -> phase-continuous
commands), ``CoilModel`` + ``CurrentAllocator`` (field -> currents within limits) and ``Safety`` (input checks,
watchdog, enable / e-stop). The ROS node only moves messages: ``on_direction`` for each direction,
``on_pose`` for each pose, ``sample`` whenever it publishes B(t) and the currents, ``watchdog_tick`` on a steady
timer (it says when the world must hear the field ramp down), ``command_at`` for what to tell it, and the four
services.

Every command it hands out is within the limits: the magnitude is at most ``max_field_t`` and at most what the
coils can sustain as a rotating field about that axis at that frequency (peak current and slew,
``CoilModel.max_rotating_magnitude``), times the safety envelope. So a simulator that reads the command sees
the field the hardware would really make, and a frequency beyond the amplifiers' reach weakens the field (and,
through step-out, the swimmer; ``sim_node.worlds.stepout``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from abf_ros.coils import BUILTIN_MODELS, CoilModel, CurrentAllocator, coil_model
from abf_ros.errors import ConfigError, MessageRejected
from abf_ros.field import PAPER_FREQUENCY_HZ, PAPER_MAGNITUDE_T, RotatingField
from abf_ros.params import setting
from field_node.safety import FieldState, Safety, SafetyEvent, SilenceWatchdog, checked_direction, checked_time
from field_node.synthesis import FieldSynthesizer


@dataclass(frozen=True)
class FieldDriverConfig:
    """The field node's settings. Metadata per field: ``description``, ``unit`` and, for numbers, ``range``
    (inclusive), so the node can declare typed, ranged ROS parameters straight from ``dataclasses.fields``."""

    magnitude_t: float = setting(PAPER_MAGNITUDE_T, "Rotating field magnitude B, tesla (paper: 3 mT)", "T",
                                 (0.0, 0.1))
    """Lowered automatically, and reported, where the coils cannot sustain it at this frequency and axis."""
    frequency_hz: float = setting(PAPER_FREQUENCY_HZ, "Rotation frequency f, Hz (paper: 1 kHz)", "Hz", (0.0, 1e5))
    """omega = 2 pi f. Above step-out the ABF slows down (sim_node.worlds.stepout), and high f costs field."""
    max_field_t: float = setting(0.02, "Hard cap on |B| whatever is asked, tesla", "T", (0.0, 1.0))
    """A workspace safety limit independent of the coils; must be >= magnitude_t."""
    max_axis_rate_rad_s: float = setting(0.0, "Fastest turn of the rotation axis, rad/s (0: no limit)", "rad/s",
                                         (0.0, 1e9))
    """0 follows each direction at once, the paper's reduced model (the swimmer reorients instantly)."""
    watchdog_timeout_s: float = setting(0.1, "Silence (no direction, or no pose once poses arrive) before the "
                                             "field ramps down, seconds", "s", (1e-6, 1e3))
    """0.1 s suits a lab tracker at tens of Hz; the simulated loop's step is 1e-4 s, so 1000 missed steps there."""
    ramp_time_s: float = setting(0.05, "Time for the field to fall from full to zero after the watchdog trips "
                                       "or on disable, seconds (0: at once)", "s", (0.0, 1e3))
    """Ramping rather than cutting limits the inductive voltage spike and the kick to the swimmer."""
    coil_model: str = setting("helmholtz", "Coil model: helmholtz, octomag-illustrative, or a .json/.yaml "
                                           "calibration file path")
    """Built-ins: three Helmholtz pairs (abf_ros.coils.helmholtz_pairs) and an illustrative 8-coil example."""
    start_enabled: bool = setting(True, "Whether the field may come on without an enable call")
    """True suits the simulated loop; on hardware start disabled and enable deliberately."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("float", float):
                lo, hi = f.metadata["range"]
                if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not lo <= value <= hi:
                    raise ConfigError(f.name, value, f"a finite number in [{lo:g}, {hi:g}] {f.metadata['unit']}")
                object.__setattr__(self, f.name, float(value))
            elif f.type in ("bool", bool) and not isinstance(value, bool):
                raise ConfigError(f.name, value, "true or false")
            elif f.type in ("str", str) and (not isinstance(value, str) or not value):
                raise ConfigError(f.name, value, f"one of {list(BUILTIN_MODELS)} or a calibration file path")
        if self.magnitude_t > self.max_field_t:
            raise ConfigError("magnitude_t", self.magnitude_t, f"at most max_field_t = {self.max_field_t:g} T")


@dataclass(frozen=True)
class FieldSample:
    """One sample of what the coils are doing at time t."""

    t_s: float
    """Time of the sample, seconds."""
    b_commanded: np.ndarray
    """Shape (3,): the field asked of the coils (command times the safety envelope), tesla."""
    currents: np.ndarray
    """Shape (N,): coil current set points, amperes (within current and slew limits)."""
    b_actual: np.ndarray
    """Shape (3,): the field those currents produce at the workspace centre, A I, tesla."""
    scale: float
    """Share of b_commanded the coils delivered along its direction (1 unless a limit bound)."""
    state: FieldState
    """The safety state at t."""


class FieldDriver:
    """Synthesis + coil model + safety: the one object the field node calls."""

    def __init__(self, config: FieldDriverConfig | None = None, coils: CoilModel | None = None) -> None:
        """``coils`` overrides ``config.coil_model`` (for a model built in code)."""
        self.config = config or FieldDriverConfig()
        c = self.config
        self.coils = coils if coils is not None else coil_model(c.coil_model)
        self.synthesizer = FieldSynthesizer(c.magnitude_t, c.frequency_hz, c.max_axis_rate_rad_s)
        self.allocator = CurrentAllocator(self.coils)
        self.safety = Safety(c.watchdog_timeout_s, c.ramp_time_s, enabled=c.start_enabled)
        self.silence = SilenceWatchdog()
        """The wall-clock watchdog: holds whatever the stamps' clock does (a stopped simulation, a dead node)."""
        self._coil_lag_s = 0.0  # wall time the coils lived through while the stamps' clock stood still (tripped)
        self._last_wall_s: float | None = None
        self._command: RotatingField | None = None  # the synthesised command at its feasible magnitude
        self._clamping = {"axis": False, "magnitude": False}  # so a lasting clamp is reported once, not per step
        self.told_state = self.safety.state
        """The safety state the world last heard of (the latest sample or watchdog tick)."""

    @property
    def state(self) -> FieldState:
        return self.safety.state

    @property
    def command(self) -> RotatingField | None:
        """The current command at full envelope (None before the first accepted direction)."""
        return self._command

    def on_direction(self, p: object, t_s: object, wall_s: float | None = None) -> RotatingField | None:
        """The command answering direction p stamped t_s, or None (and an event) if the input was rejected.

        The answer always exists for an accepted direction, even when the field is off (magnitude 0), so a
        lockstep simulator always gets its reply. ``wall_s``: steady time of arrival, feeding ``silence``.
        """
        try:
            t = checked_time(t_s)
            last = self.safety.last_direction_s
            if last is not None and t < last:
                raise MessageRejected(f"direction stamped {t!r} s is older than the last one ({last!r} s)")
            unit = checked_direction(p)
        except MessageRejected as e:
            self.safety.record("rejected", str(e))
            return None
        self.safety.on_direction(t)
        if wall_s is not None:
            self.silence.feed(wall_s)
        cmd = self.synthesizer.update(unit, t)
        turned_short = self.config.max_axis_rate_rad_s > 0.0 and float(np.dot(cmd.axis, unit)) < 1.0 - 1e-12
        self._report("axis", turned_short, f"axis turn limited to {self.config.max_axis_rate_rad_s:g} rad/s")
        feasible = min(cmd.magnitude_t, self.config.max_field_t,
                       self.coils.max_rotating_magnitude(np.asarray(cmd.axis), cmd.frequency_hz))
        self._report("magnitude", feasible < cmd.magnitude_t,
                     f"B lowered to {feasible:.4g} T, the most the coils sustain at {cmd.frequency_hz:g} Hz "
                     "about this axis")
        self._command = cmd if feasible == cmd.magnitude_t else dataclasses.replace(cmd, magnitude_t=feasible)
        g = self.safety.envelope(t)
        return self._command if g == 1.0 else dataclasses.replace(self._command, magnitude_t=feasible * g)

    def _report(self, what: str, clamped: bool, detail: str) -> None:
        if clamped and not self._clamping[what]:
            self.safety.record("clamped", detail)
        elif not clamped and self._clamping[what]:
            self.safety.record("clamped", f"{what} no longer clamped")
        self._clamping[what] = clamped

    def on_pose(self, t_s: object) -> None:
        """A pose arrived (stamp t_s): feeds the tracking watchdog."""
        try:
            t = checked_time(t_s)
        except MessageRejected as e:
            self.safety.record("rejected", f"pose: {e}")
            return
        self.safety.on_pose(t)

    def envelope(self, t_s: float, wall_s: float | None = None) -> tuple[float, FieldState]:
        """Share of the command allowed at stamp time t_s and steady time wall_s, and the state it puts the field
        in (a tripped wall-clock watchdog shows as RAMPING_DOWN, then IDLE, whatever the stamps' clock says)."""
        state = self.safety.update(t_s)
        g = self.safety.envelope(t_s)
        if wall_s is not None and state is FieldState.ACTIVE and self.silence.tripped(wall_s):
            g = self.silence.envelope(wall_s)
            state = FieldState.RAMPING_DOWN if g > 0.0 else FieldState.IDLE
        return g, state

    def command_at(self, t_s: float, wall_s: float | None = None) -> RotatingField | None:
        """The command as the coils should follow it now: the synthesised one times the safety envelopes (None
        before the first direction)."""
        if self._command is None:
            return None
        g, _ = self.envelope(t_s, wall_s)
        if g == 1.0:
            return self._command
        return dataclasses.replace(self._command, magnitude_t=self._command.magnitude_t * g)

    def sample(self, t_s: float, wall_s: float | None = None) -> FieldSample:
        """B(t), the coil currents that make it and the field they actually produce, at t_s (monotone)."""
        t = checked_time(t_s)
        g, state = self.envelope(t, wall_s)
        if wall_s is not None:
            if self._last_wall_s is not None and self.silence.tripped(wall_s):
                self._coil_lag_s += max(0.0, wall_s - self._last_wall_s)  # currents slew in real time
            self._last_wall_s = wall_s
        t_coils = t + self._coil_lag_s
        if state is FieldState.ESTOP:
            self.allocator.reset(t_coils)
        b = g * self._command.sample(t) if self._command is not None and g > 0.0 else np.zeros(3)
        a = self.allocator.allocate(b, t_coils)
        self.told_state = state
        return FieldSample(t_s=t, b_commanded=b, currents=a.currents_a, b_actual=a.b_actual_t, scale=a.scale,
                           state=state)

    def watchdog_tick(self, t_s: float, wall_s: float) -> bool:
        """Whether the world must hear the field now, between directions: on every tick of a ramp down (so a
        free-running simulator or real coils follow it, even where the stamps' clock stopped), and once when the
        field goes to another state that is not ACTIVE (idle, disabled, e-stop)."""
        _, state = self.envelope(t_s, wall_s)
        due = state is FieldState.RAMPING_DOWN or (state is not FieldState.ACTIVE and state is not self.told_state)
        self.told_state = state
        return due

    # -- services (std_srvs/Trigger-like: (success, message)) ----------------------------------------------
    def enable(self) -> tuple[bool, str]:
        return self.safety.enable()

    def disable(self) -> tuple[bool, str]:
        return self.safety.disable()

    def estop(self) -> tuple[bool, str]:
        """Zero field at once and latch; the currents drop to zero now, not at the next sample."""
        ok, msg = self.safety.estop()
        self.allocator.reset(self.allocator.time_s)
        return ok, msg

    def reset(self) -> tuple[bool, str]:
        return self.safety.reset()

    def drain_events(self) -> list[SafetyEvent]:
        """Rejected and clamped inputs and state changes since the last call, for the node's log."""
        return self.safety.drain_events()
