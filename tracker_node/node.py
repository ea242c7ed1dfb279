"""tracker_node (abf-track): camera frames -> /abf/pose, stamped with the frame's capture time.

Wiring only: ``tracker_node.tracking`` finds the ABF and maps it through the calibration. A frame where the ABF
is lost or ambiguous publishes nothing (refused, counted by reason on /diagnostics), so the field node's
tracking watchdog acts. The orientation is not observed by a blob: the pose carries the identity quaternion, and
/abf/tracking carries the localisation variance (the quality figure).
"""

from __future__ import annotations

import sys

import numpy as np
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.node import Node
from sensor_msgs.msg import Image

from abf_ros.acceptance import StampWindow
from abf_ros.errors import ConfigError
from abf_ros.ros import convert, convert_hil
from abf_ros.ros.guard import Guard, NodeClock
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from msgs_schema import contract
from tracker_node.config import TRACKER_PARAMS, tracker_config
from tracker_node.tracking import Calibration, track

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


class TrackerNode(Node):
    def __init__(self, parameter_overrides: list | None = None, **node_options) -> None:
        super().__init__("tracker_node", parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, TRACKER_PARAMS)
        if not self.values["calibration"]:
            raise ConfigError("calibration", "", "a calibration JSON file (abf-calibrate writes one)")
        self.calibration = Calibration.load(str(self.values["calibration"]))
        self.config = tracker_config(self.values)
        self._stamp_ns = 0
        self.tracked = 0
        self.guard = Guard(self, stamp_ns=lambda: self._stamp_ns)
        self.clock = NodeClock(self, self.guard, str(self.values["time_source"]))
        self._frames = StampWindow(contract.CAMERA.name, self.clock.max_lead_ns)
        self._pose_pub = self.create_publisher(PoseStamped, contract.POSE.name, profile(contract.POSE.qos))
        self._track_pub = self.create_publisher(PoseWithCovarianceStamped, contract.TRACKING.name,
                                                profile(contract.TRACKING.qos))
        self.guard.subscribe(Image, contract.CAMERA, self._on_frame)

    def _on_frame(self, cdr: bytes) -> None:
        stamp, pixels = convert_hil.image_from_cdr(cdr)
        self._frames.accept(stamp, self.clock.now_ns())
        t = track(pixels, self.calibration, self.config)
        self._stamp_ns = stamp
        self._pose_pub.publish(convert.pose_msg(t.position_m, IDENTITY, stamp))
        self._track_pub.publish(convert_hil.tracking_msg(t.position_m, t.variance_m2, stamp))
        self.tracked += 1


def main(argv: list[str] | None = None) -> int:
    return run_node(
        "abf-track", "tracker_node", "Track the ABF in camera frames (/camera/image, mono8 or mono16) by blob "
        "detection and publish its position in the capillary frame on /abf/pose, stamped with the "
        "frame's capture time, with the localisation variance on /abf/tracking; lost or ambiguous "
        "frames publish nothing.", TRACKER_PARAMS, lambda overrides: TrackerNode(overrides), argv)


if __name__ == "__main__":
    sys.exit(main())
