"""Ctrl-C and SIGTERM reach a spin loop as a flag it cannot miss, and the previous handlers come back after."""

import os
import signal
import time

import pytest

from abf_ros.ros.runtime import stop_requested


def _deliver(sig: int) -> None:
    os.kill(os.getpid(), sig)
    time.sleep(0.05)  # the handler runs at the next bytecode boundary of the main thread


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_first_signal_sets_the_flag_and_a_second_one_interrupts(sig):
    before = signal.getsignal(sig)
    with stop_requested() as stop:
        assert not stop.is_set()
        _deliver(sig)  # no KeyboardInterrupt here: a flag, wherever the main thread was
        assert stop.is_set()
        with pytest.raises(KeyboardInterrupt):
            _deliver(sig)
    assert signal.getsignal(sig) is before
