"""Ctrl-C and SIGTERM: a flag inside spin loops, an immediate stop outside them, and the shell's exit codes."""

import os
import signal
import time

import pytest

from abf_ros import interrupt
from abf_ros.errors import Interrupted


def _deliver(sig: int) -> None:
    os.kill(os.getpid(), sig)
    time.sleep(0.05)  # the handler runs at the next bytecode boundary of the main thread


@pytest.fixture
def handlers():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    interrupt.reset()
    yield
    interrupt.reset()
    for s, h in before.items():
        signal.signal(s, h)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_inside_a_loop_the_first_signal_sets_the_flag_and_a_second_one_interrupts(handlers, sig, code):
    with interrupt.deferred() as stop:
        assert not stop.is_set() and not interrupt.requested()
        _deliver(sig)  # no KeyboardInterrupt here: a flag, wherever the main thread was
        assert stop.is_set() and interrupt.requested()
        with pytest.raises(Interrupted, match=signal.Signals(sig).name):
            interrupt.check()  # what a long DPD step calls between its chunks
        with pytest.raises(KeyboardInterrupt):
            _deliver(sig)
    assert interrupt.exit_code() == code


def test_outside_a_loop_a_signal_stops_at_once(handlers):
    interrupt.install()
    with pytest.raises(KeyboardInterrupt):
        _deliver(signal.SIGTERM)  # e.g. during the world's build: nobody would read a flag
    assert interrupt.requested() and interrupt.exit_code() == 143
