"""Ctrl-C and SIGTERM, whenever they come: one process-wide flag, read between steps, and the exit code they ask.

Why a flag and not KeyboardInterrupt everywhere: raised wherever the main thread happens to be, it can land in a
callback that rclpy's EventsExecutor runs from C++, where it is dropped (abf-run then ignored Ctrl-C, seen twice
on a loaded machine). So inside spin loops (``deferred()``) a signal only sets the flag, which the loops and long
world steps (``check()`` between DPD steps) read; outside them (world build, start-up) it raises at once. A second
signal always raises KeyboardInterrupt, for work stuck where nobody reads the flag. Libraries may call ``check``:
this module imports no rclpy.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from abf_ros.errors import Interrupted

_event = threading.Event()
_state = {"signum": 0, "defer": 0}
_NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}


def _handler(signum: int, frame) -> None:
    first = not _event.is_set()
    if first:
        _state["signum"] = signum
        _event.set()
    if not first or not _state["defer"]:
        raise KeyboardInterrupt


def exit_while_starting(prog: str) -> None:
    """Until ``install``: a signal ends the process at once, with 128 + its number and one line on stderr (nothing
    exists yet that would need closing: called by the console scripts before their imports)."""

    def handler(signum: int, frame) -> None:
        os.write(2, f"{prog}: interrupted by {_NAMES.get(signum, signum)} while starting\n".encode())
        os._exit(128 + signum)

    for s in _NAMES:
        signal.signal(s, handler)


def install() -> None:
    """Take SIGINT and SIGTERM for this process (main thread only; elsewhere a no-op). Safe to call again, e.g.
    after an executor's constructor took the signals for itself."""
    if threading.current_thread() is threading.main_thread():
        for s in _NAMES:
            signal.signal(s, _handler)


@contextmanager
def deferred() -> Iterator[threading.Event]:
    """Inside: a signal only sets the flag (returned), for a loop that tests it between two spin_once calls."""
    install()
    _state["defer"] += 1
    try:
        yield _event
    finally:
        _state["defer"] -= 1


def requested() -> bool:
    return _event.is_set()


def check() -> None:
    """Raise ``Interrupted`` if a stop was asked for: call between the steps of long work."""
    if _event.is_set():
        raise Interrupted(f"interrupted by {signal_name()}")


def signal_name() -> str:
    return _NAMES.get(_state["signum"], "a signal") if _event.is_set() else ""


def exit_code(default: int = 130) -> int:
    """128 + the signal number (130 for SIGINT, 143 for SIGTERM), as shells report a process ended by it."""
    return 128 + _state["signum"] if _state["signum"] else default


def reset() -> None:
    """Forget an earlier stop (tests that run several loops in one process)."""
    _event.clear()
    _state["signum"] = 0

