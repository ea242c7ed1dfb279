"""The emulated current amplifier and its coils, and the tcp / pseudo-terminal servers that put it on a link.

``AmplifierModel`` is the physics: each coil's current follows its set point as a first-order L/R lag (time
constant ``tau_s``), no faster than the rail allows (``max_slew_a_s`` = V / L) and never beyond the amplifier's
own rating; readings are quantised to ``lsb_a``. A stuck coil keeps the current it had when it stuck (an open
coil is one stuck at 0 A). ``AmplifierEndpoint`` speaks ``abf_ros.amplifier.protocol`` on top of it, with the link's
latency and faults (dropped and delayed packets, a cut link) and the amplifier's own watchdog: no SET or ZERO
for ``watchdog_s`` and every current goes to zero. The servers only move bytes, in a thread of their own, so the
amplifier keeps its own time whatever the rest of the lab process does. No rclpy here.
"""

from __future__ import annotations

import abc
import os
import random
import selectors
import socket
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass

import numpy as np

from abf_ros.amplifier.protocol import LineBuffer, ProtocolError, encode_meas, parse_host_line
from abf_ros.errors import check_range


@dataclass(frozen=True)
class AmplifierSpec:
    """What the emulated amplifier and coils are like; defaults suit ``abf_ros.coils.helmholtz_pairs``."""

    n_coils: int = 3
    max_current_a: float = 5.0
    """The amplifier's own rating: set points beyond it are clipped (the driver should never ask)."""
    tau_s: float = 1e-3
    """L/R time constant of each coil with its amplifier, seconds."""
    max_slew_a_s: float = 2.5e4
    """V_rail / L, amperes per second."""
    lsb_a: float = 5e-4
    """Current-sense quantisation: 16 bits over +-16 A."""
    latency_s: float = 0.0
    """One-way latency of the link, seconds: a set point acts, and its MEAS leaves, this long after arrival."""
    watchdog_s: float = 0.05
    """The amplifier zeroes every current after this long without a SET or ZERO."""

    def __post_init__(self) -> None:
        if not isinstance(self.n_coils, int) or not 1 <= self.n_coils <= 64:
            from abf_ros.errors import ConfigError

            raise ConfigError("n_coils", self.n_coils, "an integer in [1, 64]")
        check_range("max_current_a", self.max_current_a, 0.0, 1e4, lo_open=True)
        check_range("tau_s", self.tau_s, 1e-7, 10.0)
        check_range("max_slew_a_s", self.max_slew_a_s, 0.0, 1e9, lo_open=True)
        check_range("lsb_a", self.lsb_a, 0.0, 1.0)
        check_range("latency_s", self.latency_s, 0.0, 10.0)
        check_range("watchdog_s", self.watchdog_s, 1e-4, 10.0)


class AmplifierModel:
    """Coil currents on the amplifier's clock (seconds, monotone, the caller's)."""

    def __init__(self, spec: AmplifierSpec, t_s: float = 0.0) -> None:
        self.spec = spec
        self.current = np.zeros(spec.n_coils)
        self.target = np.zeros(spec.n_coils)
        self.t_s = t_s
        self.stuck: dict[int, float] = {}
        """Coil index -> the current it is frozen at (a stuck, open or shorted coil)."""

    def set_target(self, currents_a: np.ndarray) -> None:
        lim = self.spec.max_current_a
        self.target = np.clip(np.asarray(currents_a, dtype=float), -lim, lim)

    def stick(self, coil: int, current_a: float | None = None) -> None:
        """Coil ``coil`` stops following its set point from now on (at its present current unless given)."""
        self.stuck[int(coil)] = float(self.current[coil] if current_a is None else current_a)

    def advance(self, t_s: float) -> np.ndarray:
        """Integrate to t_s (exactly per substep of at most tau / 4) and return the true currents."""
        s = self.spec
        remaining = t_s - self.t_s
        while remaining > 0.0:
            h = min(remaining, s.tau_s / 4.0)
            step = (self.target - self.current) * -np.expm1(-h / s.tau_s)
            self.current = self.current + np.clip(step, -s.max_slew_a_s * h, s.max_slew_a_s * h)
            remaining -= h
        self.t_s = max(self.t_s, t_s)
        for k, v in self.stuck.items():
            self.current[k] = v
        return self.current.copy()

    def measured(self) -> np.ndarray:
        """What the current sense reads: the true currents quantised to lsb_a."""
        lsb = self.spec.lsb_a
        return self.current.copy() if lsb == 0.0 else np.round(self.current / lsb) * lsb


@dataclass
class LinkFaults:
    """Faults of the link, switched on and off while it runs."""

    drop_probability: float = 0.0
    """Share of incoming lines lost on the way (their MEAS never comes)."""
    extra_delay_s: float = 0.0
    """Added to the spec's latency for every line, seconds."""
    cut: bool = False
    """The cable is cut: nothing arrives, nothing leaves."""


