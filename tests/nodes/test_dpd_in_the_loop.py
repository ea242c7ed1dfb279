"""The DPD world closes the same ROS loop: the field command turns the rigid helix and the pose follows it."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

from abf_app.launch import ALL_PARAMS, run_in_process
from abf_ros.errors import ConfigError
from abf_ros.geometry.toy import bifurcation
from abf_ros.params import resolve


def test_dpd_world_runs_the_loop_and_the_helix_turns_with_the_field(tmp_path):
    values = resolve(ALL_PARAMS, {"world": "dpd", "geometry": "toy-bifurcation", "policy": "greedy",
                                  "dpd.box": "24,16,16", "dpd.density": 3.0, "sde.t_max": 0.4,
                                  "dpd.reynolds": 40.0})  # 4 DPD steps per control step (0.016: about 5000)
    path = tmp_path / "dpd.mcap"
    summary = run_in_process(values, path, flow=bifurcation())
    assert summary["error"] is None
    assert [o["outcome"] for o in summary["outcomes"]] == ["timed_out"] and summary["outcomes"][0]["steps"] == 4
    poses = [m.ros_msg.pose for m in read_ros2_messages(str(path), topics=["/abf/pose"])]
    assert len(poses) == 4
    q = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in poses])
    angle = 2 * np.arccos(np.clip(np.abs(q[:, 3]), 0, 1))
    assert angle[-1] > angle[0] + 0.3  # 1 kHz for 0.3 ms: the magnetic torque has turned the body
    x = np.array([[p.position.x, p.position.y, p.position.z] for p in poses]) / 1e-6
    np.testing.assert_allclose(x[0], bifurcation().inlet, atol=1e-6)  # network coordinates, start at the inlet


def test_dpd_run_leaves_a_checkpoint_that_refuses_to_resume_a_finished_run(tmp_path):
    ckpt = tmp_path / "run.npz"
    values = resolve(ALL_PARAMS, {"world": "dpd", "geometry": "toy-bifurcation", "policy": "greedy",
                                  "dpd.box": "24,16,16", "dpd.density": 3.0, "sde.t_max": 0.2, "dpd.reynolds": 40.0,
                                  "checkpoint": str(ckpt), "checkpoint_every": 1})
    summary = run_in_process(values, tmp_path / "first.mcap", flow=bifurcation())
    assert summary["error"] is None and ckpt.is_file()
    with pytest.raises(ConfigError, match="unfinished"):
        run_in_process(values, tmp_path / "second.mcap", flow=bifurcation())
