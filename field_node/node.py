"""field_node: turns each swimming direction into a rotating-field command, as a coil driver takes it.

Wiring only: the field maths is ``field_node.field``. The command's phase reference is t = 0 with phase 0, so the
rotation's phase runs on continuously whatever the axis does. B(t_k) is published for inspection.
"""

from __future__ import annotations

import sys

from abf_interfaces.msg import RotatingField as RotatingFieldMsg
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import MagneticField

from abf_ros.errors import MessageRejected
from abf_ros.ros import convert
from abf_ros.ros.params import declare
from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import run_node
from field_node.config import FIELD_PARAMS
from field_node.field import RotatingField
from msgs_schema import contract


class FieldNode(Node):
    def __init__(self, parameter_overrides: list | None = None, **node_options) -> None:
        super().__init__("field_node", parameter_overrides=parameter_overrides or [], **node_options)
        self.values = declare(self, FIELD_PARAMS)
        self._order = convert.StampOrder("direction", strict=False)
        self._cmd_pub = self.create_publisher(RotatingFieldMsg, contract.COMMAND.name, profile(contract.COMMAND.qos))
        self._b_pub = self.create_publisher(MagneticField, contract.FIELD_SAMPLE.name,
                                            profile(contract.FIELD_SAMPLE.qos))
        self.create_subscription(Vector3Stamped, contract.DIRECTION.name, self._on_direction,
                                 profile(contract.DIRECTION.qos))

    def _on_direction(self, msg: Vector3Stamped) -> None:
        try:
            stamp, p = convert.direction_from_msg(msg)
            self._order.check(stamp)
        except MessageRejected as e:
            self.get_logger().warning(f"rejected direction: {e}")
            return
        on = bool(self.values["enabled"]) and float(self.values["magnitude"]) > 0.0
        cmd = RotatingField(axis=tuple(p), frequency_hz=float(self.values["frequency"]),
                            magnitude_t=float(self.values["magnitude"])) if on else None
        self._cmd_pub.publish(convert.rotating_field_msg(cmd, stamp, axis_if_off=p))
        b = cmd.sample(stamp / convert.NS) if cmd is not None else (0.0, 0.0, 0.0)
        self._b_pub.publish(convert.magnetic_field_msg(b, stamp))


def main(argv: list[str] | None = None) -> int:
    return run_node("abf-field", "Turn swimming directions into rotating-field commands "
                    "B(t) = B R_x(p) (0, cos wt, sin wt), as a coil driver takes them.", FIELD_PARAMS,
                    lambda overrides: FieldNode(overrides), argv)


if __name__ == "__main__":
    sys.exit(main())
