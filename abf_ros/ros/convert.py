"""Message <-> numpy conversion and validation, in one place.

Every inbound message passes through a ``*_from_msg`` function that either returns clean numbers or raises
``MessageRejected`` with the reason, so a node can log it and carry on instead of dying. Stamps travel as
integer nanoseconds so that lockstep matching (answer stamp == pose stamp) is exact.
"""

from __future__ import annotations

import math

import numpy as np
from abf_interfaces.msg import CoilState, EpisodeEvent
from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3Stamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import MagneticField

from abf_ros.errors import ConfigError, MessageRejected
from field_node.field import RotatingField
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


def checked_time_ns(msg: Time, name: str = "stamp") -> int:
    """A builtin_interfaces/Time as integer nanoseconds, or MessageRejected if it is no valid time."""
    sec, nanosec = int(msg.sec), int(msg.nanosec)
    if sec < 0 or not 0 <= nanosec < NS:
        raise MessageRejected(f"{name} {sec} s + {nanosec} ns is not a valid time (sec >= 0, nanosec < 1e9)",
                              "invalid stamp")
    return sec * NS + nanosec


def _finite(name: str, values: list[float]) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(a)):
        raise MessageRejected(f"{name} has a non-finite component: {a.tolist()}", "non-finite")
    return a


def _frame(name: str, frame_id: str, expected: str) -> None:
    if frame_id != expected:
        raise MessageRejected(f"{name} is in frame {frame_id!r}, expected {expected!r}", "wrong frame")


def pose_msg(position_m: np.ndarray, quaternion_xyzw: np.ndarray, t_ns: int, frame: str = WORLD_FRAME) -> PoseStamped:
    m = PoseStamped()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in position_m)
    q = m.pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in quaternion_xyzw)
    return m


def pose_from_msg(m: PoseStamped, frame: str = WORLD_FRAME) -> tuple[int, np.ndarray, np.ndarray]:
    """(stamp ns, position m (3,), quaternion xyzw (4,)); rejects non-finite values, wrong frames, bad quaternions."""
    _frame("pose", m.header.frame_id, frame)
    p, o = m.pose.position, m.pose.orientation
    x = _finite("pose.position", [p.x, p.y, p.z])
    if np.max(np.abs(x)) > MAX_POSITION_M:
        raise MessageRejected(f"pose.position {x.tolist()} m is farther than {MAX_POSITION_M:g} m from the origin",
                              "out of range")
    q = _finite("pose.orientation", [o.x, o.y, o.z, o.w])
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise MessageRejected(f"pose.orientation is not a unit quaternion (|q| = {np.linalg.norm(q):.6g})",
                              "not a unit quaternion")
    return checked_time_ns(m.header.stamp, "pose stamp"), x, q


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


def direction_from_msg(m: Vector3Stamped, frame: str = WORLD_FRAME) -> tuple[int, np.ndarray]:
    """(stamp ns, unit direction (3,)); a zero-length or non-finite direction has no axis and is rejected."""
    _frame("direction", m.header.frame_id, frame)
    v = _finite("direction", [m.vector.x, m.vector.y, m.vector.z])
    big = float(np.max(np.abs(v)))
    if big < 1e-9:
        raise MessageRejected(f"direction has zero length ({v.tolist()}): no swimming axis", "zero direction")
    v = v / big  # first to order one, so that 1e308 components do not overflow the norm
    return checked_time_ns(m.header.stamp, "direction stamp"), v / np.linalg.norm(v)


def rotating_field_msg(cmd: RotatingField | None, t_ns: int, frame: str = WORLD_FRAME,
                       axis_if_off: np.ndarray | None = None, answer: bool = True) -> RotatingFieldMsg:
    """A command message; ``cmd=None`` (or a zero magnitude) is the field held off: enabled false, magnitude 0.
    ``answer``: it answers the direction stamped ``t_ns`` (false for the driver's own updates: ramps, states)."""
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
    m.reference_time = time_msg(round(cmd.reference_time_s * NS))
    m.phase = float(math.remainder(cmd.phase_rad, 2 * math.pi))
    m.enabled = True
    return m


def rotating_field_from_msg(m: RotatingFieldMsg, frame: str = WORLD_FRAME) -> tuple[int, RotatingField | None]:
    """(stamp ns, the command, or None when the field is off); rejects what no coil should be asked to do."""
    _frame("command", m.header.frame_id, frame)
    t = checked_time_ns(m.header.stamp, "command stamp")
    _finite("command", [m.axis.x, m.axis.y, m.axis.z, m.frequency, m.magnitude, m.phase])
    if not m.enabled or m.magnitude == 0.0:
        return t, None
    try:
        cmd = RotatingField(axis=(m.axis.x, m.axis.y, m.axis.z), frequency_hz=m.frequency, magnitude_t=m.magnitude,
                            reference_time_s=checked_time_ns(m.reference_time, "command reference_time") / NS,
                            phase_rad=m.phase)
    except ConfigError as e:
        raise MessageRejected(f"command: {e}", "out of range") from None
    return t, cmd


def magnetic_field_msg(b_t: np.ndarray, t_ns: int, frame: str = WORLD_FRAME) -> MagneticField:
    m = MagneticField()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z = (float(v) for v in b_t)
    return m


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
