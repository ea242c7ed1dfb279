"""The coil driver's limits and latches, the line protocol, and the driver over real links to the emulated
amplifier: a tcp socket on 127.0.0.1 and a pseudo-terminal, each with the link dropped mid-run."""

from __future__ import annotations

import time

import numpy as np
import pytest

from abf_ros.amplifier.emulator import AmplifierEndpoint, AmplifierSpec, PtyAmplifierServer, TcpAmplifierServer
from abf_ros.amplifier.protocol import Measurement, ProtocolError, encode_set, parse_amplifier_line, parse_host_line
from abf_ros.errors import MessageRejected
from coil_node.backends import LinkError, SerialBackend, TcpBackend
from coil_node.driver import CoilDriver, CoilDriverConfig, CoilDriverState, CoilLimits

NAMES = ("pair-x", "pair-y", "pair-z")


def limits(**kw) -> CoilLimits:
    base = dict(max_current_a=np.full(3, 5.0), max_slew_a_s=np.full(3, 1e4), resistance_ohm=np.full(3, 1.0),
                max_power_w=100.0)
    return CoilLimits(**{**base, **kw})


def driver(**kw) -> CoilDriver:
    return CoilDriver(NAMES, limits(), CoilDriverConfig(start_enabled=True, **kw), t_s=0.0)


def test_protocol_round_trip_and_refusals():
    verb, seq, values = parse_host_line(encode_set(7, np.array([1.0, -2.5, 0.125]))[:-1], 3)
    assert (verb, seq) == ("SET", 7) and values.tolist() == [1.0, -2.5, 0.125]
    assert isinstance(parse_amplifier_line(b"MEAS 7 1.0 2.0 3.0", 3), Measurement)
    for bad in (b"SET 1 1.0 2.0", b"SET 1 nan 0 0", b"SET -1 0 0 0", b"FIRE 1", b"SET 1 a b c"):
        with pytest.raises(ProtocolError):
            parse_host_line(bad, 3)


def test_limits_current_power_and_slew():
    lim = limits(max_power_w=2.0)
    a = lim.limit(np.array([100.0, 0.0, 0.0]), np.zeros(3), 1.0)
    assert a[0] == pytest.approx(np.sqrt(2.0))  # clipped to 5 A, then to the 2 W budget at 1 ohm
    a = limits().limit(np.array([5.0, -5.0, 0.0]), np.zeros(3), 1e-4)
    assert a.tolist() == pytest.approx([1.0, -1.0, 0.0])  # 1e4 A/s for 0.1 ms


def test_input_silence_slews_to_zero_and_resumes():
    d = driver(input_timeout_s=0.05)
    d.on_setpoints(NAMES, np.array([1.0, 0.0, 0.0]), 0.0)
    _, sent = d.tick(0.01)
    d.on_measurement(Measurement(1, sent), 0.01)
    assert sent[0] == pytest.approx(1.0)
    d.on_measurement(Measurement(1, sent), 0.07)
    _, sent = d.tick(0.07)
    assert d.state is CoilDriverState.IDLE and sent.tolist() == [0.0, 0.0, 0.0]
    d.on_setpoints(NAMES, np.array([0.5, 0.0, 0.0]), 0.08)
    assert d.state is CoilDriverState.ACTIVE


def test_stuck_coil_trips_and_latches_but_lag_does_not():
    d = driver(fault_tolerance_a=0.2, fault_time_s=0.02)
    t = 0.0
    for k in range(40):  # a coil that lags between its last set points is healthy
        t = k * 0.005
        d.on_setpoints(NAMES, np.array([np.sin(20 * t), 0.0, 0.0]), t)
        seq, sent = d.tick(t)
        d.on_measurement(Measurement(seq, sent * 0.5 + d._history.get(seq - 1, sent) * 0.5), t)
    assert d.state is CoilDriverState.ACTIVE
    for k in range(40, 60):  # coil x stuck at 0 A while its set point is 1 A
        t = k * 0.005
        d.on_setpoints(NAMES, np.array([1.0, 0.0, 0.0]), t)
        seq, sent = d.tick(t)
        d.on_measurement(Measurement(seq, np.zeros(3)), t)
    assert d.state is CoilDriverState.TRIPPED and "pair-x" in d.reason
    assert d.tick(t + 0.005)[1] is None  # ZERO, latched
    d.on_setpoints(NAMES, np.array([1.0, 0.0, 0.0]), t + 0.01)
    assert d.state is CoilDriverState.TRIPPED
    d.on_measurement(Measurement(0, np.zeros(3)), t + 0.01)
    assert d.enable(t + 0.01)[0] and d.state is CoilDriverState.ACTIVE


def test_sets_sent_back_to_back_by_a_stalled_host_do_not_trip():
    """After a stall the host's ticks come together: the amplifier answers the second SET with the current still
    at the set point before the first (0.3 A steps of a 10 Hz field at 200 ticks/s)."""
    d = driver(fault_tolerance_a=0.25, fault_time_s=0.02)
    sent_by_seq = {}
    for k in range(60):
        t = 0.1 + k * 0.001  # ticks 1 ms apart instead of 5: a host catching up
        d.on_setpoints(NAMES, np.array([np.sin(2 * np.pi * 10 * k * 0.005), 0.0, 0.0]), t)
        seq, sent = d.tick(t)
        sent_by_seq[seq] = sent
        d.on_measurement(Measurement(seq, sent_by_seq.get(seq - 2, sent)), t)
    assert d.state is CoilDriverState.ACTIVE, d.reason


