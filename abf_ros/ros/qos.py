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
    Qos.TF: QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE),
}


#: The recorder's queue per topic: it must keep every message while its process waits for a core (a loaded
#: 2-core machine stalls a process for tens of ms; at 1,000 control steps/s a queue of 10 lost 5 steps in 4 runs).
RECORDER_DEPTH = 2000


#: A reliable writer's history is what it can re-send to a reader that fell behind: at depth 10 a recorder
#: process that a loaded machine stalled for ~10 ms lost 10 consecutive steps of a 1,000 steps/s loop (a
#: fresh-clone CI run); 1000 is a second of the loop.
WRITER_DEPTH = 1000
#: A node's reader keeps the newest 10: under a flood of bad messages, older ones are worth nothing.
READER_DEPTH = 10


def _with_depth(p: QoSProfile, depth: int) -> QoSProfile:
    return QoSProfile(history=p.history, depth=depth, reliability=p.reliability, durability=p.durability)


def profile(q: Qos) -> QoSProfile:
    """A publisher's profile (and a probe's): reliable volatile topics keep WRITER_DEPTH for re-sending; latched
    ones keep the latest 10 for late joiners."""
    p = PROFILES[q]
    deep = p.reliability == ReliabilityPolicy.RELIABLE and p.durability == DurabilityPolicy.VOLATILE
    return _with_depth(p, WRITER_DEPTH) if deep else p


def subscriber_profile(q: Qos) -> QoSProfile:
    """A node's subscription: the newest READER_DEPTH messages (depth does not change which publishers match)."""
    return _with_depth(PROFILES[q], READER_DEPTH)


def recorder_profile(q: Qos) -> QoSProfile:
    """The topic's profile with the recorder's deep queue (depth does not change which publishers match)."""
    return _with_depth(PROFILES[q], RECORDER_DEPTH)
