"""Amplifier backends: the one interface the coil driver writes set points through and reads currents back from.

A backend is anything with the four methods of ``AmplifierBackend``; ``make_backend`` builds the three shipped:

* ``serial``: a serial port (USB-serial amplifier, or a pseudo-terminal) through pyserial, speaking
  ``abf_ros.amplifier.protocol``;
* ``tcp``: the same protocol over a tcp socket (default 127.0.0.1; an amplifier's network port);
* ``emulated``: the emulated lab's amplifier model in this process, no link at all (for benches and a first
  look without the lab process).

Every method returns at once (the node calls them from its timer): ``write`` queues bytes, ``read`` returns the
newest measurement that has arrived since the last call, or None. A broken link raises ``LinkError``; the
driver then goes to zero and the node reopens the backend.
"""

from __future__ import annotations

import socket
import time
from typing import Protocol

import numpy as np

from abf_ros.amplifier.protocol import (
    LineBuffer,
    Measurement,
    ProtocolError,
    encode_set,
    encode_zero,
    parse_amplifier_line,
)
from abf_ros.errors import AbfError, ConfigError

BACKENDS = ("serial", "tcp", "emulated")


class LinkError(AbfError):
    """The link to the amplifier is down or refused our bytes; the message names the link and the cause."""


class AmplifierBackend(Protocol):
    """The driver's view of an amplifier."""

    description: str
    """Where it is (for logs): e.g. 'tcp 127.0.0.1:5600'."""
    errors: list[str]
    """ERR lines and unparsable lines from the amplifier, newest last (the node logs and clears them)."""

    def open(self) -> None:
        """Connect; raises LinkError."""

    def write(self, seq: int, currents_a: np.ndarray | None) -> None:
        """Send set points (None: ZERO, every current to zero now); raises LinkError."""

    def read(self) -> Measurement | None:
        """The newest measurement received since the last call, or None; raises LinkError."""

    def close(self) -> None:
        """Disconnect; never raises."""


class _LineBackend:
    """The protocol over a byte stream; subclasses provide _send, _recv (non-blocking) and _open / _close."""

    def __init__(self, n_coils: int) -> None:
        self.n_coils = n_coils
        self._buffer = LineBuffer()
        self.errors: list[str] = []
        """ERR lines and unparsable lines from the amplifier, newest last (the node logs and clears them)."""

    def write(self, seq: int, currents_a: np.ndarray | None) -> None:
        self._send(encode_zero(seq) if currents_a is None else encode_set(seq, currents_a))

    def read(self) -> Measurement | None:
        newest = None
        for line in self._buffer.feed(self._recv()):
            try:
                msg = parse_amplifier_line(line, self.n_coils)
            except ProtocolError as e:
                self.errors.append(str(e))
                continue
            if isinstance(msg, Measurement):
                newest = msg
            elif isinstance(msg, str):
                self.errors.append(f"amplifier: {msg}")
            elif msg != self.n_coils:
                raise LinkError(f"{self.description}: the amplifier drives {msg} coils, the calibration has "
                                f"{self.n_coils}")
        return newest

    def hello(self, timeout_s: float) -> None:
        """Send HELLO and wait for READY with the right coil count; raises LinkError."""
        self._send(b"HELLO\n")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self._buffer.feed(self._recv()):
                try:
                    msg = parse_amplifier_line(line, self.n_coils)
                except ProtocolError:
                    continue
                if isinstance(msg, int):
                    if msg != self.n_coils:
                        raise LinkError(f"{self.description}: the amplifier drives {msg} coils, the calibration "
                                        f"has {self.n_coils}")
                    return
            time.sleep(0.002)
        raise LinkError(f"{self.description}: no READY within {timeout_s:g} s of HELLO")


