"""The tf2_msgs/msg/TFMessage that msgs_schema builds is the upstream one: the type name and the RIHS01 type hash
that a publisher announces on the graph (what RViz, tf2_ros and `ros2 topic info -v` match against) equal those of
ROS 2 Jazzy's tf2_msgs, as rosbags computes them independently from its own copy of the Jazzy definitions."""

from __future__ import annotations

import rclpy
from rosbags.typesys import Stores, get_typestore
from tf2_msgs.msg import TFMessage

from abf_ros.ros.qos import profile
from msgs_schema import contract


def test_built_tfmessage_announces_the_upstream_type_name_and_hash(ros):
    node = ros.add(rclpy.create_node("tf_probe", context=ros.context))
    node.create_publisher(TFMessage, contract.TF.name, profile(contract.TF.qos))
    assert ros.spin_until(lambda: node.get_publishers_info_by_topic(contract.TF.name))
    info, = node.get_publishers_info_by_topic(contract.TF.name)
    assert info.topic_type == contract.TF.type == "tf2_msgs/msg/TFMessage"
    announced = f"RIHS{info.topic_type_hash.version:02d}_{info.topic_type_hash.value.hex()}"
    assert announced == get_typestore(Stores.ROS2_JAZZY).hash_rihs01(contract.TF.type)
