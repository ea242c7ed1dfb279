"""Message <-> numpy conversion and validation, in one place.

Every inbound message passes through a ``*_from_cdr`` function that either returns clean numbers or raises
``MessageRejected`` with the reason, so a node can log it and carry on instead of dying. Inbound messages are
read straight from their CDR bytes (raw subscriptions): rclpy's deserialisation costs about 18 us a message,
three times the rest of a refusal, and under a flood of bad messages that is what decides whether the loop's own
messages are taken before newer ones push them out of the reader's history. Stamps travel as integer
nanoseconds so that lockstep matching (answer stamp == pose stamp) is exact.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from abf_interfaces.msg import CoilState, EpisodeEvent
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3Stamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import MagneticField

from abf_ros.errors import ConfigError, MessageRejected
from abf_ros.field import RotatingField
from msgs_schema.contract import WORLD_FRAME

NS = 1_000_000_000
#: No capillary workspace is a metre across: a pose beyond this is a unit or frame mistake, not a position.
MAX_POSITION_M = 1.0


def time_msg(t_ns: int) -> Time:
    t_ns = int(t_ns)
    return Time(sec=t_ns // NS, nanosec=t_ns % NS)


def time_ns(msg: Time) -> int:
    return int(msg.sec) * NS + int(msg.nanosec)


def clock_msg(t_ns: int) -> Clock:
    return Clock(clock=time_msg(t_ns))


class _Cdr:
    """A CDR (XCDR1) buffer as rmw_fastrtps writes it, read field by field; anything cut short is refused."""

    def __init__(self, data: bytes, name: str) -> None:
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise MessageRejected(f"{name} is not a CDR message ({len(data)} bytes)", "malformed")
        self.data, self.name, self.pos = data, name, 4
        self.order = "<" if data[1] == 1 else ">"

    def _take(self, size: int, align: int) -> int:
        self.pos += -(self.pos - 4) % align  # alignment counts from the end of the 4-byte encapsulation header
        start, self.pos = self.pos, self.pos + size
        if self.pos > len(self.data):
            raise MessageRejected(f"{self.name} ends after {len(self.data)} bytes, inside a field", "malformed")
        return start

    def unpack(self, fmt: str, size: int, align: int) -> tuple:
        return struct.unpack_from(self.order + fmt, self.data, self._take(size, align))

    def doubles(self, n: int) -> tuple[float, ...]:
        return self.unpack(f"{n}d", 8 * n, 8)

    def time_ns(self, what: str) -> int:
        sec, nanosec = self.unpack("iI", 8, 4)
        if sec < 0 or nanosec >= NS:
            raise MessageRejected(f"{what} {sec} s + {nanosec} ns is not a valid time (sec >= 0, nanosec < 1e9)",
                                  "invalid stamp")
        return sec * NS + nanosec

    def header(self, frame: str) -> int:
        """The header's stamp, once its frame_id is ``frame``."""
        t = self.time_ns(f"{self.name} stamp")
        (n,) = self.unpack("I", 4, 4)
        start = self._take(n, 1)
        got = self.data[start:start + n - 1] if n else b""
        if got != frame.encode():
            raise MessageRejected(f"{self.name} is in frame {got.decode(errors='replace')!r}, expected {frame!r}",
                                  "wrong frame")
        return t


def clock_from_cdr(data: bytes) -> int:
    """The simulation time a rosgraph_msgs/Clock carries, ns."""
    return _Cdr(data, "clock").time_ns("clock")


def _finite(name: str, values) -> None:
    if not all(map(math.isfinite, values)):  # math on a tuple: a refusal under a flood should cost microseconds
        raise MessageRejected(f"{name} has a non-finite component: {list(values)}", "non-finite")


def pose_msg(position_m: np.ndarray, quaternion_xyzw: np.ndarray, t_ns: int, frame: str = WORLD_FRAME) -> PoseStamped:
    m = PoseStamped()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in position_m)
    q = m.pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in quaternion_xyzw)
    return m


def pose_from_cdr(data: bytes, frame: str = WORLD_FRAME) -> tuple[int, np.ndarray, np.ndarray]:
    """(stamp ns, position m (3,), quaternion xyzw (4,)) of a geometry_msgs/PoseStamped; rejects non-finite or
    far-off positions, wrong frames, bad quaternions."""
    r = _Cdr(data, "pose")
    t = r.header(frame)
    v = r.doubles(7)
    _finite("pose.position", v[:3])
    _finite("pose.orientation", v[3:])
    if max(map(abs, v[:3])) > MAX_POSITION_M:
        raise MessageRejected(f"pose.position {list(v[:3])} m is farther than {MAX_POSITION_M:g} m from the origin",
                              "out of range")
    norm = math.hypot(*v[3:])
    if abs(norm - 1.0) > 1e-3:
        raise MessageRejected(f"pose.orientation is not a unit quaternion (|q| = {norm:.6g})", "not a unit quaternion")
    return t, np.array(v[:3]), np.array(v[3:])


def target_msg(position_m: np.ndarray, t_ns: int, frame: str = WORLD_FRAME) -> PointStamped:
    m = PointStamped()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.point.x, m.point.y, m.point.z = (float(v) for v in position_m)
    return m


def direction_msg(p: np.ndarray, t_ns: int, frame: str = WORLD_FRAME) -> Vector3Stamped:
    m = Vector3Stamped()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.vector.x, m.vector.y, m.vector.z = (float(v) for v in p)
    return m