def test_a_stale_reading_now_and_then_does_not_trip():
    """One measurement in five off by 1 A (a loaded host), for 2 s: healthy, though no 50 ms passes without one."""
    d = driver(fault_tolerance_a=0.25, fault_time_s=0.05)
    for k in range(400):
        t = k * 0.005
        d.on_setpoints(NAMES, np.array([np.sin(2 * np.pi * 10 * t), 0.0, 0.0]), t)
        seq, sent = d.tick(t)
        d.on_measurement(Measurement(seq, sent + (1.0 if k % 5 == 0 else 0.0)), t)
    assert d.state is CoilDriverState.ACTIVE, d.reason


def test_wrong_coils_are_refused_and_estop_latches():
    d = driver()
    with pytest.raises(MessageRejected):
        d.on_setpoints(("a", "b", "c"), np.zeros(3), 0.0)
    with pytest.raises(MessageRejected):
        d.on_setpoints(NAMES, np.array([np.nan, 0, 0]), 0.0)
    d.estop()
    assert d.state is CoilDriverState.ESTOP and d.tick(0.01)[1] is None


def run_link(backend, endpoint, cut, seconds: float = 0.6, rate_hz: float = 200.0) -> dict:
    """Drive a rotating set point through ``backend`` for ``seconds``, calling ``cut()`` at half time."""
    d = CoilDriver(NAMES, limits(max_slew_a_s=np.full(3, 3e4)), CoilDriverConfig(start_enabled=True),
                   t_s=time.monotonic())
    backend.open()
    t0 = time.monotonic()
    before_cut, cut_at, link_lost_at, zero_at, measured = None, None, None, None, 0
    while (now := time.monotonic()) - t0 < seconds:
        if cut_at is None and now - t0 > seconds / 2:
            before_cut = endpoint.currents()
            cut()
            cut_at = now
        d.on_setpoints(NAMES, np.array([np.cos(60 * now), np.sin(60 * now), 0.3]), now)
        try:
            m = backend.read()
            if m is not None:
                measured += 1
                d.on_measurement(m, now)
            seq, cur = d.tick(now)
            backend.write(seq, cur)
        except LinkError:
            d.link_failed("link error")
        if d.state is CoilDriverState.LINK_LOST and link_lost_at is None:
            link_lost_at = now
        if cut_at is not None and zero_at is None and np.max(np.abs(endpoint.currents())) < 1e-3:
            zero_at = now
        time.sleep(1.0 / rate_hz)
    backend.close()
    return dict(driver=d, before_cut=before_cut, cut_at=cut_at, link_lost_at=link_lost_at, zero_at=zero_at,
                measured=measured)


@pytest.mark.parametrize("link", ["tcp", "pty"])
def test_link_dropped_mid_run_goes_to_zero_current(link):
    spec = AmplifierSpec(watchdog_s=0.05)
    endpoint = AmplifierEndpoint(spec)
    if link == "tcp":
        server = TcpAmplifierServer(endpoint, port=0)
        backend = TcpBackend(3, "127.0.0.1", server.port)
        assert server.listener.getsockname()[0] == "127.0.0.1"
    else:
        server = PtyAmplifierServer(endpoint)
        backend = SerialBackend(3, server.path, 115200)
    server.start()
    try:
        def cut():
            endpoint.faults.cut = True

        r = run_link(backend, endpoint, cut)
    finally:
        server.stop()
    assert r["measured"] > 30, "the driver heard the amplifier before the cut"
    assert np.max(np.abs(r["before_cut"])) > 0.5, "currents were flowing before the cut"
    assert r["driver"].state is CoilDriverState.LINK_LOST
    # the amplifier zeroes (below 1 mA) by its own watchdog (50 ms) and the decay; the driver latches within 0.1 s
    assert r["zero_at"] is not None and r["zero_at"] - r["cut_at"] < 0.2
    assert r["link_lost_at"] - r["cut_at"] < 0.2


def test_tcp_connection_closed_by_the_amplifier_is_a_link_error():
    endpoint = AmplifierEndpoint(AmplifierSpec())
    server = TcpAmplifierServer(endpoint, port=0)
    server.start()
    try:
        r = run_link(TcpBackend(3, "127.0.0.1", server.port), endpoint, server.drop_client, seconds=0.4)
    finally:
        server.stop()
    assert r["driver"].state is CoilDriverState.LINK_LOST
    assert r["zero_at"] is not None and r["zero_at"] - r["cut_at"] < 0.2


def test_stuck_coil_in_the_emulated_amplifier_trips_the_driver():
    endpoint = AmplifierEndpoint(AmplifierSpec())
    server = TcpAmplifierServer(endpoint, port=0)
    server.start()
    try:
        r = run_link(TcpBackend(3, "127.0.0.1", server.port), endpoint, lambda: endpoint.stick(1, 0.0))
    finally:
        server.stop()
    assert r["driver"].state is CoilDriverState.TRIPPED and "pair-y" in r["driver"].reason
