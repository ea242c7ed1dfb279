"""The CDR readers read exactly what rclpy writes, at every frame length (alignment), and refuse what is cut."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from abf_ros.errors import MessageRejected
from abf_ros.field import RotatingField
from abf_ros.ros import convert


@pytest.mark.parametrize("frame", ["capillary", "", "c", "ab", "abc", "abcdefgh", "x" * 37])
def test_pose_and_direction_round_trip_at_every_alignment(frame):
    rng = np.random.default_rng(len(frame))
    x = rng.uniform(-1e-3, 1e-3, 3)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    t = 1_797_000_000_123_456_789
    stamp, x2, q2 = convert.pose_from_cdr(serialize_message(convert.pose_msg(x, q, t, frame)), frame)
    assert stamp == t and np.array_equal(x2, x) and np.array_equal(q2, q)
    p = rng.normal(size=3)
    stamp, p2 = convert.direction_from_cdr(serialize_message(convert.direction_msg(p, 12345, frame)), frame)
    assert stamp == 12345 and np.allclose(p2, p / np.linalg.norm(p), rtol=0, atol=1e-15)
    b = rng.normal(size=3) * 1e-3
    stamp, b2 = convert.magnetic_field_from_cdr(serialize_message(convert.magnetic_field_msg(b, 777, frame)), frame)
    assert stamp == 777 and np.array_equal(b2, b)


@pytest.mark.parametrize("answer", [True, False])
def test_rotating_field_round_trip(answer):
    cmd = RotatingField(axis=(0.0, 0.6, 0.8), frequency_hz=950.0, magnitude_t=2.5e-3, reference_time_s=1.25,
                        phase_rad=-2.0)
    stamp, back, got_answer = convert.rotating_field_from_cdr(serialize_message(
        convert.rotating_field_msg(cmd, 1_250_000_000, answer=answer)))
    assert stamp == 1_250_000_000 and got_answer is answer
    assert back.axis == pytest.approx(cmd.axis) and back.frequency_hz == 950.0 and back.magnitude_t == 2.5e-3
    assert back.reference_time_s == 1.25 and back.phase_rad == -2.0
    origin = 987_654 * 10**9  # the simulator's world counts from its clock origin, to the nanosecond
    shifted = replace(cmd, reference_time_s=987_655.25)
    _, back, _ = convert.rotating_field_from_cdr(serialize_message(
        convert.rotating_field_msg(shifted, origin + 1_250_000_000)), clock_origin_ns=origin)
    assert back.reference_time_s == 1.25
    off = serialize_message(convert.rotating_field_msg(None, 7, axis_if_off=np.array([0, 0, 1.0])))
    assert convert.rotating_field_from_cdr(off) == (7, None, True)
    assert convert.clock_from_cdr(serialize_message(convert.clock_msg(42))) == 42


def test_what_is_broken_is_refused_with_its_reason():
    good = serialize_message(convert.pose_msg(np.zeros(3), np.array([0, 0, 0, 1.0]), 5))
    cases = {
        "malformed": [b"", b"\x07\x01\x00\x00", good[:-1], good[:14]],
        "wrong frame": [serialize_message(convert.pose_msg(np.zeros(3), np.array([0, 0, 0, 1.0]), 5, "map"))],
        "non-finite": [serialize_message(convert.pose_msg(np.array([math.nan, 0, 0]), np.array([0, 0, 0, 1.0]), 5))],
        "out of range": [serialize_message(convert.pose_msg(np.array([3.0, 0, 0]), np.array([0, 0, 0, 1.0]), 5))],
        "not a unit quaternion": [serialize_message(convert.pose_msg(np.zeros(3), np.array([0, 0, 0, 2.0]), 5))],
    }
    negative = convert.pose_msg(np.zeros(3), np.array([0, 0, 0, 1.0]), 5)
    negative.header.stamp.sec = -3
    cases["invalid stamp"] = [serialize_message(negative)]
    for reason, messages in cases.items():
        for data in messages:
            with pytest.raises(MessageRejected) as e:
                convert.pose_from_cdr(data)
            assert e.value.reason == reason, (reason, data[:20])
    with pytest.raises(MessageRejected, match="zero length"):
        convert.direction_from_cdr(serialize_message(convert.direction_msg(np.array([5e-324, 0, 0]), 1)))
