"""Message conversion for the hardware-in-the-loop topics: coil set points in, measured currents, camera frames.

Same rules as ``abf_ros.ros.convert``: inbound messages are read from their CDR bytes and either give clean
numbers or raise ``MessageRejected`` with the reason.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import Image, JointState

from abf_ros.errors import MessageRejected
from abf_ros.ros.convert import _Cdr, time_msg
from msgs_schema.contract import WORLD_FRAME

#: No amplifier has more channels than this; a longer array is a broken or hostile message.
MAX_COILS = 64
#: Largest camera frame accepted, pixels (a 4k sensor).
MAX_PIXELS = 4096 * 4096
CAMERA_FRAME = "camera"


def _count(r: _Cdr, what: str, limit: int) -> int:
    (n,) = r.unpack("I", 4, 4)
    if n > limit:
        raise MessageRejected(f"{r.name}.{what} has {n} entries, at most {limit} allowed", "too long")
    return n


def _string(r: _Cdr) -> str:
    (n,) = r.unpack("I", 4, 4)
    start = r._take(n, 1)
    return r.data[start:start + n - 1].decode(errors="replace") if n else ""


def coil_setpoints_from_cdr(data: bytes, frame: str = WORLD_FRAME) -> tuple[int, tuple[str, ...], np.ndarray, str]:
    """(stamp ns, coil names, current set points A, field driver state) of an abf_interfaces/CoilState."""
    r = _Cdr(data, "coils")
    t = r.header(frame)
    names = tuple(_string(r) for _ in range(_count(r, "coil_names", MAX_COILS)))
    n = _count(r, "currents", MAX_COILS)
    currents = r.doubles(n) if n else ()
    if len(currents) != len(names):
        raise MessageRejected(f"coils carries {len(currents)} currents for {len(names)} coil names", "shape")
    if not all(np.isfinite(currents)):
        raise MessageRejected(f"coils.currents has a non-finite value: {list(currents)[:8]}", "non-finite")
    n_lim = _count(r, "current_limits", MAX_COILS)
    if n_lim:
        r.doubles(n_lim)
    r.doubles(7)  # field_commanded, field_actual, scale
    return t, names, np.array(currents, dtype=float), _string(r)


def measured_currents_msg(names: tuple[str, ...], measured_a: np.ndarray, sent_a: np.ndarray,
                          t_ns: int) -> JointState:
    """/coils/measured: effort = measured currents, position = the set points the driver sent (A)."""
    m = JointState()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = WORLD_FRAME
    m.name = list(names)
    m.effort = [float(v) for v in measured_a]
    m.position = [float(v) for v in sent_a]
    return m


def image_msg(pixels: np.ndarray, t_ns: int, frame: str = CAMERA_FRAME) -> Image:
    """A mono8 (uint8) or mono16 (uint16) frame, stamped with its capture time."""
    m = Image()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = frame
    m.height, m.width = (int(v) for v in pixels.shape)
    m.encoding = "mono8" if pixels.dtype == np.uint8 else "mono16"
    m.is_bigendian = 0
    m.step = int(pixels.shape[1] * pixels.dtype.itemsize)
    m.data = pixels.tobytes()
    return m


def image_from_cdr(data: bytes, frame: str = CAMERA_FRAME) -> tuple[int, np.ndarray]:
    """(capture stamp ns, pixels as float32 (H, W), 0..1) of a mono8 or mono16 sensor_msgs/Image."""
    r = _Cdr(data, "image")
    t = r.header(frame)
    height, width = r.unpack("II", 8, 4)
    encoding = _string(r)
    (big,) = r.unpack("B", 1, 1)
    (step,) = r.unpack("I", 4, 4)
    if encoding not in ("mono8", "mono16"):
        raise MessageRejected(f"image encoding {encoding[:20]!r}, expected mono8 or mono16", "encoding")
    if not 0 < height * width <= MAX_PIXELS:
        raise MessageRejected(f"image is {width} x {height} pixels, at most {MAX_PIXELS} allowed", "size")
    size = 1 if encoding == "mono8" else 2
    if step != width * size:
        raise MessageRejected(f"image step {step} for {width} pixels of {size} bytes (padded rows unsupported)",
                              "step")
    (n,) = r.unpack("I", 4, 4)
    if n != step * height:
        raise MessageRejected(f"image data has {n} bytes, expected {step * height}", "size")
    start = r._take(n, 1)
    dtype = np.dtype(np.uint8) if size == 1 else np.dtype(">u2" if big else "<u2")
    pixels = np.frombuffer(r.data, dtype=dtype, count=height * width, offset=start).reshape(height, width)
    return t, pixels.astype(np.float32) / float(np.iinfo(dtype).max)


def tracking_msg(position_m: np.ndarray, variance_m2: float, t_ns: int) -> PoseWithCovarianceStamped:
    """/abf/tracking: the tracked position with its localisation variance on x and y (the quality figure)."""
    m = PoseWithCovarianceStamped()
    m.header.stamp = time_msg(t_ns)
    m.header.frame_id = WORLD_FRAME
    p = m.pose.pose.position
    p.x, p.y, p.z = (float(v) for v in position_m)
    m.pose.pose.orientation.w = 1.0
    cov = np.zeros(36)
    cov[0] = cov[7] = float(variance_m2)
    cov[14] = -1.0  # z is not observed by a single camera (REP-145: -1 marks an unknown variance)
    m.pose.covariance = cov.tolist()
    return m
