"""The amplifier line protocol: what ``serial`` and ``tcp`` backends speak, and what an amplifier must answer.

ASCII, one message per line ending in ``\\n``, fields separated by single spaces, currents in amperes as decimal
numbers (``%.6f``), ``seq`` an unsigned integer the host increments per message (mod 2^32):

    host -> amplifier
      HELLO                       identify; the amplifier answers READY <n_coils>
      SET <seq> <I_1> ... <I_n>   current set points, one per coil, in the coil order of the calibration
      ZERO <seq>                  every current to zero now (emergency stop, shutdown)
    amplifier -> host
      READY <n_coils>
      MEAS <seq> <M_1> ... <M_n>  measured currents, answering the SET or ZERO numbered seq
      ERR <text>                  a refused line (wrong count, not a number, over the amplifier's own limit)

Every SET and ZERO is answered by one MEAS, so the host sees both its link and its coils on every tick. The
host sends a SET on every tick even when nothing changed: that is the heartbeat. An amplifier must drive every
current to zero by itself when no SET or ZERO has arrived for its own watchdog time (the emulated lab: 50 ms),
so a cut cable or a dead host leaves the coils at zero without any help from this side. Lines longer than
``MAX_LINE`` bytes are refused whole. Plain functions, no I/O: the backends and the emulated amplifier share them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Longest line either side accepts (64 coils at 16 characters each fits easily).
MAX_LINE = 1024
SEQ_MOD = 2**32


class ProtocolError(ValueError):
    """A line that is not a message of this protocol; the text says what was wrong."""


@dataclass(frozen=True)
class Measurement:
    """One MEAS line: the currents the amplifier measured when it answered message ``seq``."""

    seq: int
    currents_a: np.ndarray


def _line(verb: str, seq: int, currents_a: np.ndarray) -> bytes:
    return (f"{verb} {seq % SEQ_MOD} " + " ".join(f"{float(v):.6f}" for v in currents_a) + "\n").encode()


def encode_set(seq: int, currents_a: np.ndarray) -> bytes:
    return _line("SET", seq, currents_a)


def encode_zero(seq: int) -> bytes:
    return b"ZERO %d\n" % (seq % SEQ_MOD)


def encode_meas(seq: int, currents_a: np.ndarray) -> bytes:
    return _line("MEAS", seq, currents_a)


def _numbers(fields: list[str], what: str) -> np.ndarray:
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise ProtocolError(f"{what}: {' '.join(fields)[:80]!r} are not all numbers") from None
    if not all(map(math.isfinite, values)):
        raise ProtocolError(f"{what}: {values} are not all finite")
    return np.array(values)


def _seq(text: str) -> int:
    if not text.isdigit() or int(text) >= SEQ_MOD:
        raise ProtocolError(f"seq {text!r} is not an unsigned 32-bit integer")
    return int(text)


def parse_host_line(line: bytes, n_coils: int) -> tuple[str, int, np.ndarray | None]:
    """(verb, seq, set points or None) of a host line: HELLO, SET or ZERO."""
    fields = line.decode("ascii", errors="replace").split()
    if not fields:
        raise ProtocolError("empty line")
    verb = fields[0]
    if verb == "HELLO" and len(fields) == 1:
        return verb, 0, None
    if verb == "ZERO" and len(fields) == 2:
        return verb, _seq(fields[1]), None
    if verb == "SET" and len(fields) >= 2:
        if len(fields) != 2 + n_coils:
            raise ProtocolError(f"SET carries {len(fields) - 2} currents, expected {n_coils}")
        return verb, _seq(fields[1]), _numbers(fields[2:], "SET")
    raise ProtocolError(f"unknown message {line[:40]!r}: expected HELLO, SET <seq> <I_1..I_n> or ZERO <seq>")


def parse_amplifier_line(line: bytes, n_coils: int) -> Measurement | int | str:
    """A MEAS line as a Measurement, READY as its coil count, ERR as its text."""
    fields = line.decode("ascii", errors="replace").split()
    if fields and fields[0] == "MEAS" and len(fields) >= 2:
        if len(fields) != 2 + n_coils:
            raise ProtocolError(f"MEAS carries {len(fields) - 2} currents, expected {n_coils}")
        return Measurement(_seq(fields[1]), _numbers(fields[2:], "MEAS"))
    if len(fields) == 2 and fields[0] == "READY" and fields[1].isdigit():
        return int(fields[1])
    if fields and fields[0] == "ERR":
        return " ".join(fields[1:])
    raise ProtocolError(f"unknown amplifier message {line[:40]!r}: expected READY, MEAS or ERR")


class LineBuffer:
    """Bytes in, complete lines out; a line longer than MAX_LINE is dropped whole and reported."""

    def __init__(self) -> None:
        self._buf = b""
        self.overlong = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        if len(self._buf) > MAX_LINE:
            self._buf, self.overlong = b"", self.overlong + 1
        out = []
        for ln in lines:
            if len(ln) > MAX_LINE:
                self.overlong += 1
            elif ln.strip():
                out.append(ln.strip())
        return out
