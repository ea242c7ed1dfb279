"""The contract's time rule and the throttled rejection log, without ROS."""

from __future__ import annotations

import pytest

from abf_ros.acceptance import ClockRule, RejectionLog, StampWindow
from abf_ros.errors import MessageRejected
from msgs_schema.contract import MAX_AGE_NS, MAX_LEAD_WALL_NS


def _reason(window: StampWindow, stamp: int, now: int | None) -> str:
    with pytest.raises(MessageRejected) as e:
        window.accept(stamp, now)
    return e.value.reason


def test_a_far_future_stamp_is_refused_and_blocks_nothing():
    w = StampWindow("/abf/direction", max_lead_ns=0)
    assert w.accept(100, now_ns=100) == 100
    assert _reason(w, 10**18, now=100) == "ahead of the clock"
    assert w.accept(100, now_ns=100) == 100  # a repeat (a re-sent pose's answer) is fine
    assert w.accept(200, now_ns=200) == 200  # the floor never moved to 1e18


def test_stale_and_out_of_order_stamps_are_refused():
    w = StampWindow("/abf/direction", max_lead_ns=MAX_LEAD_WALL_NS)
    now = 1_797_000_000 * 10**9
    assert w.accept(now - 10**6, now) == now - 10**6
    assert _reason(w, now - MAX_AGE_NS - 1, now) == "stale"  # a sim-time stamp against a wall clock, say
    assert _reason(w, now - 2 * 10**6, now) == "out of order"
    assert w.accept(now + MAX_LEAD_WALL_NS, now) == now + MAX_LEAD_WALL_NS  # a camera clock a little ahead


def test_one_stamp_within_the_lead_holds_good_ones_back_only_until_the_clock_passes_it():
    w = StampWindow("/abf/pose", max_lead_ns=50)
    w.accept(140, now_ns=100)
    assert _reason(w, 120, now=120) == "out of order"
    assert w.accept(141, now_ns=141) == 141


def test_what_comes_before_the_first_clock_is_refused_and_holds_nothing_back():
    w = StampWindow("/abf/direction", max_lead_ns=0)
    assert _reason(w, 300_000, now=None) == "no clock yet"  # another run's direction, before our first /clock
    assert w.accept(0, now_ns=0) == 0  # ours, once the clock runs: not "out of order"
    assert _reason(w, 100_000, now=0) == "ahead of the clock"


def test_rejections_are_counted_per_reason_and_logged_once_a_second():
    lines: list[str] = []
    now = [0.0]
    log = RejectionLog(lines.append, interval_s=1.0, clock=lambda: now[0])
    for _ in range(1000):
        log.reject("/abf/pose", "non-finite", "pose has a non-finite component: [nan]")
    log.reject("/abf/pose", "wrong frame", "x" * 10_000)
    now[0] = 1.5
    log.reject("/abf/pose", "non-finite", "again")
    assert log.counts == {"/abf/pose: non-finite": 1001, "/abf/pose: wrong frame": 1} and log.total == 1002
    assert len(lines) == 3
    assert "999 more refused since the last line" in lines[2]  # those between the two lines: counted, not lost
    assert len(lines[1]) < 300  # a 10 kB detail is cut


def test_another_runs_clock_is_refused_rather_than_followed():
    origin = 700_000 * 10**9
    rule = ClockRule(origin)
    outside = "outside the run's clock span"
    for t, reason in ((5000 * 10**9, outside), (origin - 1, outside), (origin + rule.span_ns, outside)):
        with pytest.raises(MessageRejected) as e:
            rule.accept(t)
        assert e.value.reason == reason and rule.now_ns is None
    assert rule.accept(origin) == origin
    assert rule.accept(origin + MAX_AGE_NS) == origin + MAX_AGE_NS  # a few lost clocks: at most the window
    for t, reason in ((origin + 2 * MAX_AGE_NS + 1, "clock jumped ahead"), (origin, "clock went backwards")):
        with pytest.raises(MessageRejected) as e:
            rule.accept(t)
        assert e.value.reason == reason and rule.now_ns == origin + MAX_AGE_NS
