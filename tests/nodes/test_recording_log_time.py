"""``abf-run --log-time wall``: the recording's log times are wall-clock dates, its publish times the stamps."""

from __future__ import annotations

import time

from mcap.reader import make_reader

from abf_app.launch import ALL_PARAMS, build_parser, run_in_process
from abf_ros.params import resolve
from abf_ros.recording.reader import read_recording


def test_wall_log_time_dates_every_message(toy_world, tmp_path):
    assert build_parser().parse_args([]).log_time == "stamp"
    path = tmp_path / "wall.mcap"
    values = resolve(ALL_PARAMS, {"geometry": "toy-bifurcation", "policy": "greedy"})
    t0 = time.time_ns()
    assert run_in_process(values, path, flow=toy_world, log_time="wall")["error"] is None
    t1 = time.time_ns()
    with open(path, "rb") as f:
        messages = [m for _, _, m in make_reader(f).iter_messages()]
    assert len(messages) > 10
    assert all(t0 <= m.log_time <= t1 for m in messages)  # simulation stamps are < 1 s from the epoch
    assert any(m.publish_time < 10**12 for m in messages)  # the stamps (simulation time) are kept
    assert read_recording(path).metadata["run"]["log_time"] == "wall"
