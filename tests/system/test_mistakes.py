"""Ordinary mistakes end in one line naming the field, the value and what is allowed: exit 2, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PY = [sys.executable, "-m"]
RUN = [*PY, "abf_app.launch", "--geometry", "toy-bifurcation", "--policy", "greedy"]
UNWRITABLE = "/proc/abf-ros-test/out"  # not creatable, even for root

CASES = {
    "run --output": ([*RUN, "--output", UNWRITABLE + ".mcap"], "--output='/proc"),
    "run --processes --output": ([*RUN, "--processes", "--output", UNWRITABLE + ".mcap"], "--output='/proc"),
    "run --output-dir": ([*RUN, "--output-dir", UNWRITABLE], "--output-dir='/proc"),
    "replay --save": ([*PY, "abf_app.replay.cli", "x.mcap", "--save", UNWRITABLE + ".rrd"], "--save='/proc"),
    "flow -o": ([*PY, "abf_app.flow_cli", "solve", "x.npz", "-o", UNWRITABLE + ".npz"], "--out='/proc"),
    "figures --out": ([*PY, "abf_app.figures", "--out", UNWRITABLE], "--out='/proc"),
    "pipeline --out": ([*PY, "abf_app.pipeline", "--geometry", "toy-bifurcation", "--out", UNWRITABLE], "--out='/proc"),
    "run --domain-id": ([*RUN, "--domain-id", "300"], "--domain-id=300 is not allowed: expected an integer in [0, "),
    "sim --domain-id": ([*PY, "sim_node.node", "--domain-id", "300"], "--domain-id=300"),
    "integer": ([*RUN, "--episodes", "2.5"], "episodes='2.5' is not allowed: expected an integer in [1, "),
    "flag type": ([*RUN, "--sde.swim-speed", "fast"], "sde.swim_speed='fast' is not allowed: expected a number in "
                  "[0, 100]"),
    "ros-args type": ([*RUN, "--ros-args", "-p", "sde.swim_speed:=fast"],
                      "sde.swim_speed='fast' is not allowed: expected a"),
    "ros-args range": ([*PY, "sim_node.node", "--ros-args", "-p", "sde.swim_speed:=-1"],
                       "sde.swim_speed=-1 is not allowed"),
    "ros-args name": ([*PY, "policy_node.node", "--ros-args", "-p", "sde.swim_speed:=1"],
                      "parameter='sde.swim_speed'"),
    "ros-args old name": ([*PY, "sim_node.node", "--ros-args", "-p", "swim_speed:=1"], "parameter='swim_speed'"),
    "ros-args int": ([*PY, "field_node.node", "--ros-args", "-p", "watchdog_timeout_s:=x"], "watchdog_timeout_s='x'"),
    "params file": ([*PY, "sim_node.node", "--ros-args", "--params-file", "PARAMS"], "sde.noise_D='loud'"),
    "ros-args unparsable": ([*PY, "sim_node.node", "--ros-args", "-r"], "--ros-args='--ros-args -r' is not allowed: "
                            "expected arguments rcl can parse"),
    "params file missing": ([*RUN, "--ros-args", "--params-file", "no-such.yaml"], "--params-file='no-such.yaml'"),
    "unknown flag": ([*RUN, "--no-such-flag"], "unrecognized arguments: --no-such-flag (see abf-run --help)"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_a_mistake_is_one_line_and_exit_2(name, tmp_path):
    cmd, expected = CASES[name]
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    sde:\n      noise_D: loud\n")
    cmd = [str(params) if c == "PARAMS" else c for c in cmd]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1, out.stderr[-3000:]
    assert expected in lines[0] and "Traceback" not in out.stderr


def test_a_bad_ros_domain_id_in_the_environment_is_one_line(tmp_path):
    out = subprocess.run(RUN, capture_output=True, text=True, timeout=120, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT), "ROS_DOMAIN_ID": "abc"})
    assert out.returncode == 2 and out.stderr.strip().splitlines() == [
        "abf-run: error: ROS_DOMAIN_ID='abc' is not allowed: expected an integer in [0, 101]"]
