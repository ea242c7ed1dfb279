"""The live view's ROS end: hears the loop's topics for a viewer, and draws the scene for RViz and Foxglove.

Every pose, target, direction, field sample and episode event is handed to a ``LiveSink`` as plain arrays (the
sink buffers them); at most ``rate_hz`` times a second of wall-clock time the sink is flushed and the ABF marker
re-published with the ABF's frame on /tf, so a viewer costs the loop a callback per message, not a drawing per
control step. The vessel wall is published once, latched, as a TRIANGLE_LIST marker (a late RViz still gets it).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from abf_interfaces.msg import EpisodeEvent
from geometry_msgs.msg import Point, PointStamped, PoseStamped, TransformStamped, Vector3Stamped
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import MagneticField
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import Marker, MarkerArray

from abf_ros.errors import ConfigError, MessageRejected
from abf_ros.ros import convert
from abf_ros.ros.qos import profile, recorder_profile
from msgs_schema import contract

LIVE_NODE = "live_view"
#: Largest vessel marker: above this many triangles the mesh is decimated (fast-simplification), since RViz
#: and a DDS sample of tens of MB both choke on a million-triangle list (3 points of 24 bytes per triangle).
MARKER_MAX_TRIANGLES = 200_000
#: The vessel drawn as the replay draws it: translucent red.
VESSEL_RGBA = (0.80, 0.35, 0.35, 0.3)
ABF_RGBA = (0.98, 0.78, 0.16, 1.0)


class LiveSink(Protocol):
    """What the live view is fed: stamps in ns, positions in m, quaternions xyzw, B in tesla."""

    def pose(self, t_ns: int, position: np.ndarray, quaternion: np.ndarray) -> None: ...
    def target(self, t_ns: int, position: np.ndarray) -> None: ...
    def direction(self, t_ns: int, p: np.ndarray) -> None: ...
    def field(self, t_ns: int, b: np.ndarray) -> None: ...
    def episode(self, t_ns: int, event: dict) -> None: ...
    def flush(self) -> None: ...


def vessel_marker(vertices: np.ndarray, triangles: np.ndarray, frame: str = contract.WORLD_FRAME) -> MarkerArray:
    """The vessel surface (vertices (V, 3) m, triangles (T, 3) indices) as one TRIANGLE_LIST marker."""
    if len(triangles) > MARKER_MAX_TRIANGLES:
        import fast_simplification

        vertices, triangles = fast_simplification.simplify(
            np.asarray(vertices, np.float32), np.asarray(triangles, np.int64),
            target_reduction=1.0 - MARKER_MAX_TRIANGLES / len(triangles))
    m = Marker()
    m.header.frame_id = frame
    m.ns, m.id, m.type, m.action = "vessel", 0, Marker.TRIANGLE_LIST, Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 1.0
    m.color.r, m.color.g, m.color.b, m.color.a = VESSEL_RGBA
    m.points = [Point(x=x, y=y, z=z) for x, y, z in np.asarray(vertices, np.float64)[triangles.ravel()].tolist()]
    return MarkerArray(markers=[m])


def abf_marker(t_ns: int, position: np.ndarray, quaternion: np.ndarray, size_m: np.ndarray,
               frame: str = contract.WORLD_FRAME) -> Marker:
    """The ABF as an ellipsoid of diameters ``size_m`` (3,) along its body axes, at a pose."""
    m = Marker()
    m.header.stamp = convert.time_msg(t_ns)
    m.header.frame_id = frame
    m.ns, m.id, m.type, m.action = "abf", 0, Marker.SPHERE, Marker.ADD
    m.pose = convert.pose_msg(position, quaternion, t_ns, frame).pose
    m.scale.x, m.scale.y, m.scale.z = (float(v) for v in size_m)
    m.color.r, m.color.g, m.color.b, m.color.a = ABF_RGBA
    return m


def abf_transform(t_ns: int, position: np.ndarray, quaternion: np.ndarray, frame: str = contract.WORLD_FRAME,
                  child: str = contract.BODY_FRAME) -> TFMessage:
    """The ABF's frame at a pose (m, quaternion xyzw) as /tf carries it: one transform ``frame`` -> ``child``."""
    t = TransformStamped()
    t.header.stamp = convert.time_msg(t_ns)
    t.header.frame_id, t.child_frame_id = frame, child
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = (float(v) for v in position)
    r = t.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in quaternion)
    return TFMessage(transforms=[t])


