"""The loop with every node as its own process, started from the entry points; crashes leave readable files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from abf_ros.recording.mcap_ros2 import iter_recovered

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
RUN = [sys.executable, "-m", "abf_app.launch", "--geometry", "toy-bifurcation", "--policy", "greedy"]


def _env() -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str((int(os.environ["ROS_DOMAIN_ID"]) + 1) % 100)  # apart from in-process tests
    return env


def _distinct_stamps(path: Path) -> dict[str, int]:
    """Messages per topic, counting a re-sent pose (and its repeated answer) once, and of the field commands only
    the answers (not the watchdog's own updates)."""
    from mcap_ros2.reader import read_ros2_messages

    stamps: dict[str, set] = {}
    for m in read_ros2_messages(str(path)):
        if m.channel.topic == "/field/command" and not m.ros_msg.answer:
            continue
        h = getattr(m.ros_msg, "header", None)
        key = (h.stamp.sec, h.stamp.nanosec, getattr(m.ros_msg, "outcome", "")) if h is not None else m.log_time_ns
        stamps.setdefault(m.channel.topic, set()).add(key)
    return {k: len(v) for k, v in stamps.items()}


@pytest.mark.parametrize("name", ["abf-run", "abf-sim", "abf-policy", "abf-field", "abf-record"])
def test_every_entry_point_explains_itself(name):
    out = subprocess.run([str(BIN / name), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout and len(out.stdout) > 400


def test_bad_parameter_is_named_with_its_range():
    out = subprocess.run([*RUN, "--sde.swim-speed", "-1"], capture_output=True, text=True, timeout=60, env=_env())
    assert out.returncode == 2
    assert "swim_speed=" in out.stderr and "[0, 100]" in out.stderr


def test_three_node_processes_reach_the_target(tmp_path):
    """Across processes the run reaches the target and the recording holds every control step.

    The end of a run used to go missing now and then on a loaded machine (the simulator exited before the recorder
    had its last messages; fixed by flush_publishers and drain, tests/faults/test_last_messages.py). Once, before
    writers kept 1000 messages, the recorder lost /field/command from its 84th on; not seen since. A second run is
    still allowed, and the first one's counts are kept in the failure message."""
    first = None
    for attempt in range(2):
        path = tmp_path / f"procs-{attempt}.mcap"
        out = subprocess.run([*RUN, "--processes", "--output", str(path), "--seed", "3"], capture_output=True,
                             text=True, timeout=240, env=_env(), cwd=ROOT)
        assert out.returncode == 0, out.stderr[-3000:]
        summary = json.loads(out.stdout.strip().splitlines()[-1])
        assert summary["reached"] == 1 and summary["error"] is None
        counts = _distinct_stamps(path)
        steps = summary["outcomes"][0]["steps"]
        if counts["/abf/pose"] == counts["/field/command"] == steps:
            break
        first = first or (counts, steps)
    # On a mismatch, the nodes' logs (rejected or stale commands, resent poses) say what came between them.
    assert counts["/abf/pose"] == counts["/field/command"] == steps, (first, counts, steps, out.stderr[-4000:])
    assert counts["/abf/episode"] == 2
    assert _last_coil_state(path) == "ESTOP"  # the field node's last word, sent as it stopped, is in the file


def _last_coil_state(path: Path) -> str | None:
    from mcap_ros2.reader import read_ros2_messages

    states = [m.ros_msg.state for m in read_ros2_messages(str(path), topics=["/field/coils"])]
    return states[-1] if states else None


def _wait_for_bytes(path: Path, n: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} never grew past {n} bytes")


def test_killed_run_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([*RUN, "--episodes", "1000", "--output", str(path), "--quiet"], env=_env(), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for_bytes(path, 300_000, 120)
    finally:
        proc.kill()
        proc.wait()
    with open(path, "rb") as f, pytest.raises(McapError):
        make_reader(f).get_summary()  # no summary: the run never closed the file
    messages = list(iter_recovered(path))
    assert len(messages) > 1000  # everything up to the last complete chunk
    assert {c.topic for _s, c, _m in messages} >= {"/abf/pose", "/field/command"}


def test_ctrl_c_closes_the_recording_properly(tmp_path):
    path = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen([*RUN, "--episodes", "1000", "--output", str(path)], env=_env(), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_bytes(path, 150_000, 120)
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # faulthandler (on in rclpy's EventsExecutor) prints every thread
            _, err = proc.communicate(timeout=30)
            pytest.fail(f"abf-run still running 60 s after SIGINT; its threads:\n{err[-6000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name for m in reader.iter_metadata()}
    assert summary is not None and summary.statistics.message_count > 1000
    assert {"run", "config", "outcome"} <= meta


def test_a_recorder_that_heard_nothing_keeps_no_file(tmp_path):
    path = tmp_path / "nothing.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "abf_ros.ros.recorder_node", "--output", str(path)],
                            env={**_env(), "ROS_DOMAIN_ID": str((int(os.environ["ROS_DOMAIN_ID"]) + 7) % 100)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not path.exists():  # the node is up once its file is
        assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    time.sleep(2.0)  # past its subscriptions: it is spinning
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert not path.exists() and "no message heard" in err
    assert json.loads(out.splitlines()[-1])["recording"] is None
