"""The contract's named QoS profiles as rclpy profiles."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from msgs_schema.contract import Qos

PROFILES: dict[Qos, QoSProfile] = {
    Qos.CONTROL: QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE),
    Qos.LATCHED: QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL),
    Qos.CLOCK: QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE),
    Qos.SENSOR: QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.VOLATILE),
}


#: The recorder's queue per topic: it must keep every message while its process waits for a core (a loaded
#: 2-core machine stalls a process for tens of ms; at 1,000 control steps/s a queue of 10 lost 5 steps in 4 runs).
RECORDER_DEPTH = 2000


def profile(q: Qos) -> QoSProfile:
    return PROFILES[q]


def recorder_profile(q: Qos) -> QoSProfile:
    """The topic's profile with the recorder's deep queue (depth does not change which publishers match)."""
    p = PROFILES[q]
    return QoSProfile(history=p.history, depth=RECORDER_DEPTH, reliability=p.reliability, durability=p.durability)