class LiveNode(Node):
    """Feeds ``sink`` from the loop's topics; publishes the vessel marker (latched), the ABF marker and its frame."""

    def __init__(self, sink: LiveSink, vessel: MarkerArray | None, abf_size_m: np.ndarray, rate_hz: float,
                 **kwargs) -> None:
        if not rate_hz > 0:
            raise ConfigError("rate_hz", rate_hz, "a rate > 0 Hz")
        super().__init__(LIVE_NODE, **kwargs)
        self.sink, self.abf_size_m = sink, np.asarray(abf_size_m, float)
        self.latest: tuple[int, np.ndarray, np.ndarray] | None = None
        self.drawn_ns: int | None = None
        self.vessel_pub = self.create_publisher(MarkerArray, contract.VESSEL_MARKER.name,
                                                profile(contract.VESSEL_MARKER.qos))
        self.abf_pub = self.create_publisher(Marker, contract.ABF_MARKER.name, profile(contract.ABF_MARKER.qos))
        self.tf_pub = self.create_publisher(TFMessage, contract.TF.name, profile(contract.TF.qos))
        if vessel is not None:
            self.vessel_pub.publish(vessel)
        for topic, kind, callback in ((contract.POSE, PoseStamped, self._pose),
                                      (contract.DIRECTION, Vector3Stamped, self._direction),
                                      (contract.TARGET, PointStamped, self._target),
                                      (contract.FIELD_SAMPLE, MagneticField, self._field),
                                      (contract.EPISODE, EpisodeEvent, self._episode)):
            # the recorder's deep queue: a launcher thread that falls behind loses no pose
            self.create_subscription(kind, topic.name, callback, recorder_profile(topic.qos), raw=True)
        self.create_timer(1.0 / rate_hz, self.tick)

    def _pose(self, data: bytes) -> None:
        try:
            self.latest = convert.pose_from_cdr(data)
        except MessageRejected:
            return  # the loop's own nodes count and report malformed poses; a viewer just skips them
        self.sink.pose(*self.latest)

    def _direction(self, data: bytes) -> None:
        try:
            self.sink.direction(*convert.direction_from_cdr(data))
        except MessageRejected:
            return

    def _target(self, data: bytes) -> None:
        m = deserialize_message(data, PointStamped)
        self.sink.target(convert.time_ns(m.header.stamp), np.array([m.point.x, m.point.y, m.point.z]))

    def _field(self, data: bytes) -> None:
        try:
            self.sink.field(*convert.magnetic_field_from_cdr(data))
        except MessageRejected:
            return

    def _episode(self, data: bytes) -> None:
        m = deserialize_message(data, EpisodeEvent)
        event = {"episode": int(m.episode), "outcome": m.outcome, "elapsed": m.elapsed,
                 "distance_to_target": m.distance_to_target, "steps": int(m.steps),
                 "reason": m.reason}  # the keys as the recording reader has them; the sink adds the time "t"
        self.sink.episode(convert.time_ns(m.header.stamp), event)

    def tick(self) -> None:
        """Flush the sink and draw the ABF where it is now, marker and frame (once per new pose)."""
        self.sink.flush()
        if self.latest is not None and self.latest[0] != self.drawn_ns:
            self.drawn_ns = self.latest[0]
            self.abf_pub.publish(abf_marker(*self.latest, self.abf_size_m))
            self.tf_pub.publish(abf_transform(*self.latest))