def direction_from_cdr(data: bytes, frame: str = WORLD_FRAME) -> tuple[int, np.ndarray]:
    """(stamp ns, unit direction (3,)) of a geometry_msgs/Vector3Stamped; a zero-length or non-finite direction
    has no axis and is rejected."""
    r = _Cdr(data, "direction")
    t = r.header(frame)
    v = r.doubles(3)
    _finite("direction", v)
    big = max(map(abs, v))
    if big < 1e-9:
        raise MessageRejected(f"direction has zero length ({list(v)}): no swimming axis", "zero direction")
    p = np.array(v) / big  # first to order one, so that 1e308 components do not overflow the norm
    return t, p / np.linalg.norm(p)


def rotating_field_msg(cmd: RotatingField | None, t_ns: int, frame: str = WORLD_FRAME,
                       axis_if_off: np.ndarray | None = None, answer: bool = True,
                       clock_origin_ns: int = 0) -> RotatingFieldMsg:
    """A command message; ``cmd=None`` (or a zero magnitude) is the field held off: enabled false, magnitude 0.
    ``answer``: it answers the direction stamped ``t_ns`` (false for the driver's own updates: ramps, states).
    ``cmd``'s reference time counts from ``clock_origin_ns``, as the field node computes."""
    m = RotatingFieldMsg()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.answer = bool(answer)
    if cmd is not None and cmd.magnitude_t == 0.0:
        axis_if_off, cmd = np.asarray(cmd.axis), None
    if cmd is None:
        ax = np.array([1.0, 0.0, 0.0]) if axis_if_off is None else np.asarray(axis_if_off, dtype=float)
        m.axis.x, m.axis.y, m.axis.z = (float(v) for v in ax)
        m.frequency, m.magnitude, m.phase, m.enabled = 0.0, 0.0, 0.0, False
        m.reference_time = time_msg(t_ns)
        return m
    m.axis.x, m.axis.y, m.axis.z = cmd.axis
    m.frequency = float(cmd.frequency_hz)
    m.magnitude = float(cmd.magnitude_t)
    m.reference_time = time_msg(clock_origin_ns + round(cmd.reference_time_s * NS))
    m.phase = float(math.remainder(cmd.phase_rad, 2 * math.pi))
    m.enabled = True
    return m


def rotating_field_from_cdr(data: bytes, frame: str = WORLD_FRAME, clock_origin_ns: int = 0
                            ) -> tuple[int, RotatingField | None, bool]:
    """(stamp ns, the command or None when the field is off, whether it answers a direction) of an
    abf_interfaces/RotatingField; rejects what no coil should be asked to do. The command's reference time is
    taken from ``clock_origin_ns`` (the simulator's world counts time from its clock origin), in integer ns."""
    r = _Cdr(data, "command")
    t = r.header(frame)
    axis_freq_mag = r.doubles(5)
    _finite("command", axis_freq_mag)
    reference_ns = r.time_ns("command reference_time")
    (phase,) = r.unpack("d", 8, 8)
    enabled, answer = r.unpack("??", 2, 1)
    _finite("command phase", (phase,))
    magnitude = axis_freq_mag[4]
    if not enabled or magnitude == 0.0:
        return t, None, answer
    try:
        cmd = RotatingField(axis=axis_freq_mag[:3], frequency_hz=axis_freq_mag[3], magnitude_t=magnitude,
                            reference_time_s=(reference_ns - clock_origin_ns) / NS, phase_rad=phase)
    except ConfigError as e:
        raise MessageRejected(f"command: {e}", "out of range") from None
    return t, cmd, answer


def magnetic_field_msg(b_t: np.ndarray, t_ns: int, frame: str = WORLD_FRAME) -> MagneticField:
    m = MagneticField()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z = (float(v) for v in b_t)
    return m


def magnetic_field_from_cdr(data: bytes, frame: str = WORLD_FRAME) -> tuple[int, np.ndarray]:
    """(stamp ns, B (3,) T) of a sensor_msgs/MagneticField (its covariance is not read)."""
    r = _Cdr(data, "field sample")
    t = r.header(frame)
    v = r.doubles(3)
    _finite("field sample", v)
    return t, np.array(v)


def coil_state_msg(coil_names: tuple[str, ...], currents_a: np.ndarray, limits_a: np.ndarray,
                   b_commanded: np.ndarray, b_actual: np.ndarray, scale: float, state: str, t_ns: int,
                   frame: str = WORLD_FRAME) -> CoilState:
    m = CoilState()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.coil_names = list(coil_names)
    m.currents = [float(v) for v in currents_a]
    m.current_limits = [float(v) for v in limits_a]
    m.field_commanded.x, m.field_commanded.y, m.field_commanded.z = (float(v) for v in b_commanded)
    m.field_actual.x, m.field_actual.y, m.field_actual.z = (float(v) for v in b_actual)
    m.scale, m.state = float(scale), str(state)
    return m


def episode_msg(episode: int, outcome: str, t_ns: int, elapsed_s: float, distance_m: float, steps: int,
                frame: str = WORLD_FRAME, reason: str = "") -> EpisodeEvent:
    m = EpisodeEvent()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.episode, m.outcome, m.elapsed, m.distance_to_target, m.steps, m.reason = (
        int(episode), outcome, float(elapsed_s), float(distance_m), int(steps), reason)
    return m
