"""Keep ROS 2 discovery on loopback, with an explicit domain, before rclpy starts.

Fast DDS multicasts discovery on every interface unless ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is set before
rclpy.init (shared/reference/ros2-wheels.md verified this with tcpdump); setting it after init is too late. No
command of this project may send a packet off loopback, so this module does not import rclpy and every entry point
calls ``configure_network`` first.
"""

from __future__ import annotations

import os
import sys

from abf_ros.errors import ConfigError

#: Our default domain, used when neither --domain-id nor ROS_DOMAIN_ID says otherwise.
DEFAULT_DOMAIN_ID = 42
DOMAIN_ID_RANGE = (0, 101)  # 0..101 keeps Fast DDS's port arithmetic on Linux valid (REP/ROS docs)


def configure_network(domain_id: int | None = None) -> int:
    """Force localhost-only discovery and set the domain id; returns the domain id in force."""
    if "rclpy" in sys.modules and getattr(sys.modules["rclpy"], "ok", lambda: False)():
        raise RuntimeError("configure_network() must run before rclpy.init()")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.pop("ROS_STATIC_PEERS", None)
    os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated on Jazzy; the range above replaces it
    if domain_id is None:
        raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
        domain_id = DEFAULT_DOMAIN_ID if raw == "" else parse_domain(raw)
    domain_id = parse_domain(domain_id)
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    return domain_id


def parse_domain(value: object) -> int:
    lo, hi = DOMAIN_ID_RANGE
    try:
        d = int(str(value))
    except ValueError:
        raise ConfigError("ROS_DOMAIN_ID", value, f"an integer in [{lo}, {hi}]") from None
    if not lo <= d <= hi:
        raise ConfigError("ROS_DOMAIN_ID", value, f"an integer in [{lo}, {hi}]")
    return d