class TcpBackend(_LineBackend):
    def __init__(self, n_coils: int, host: str = "127.0.0.1", port: int = 5600, timeout_s: float = 1.0) -> None:
        super().__init__(n_coils)
        self.host, self.port, self.timeout_s = host, int(port), timeout_s
        self.description = f"tcp {host}:{port}"
        self._sock: socket.socket | None = None

    def open(self) -> None:
        self.close()
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.timeout_s)
        except OSError as e:
            raise LinkError(f"{self.description}: cannot connect ({e.strerror or e})") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.setblocking(False)
        self.hello(self.timeout_s)

    def _send(self, data: bytes) -> None:
        if self._sock is None:
            raise LinkError(f"{self.description}: not connected")
        try:
            self._sock.sendall(data)
        except OSError as e:
            raise LinkError(f"{self.description}: send failed ({e.strerror or e})") from None

    def _recv(self) -> bytes:
        if self._sock is None:
            raise LinkError(f"{self.description}: not connected")
        chunks = []
        while True:
            try:
                data = self._sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return b"".join(chunks)
            except OSError as e:
                raise LinkError(f"{self.description}: receive failed ({e.strerror or e})") from None
            if not data:
                raise LinkError(f"{self.description}: the amplifier closed the connection")
            chunks.append(data)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class SerialBackend(_LineBackend):
    def __init__(self, n_coils: int, device: str, baud: int = 115200, timeout_s: float = 1.0) -> None:
        super().__init__(n_coils)
        self.device, self.baud, self.timeout_s = device, int(baud), timeout_s
        self.description = f"serial {device} at {baud} baud"
        self._port = None

    def open(self) -> None:
        import serial

        self.close()
        try:
            self._port = serial.Serial(self.device, self.baud, timeout=0, write_timeout=self.timeout_s)
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"{self.description}: cannot open ({e})") from None
        self.hello(self.timeout_s)

    def _send(self, data: bytes) -> None:
        import serial

        if self._port is None:
            raise LinkError(f"{self.description}: not open")
        try:
            self._port.write(data)
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"{self.description}: write failed ({e})") from None

    def _recv(self) -> bytes:
        import serial

        if self._port is None:
            raise LinkError(f"{self.description}: not open")
        try:
            return self._port.read(self._port.in_waiting or 1)
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"{self.description}: read failed ({e})") from None

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except OSError:
                pass  # closing a port whose device vanished: it is closed either way
            self._port = None


class EmulatedBackend:
    """The emulated amplifier in this process: the protocol's encoding and parsing, without the link."""

    def __init__(self, n_coils: int, spec=None) -> None:
        from abf_ros.amplifier.emulator import AmplifierEndpoint, AmplifierSpec

        self.n_coils = n_coils
        self.description = "emulated amplifier (in process)"
        self.errors: list[str] = []
        self.endpoint = AmplifierEndpoint(spec or AmplifierSpec(n_coils=n_coils))
        self._buffer = LineBuffer()

    def open(self) -> None:
        self.endpoint.receive(b"HELLO\n")

    def write(self, seq: int, currents_a: np.ndarray | None) -> None:
        self.endpoint.receive(encode_zero(seq) if currents_a is None else encode_set(seq, currents_a))

    def read(self) -> Measurement | None:
        newest = None
        for line in self._buffer.feed(self.endpoint.transmit()):
            msg = parse_amplifier_line(line, self.n_coils)
            if isinstance(msg, Measurement):
                newest = msg
        return newest

    def close(self) -> None:
        self.endpoint.receive(encode_zero(0))
        self.endpoint.transmit()


def make_backend(kind: str, n_coils: int, device: str = "", baud: int = 115200, host: str = "127.0.0.1",
                 port: int = 5600, timeout_s: float = 1.0) -> AmplifierBackend:
    """The backend named ``kind``; ConfigError names what is missing or not allowed."""
    if kind == "serial":
        if not device:
            raise ConfigError("device", device, "a serial port path (e.g. /dev/ttyUSB0) for backend serial")
        return SerialBackend(n_coils, device, baud, timeout_s)
    if kind == "tcp":
        return TcpBackend(n_coils, host, port, timeout_s)
    if kind == "emulated":
        return EmulatedBackend(n_coils)
    raise ConfigError("backend", kind, f"one of {', '.join(BACKENDS)}")