class AmplifierEndpoint:
    """The amplifier as the host sees it through the line protocol; thread-safe (one lock)."""

    def __init__(self, spec: AmplifierSpec, clock=time.monotonic, seed: int = 0) -> None:
        self.spec = spec
        self.clock = clock
        self.model = AmplifierModel(spec, clock())
        self.faults = LinkFaults()
        self.lock = threading.Lock()
        self._rng = random.Random(seed)
        self._buffer = LineBuffer()
        self._queue: deque[tuple[float, bytes]] = deque()
        self._last_command_s = -float("inf")
        self.errors = 0
        """Lines refused (ERR answered)."""

    def receive(self, data: bytes) -> None:
        """Bytes from the host, arriving now."""
        now = self.clock()
        with self.lock:
            if self.faults.cut:
                return
            for line in self._buffer.feed(data):
                if self._rng.random() < self.faults.drop_probability:
                    continue
                self._queue.append((now + self.spec.latency_s + self.faults.extra_delay_s, line))

    def transmit(self) -> bytes:
        """Act on every line due by now and return the bytes to send back."""
        now = self.clock()
        out = []
        with self.lock:
            while self._queue and self._queue[0][0] <= now:
                due, line = self._queue.popleft()
                self._run_watchdog(due)
                self.model.advance(due)
                out.append(self._answer(line, due))
            self._run_watchdog(now)
            self.model.advance(now)
        return b"" if self.faults.cut else b"".join(out)

    def next_due_s(self) -> float | None:
        with self.lock:
            return self._queue[0][0] if self._queue else None

    def currents(self) -> np.ndarray:
        """The true coil currents now (what makes the field at the swimmer)."""
        now = self.clock()
        with self.lock:
            self._run_watchdog(now)
            return self.model.advance(now)

    def stick(self, coil: int, current_a: float | None = None) -> None:
        with self.lock:
            self.model.stick(coil, current_a)

    def unstick(self) -> None:
        with self.lock:
            self.model.stuck.clear()

    def _run_watchdog(self, t_s: float) -> None:
        deadline = self._last_command_s + self.spec.watchdog_s
        if t_s > deadline and np.any(self.model.target != 0.0):
            self.model.advance(deadline)
            self.model.set_target(np.zeros(self.spec.n_coils))

    def _answer(self, line: bytes, t_s: float) -> bytes:
        try:
            verb, seq, values = parse_host_line(line, self.spec.n_coils)
        except ProtocolError as e:
            self.errors += 1
            return f"ERR {e}\n".encode()
        if verb == "HELLO":
            return f"READY {self.spec.n_coils}\n".encode()
        self._last_command_s = t_s
        self.model.set_target(values if verb == "SET" else np.zeros(self.spec.n_coils))
        if verb == "ZERO":
            self.model.current[:] = 0.0  # the amplifier opens its outputs; the coil discharges into its clamp
        return encode_meas(seq, self.model.measured())


class _Server(threading.Thread, metaclass=abc.ABCMeta):
    """Pumps bytes between one file descriptor at a time and the endpoint until ``stop()``."""

    POLL_S = 0.002

    def __init__(self, endpoint: AmplifierEndpoint, name: str) -> None:
        super().__init__(name=name, daemon=True)
        self.endpoint = endpoint
        self._stop_event = threading.Event()
        self.selector = selectors.DefaultSelector()

    def stop(self) -> None:
        self._stop_event.set()
        self.join(timeout=2.0)

    def _timeout(self) -> float:
        due = self.endpoint.next_due_s()
        return self.POLL_S if due is None else max(0.0, min(self.POLL_S, due - self.endpoint.clock()))

    def run(self) -> None:
        try:
            while not self._stop_event.is_set():
                for key, _ in self.selector.select(self._timeout()):
                    self._readable(key)
                self._flush(self.endpoint.transmit())
        finally:
            self._close()

    @abc.abstractmethod
    def _readable(self, key) -> None: ...

    @abc.abstractmethod
    def _flush(self, data: bytes) -> None: ...

    @abc.abstractmethod
    def _close(self) -> None: ...


class TcpAmplifierServer(_Server):
    """The amplifier on a tcp port of 127.0.0.1 (``port`` 0: any free one; ``self.port`` says which); one host
    at a time, a new connection replaces the old one, as a lab amplifier's single control port does."""

    def __init__(self, endpoint: AmplifierEndpoint, port: int = 0, host: str = "127.0.0.1") -> None:
        super().__init__(endpoint, "amplifier-tcp")
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.client: socket.socket | None = None
        self.selector.register(self.listener, selectors.EVENT_READ, "listen")

    def drop_client(self) -> None:
        """Close the host's connection (a cable pulled and plugged back: the host must reconnect)."""
        if self.client is not None:
            self.selector.unregister(self.client)
            self.client.close()
            self.client = None

    def _readable(self, key) -> None:
        if key.data == "listen":
            conn, _ = self.listener.accept()
            self.drop_client()
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.client = conn
            self.selector.register(conn, selectors.EVENT_READ, "client")
            return
        try:
            data = self.client.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self.drop_client()
        else:
            self.endpoint.receive(data)

    def _flush(self, data: bytes) -> None:
        if data and self.client is not None:
            try:
                self.client.sendall(data)
            except OSError:
                self.drop_client()

    def _close(self) -> None:
        self.drop_client()
        self.listener.close()


class PtyAmplifierServer(_Server):
    """The amplifier behind a pseudo-terminal, as a USB-serial amplifier appears: open ``self.path`` (e.g.
    /dev/pts/7) with pyserial at any baud rate."""

    def __init__(self, endpoint: AmplifierEndpoint) -> None:
        super().__init__(endpoint, "amplifier-pty")
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: bytes as they are
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.selector.register(self.master, selectors.EVENT_READ, "pty")

    def _readable(self, key) -> None:
        try:
            data = os.read(self.master, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: no process has the other side open right now
            time.sleep(self.POLL_S)
            return
        self.endpoint.receive(data)

    def _flush(self, data: bytes) -> None:
        if data:
            try:
                os.write(self.master, data)
            except OSError:
                pass  # nobody listening: the bytes are lost, as on a serial line with no host

    def _close(self) -> None:
        self.selector.unregister(self.master)
        os.close(self.master)
        os.close(self._slave)
