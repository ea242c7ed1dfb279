"""Commands print no Warp banner or CUDA-driver warning on a CPU machine, and progress bars reach a terminal only
(issue 23): a redirected log or a captured stdout holds the command's own output alone."""

from __future__ import annotations

import fcntl
import os
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
WARP_LINE = re.compile(r"^Warp ", re.MULTILINE)  # "Warp 1.19.0 initialized:", "Warp CUDA warning: ..."


def _env(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "ABF_ROS_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}


@pytest.mark.parametrize("args", [
    ["abf-run", "--help"],
    # the SDE engine, and T* for the optimality ratio: both Warp users of an evaluation
    ["abf-eval", "greedy", "--geometry", "toy-bifurcation", "--trials", "4", "--levels", "1", "--no-figures",
     "--trajectories", "0", "--out", "{tmp}/eval"],
])
def test_no_warp_lines(args, tmp_path):
    cmd = [str(BIN / args[0]), *(a.replace("{tmp}", str(tmp_path)) for a in args[1:])]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=_env(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    assert not WARP_LINE.search(out.stdout) and not WARP_LINE.search(out.stderr), out.stdout + out.stderr
    assert "%|" not in out.stderr  # no progress bar in a redirected log


PROBE = ("import abf_ros.progress as p; p.DELAY_S = 0\n"
         "for _ in p.progress(range(3), desc='probe-bar', unit='x'): pass")


def test_progress_shows_on_a_terminal_only(tmp_path):
    piped = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60,
                           env=_env(tmp_path))
    assert piped.returncode == 0 and "probe-bar" not in piped.stderr, piped.stderr
    leader, follower = os.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))  # a 0x0 terminal draws no bar
    try:
        proc = subprocess.Popen([sys.executable, "-c", PROBE], stderr=follower, stdout=subprocess.DEVNULL,
                                env=_env(tmp_path))
        os.close(follower)
        seen = b""
        while True:  # read while it runs: Linux drops a pty's unread output once its last writer closes
            try:
                chunk = os.read(leader, 4096)
            except OSError:  # EIO: the terminal has no writer left
                break
            if not chunk:
                break
            seen += chunk
        rc = proc.wait(timeout=60)
    finally:
        os.close(leader)
    assert rc == 0 and b"probe-bar" in seen, seen
