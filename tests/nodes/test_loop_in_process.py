"""The whole loop in one process: it reaches the target, is deterministic, and its recording reads back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages

from abf_app.launch import ALL_PARAMS, run_in_process
from abf_ros.geometry.toy import bifurcation
from abf_ros.params import build, resolve
from msgs_schema import contract
from policy_node.policies import load_policy
from sim_node.config import SimConfig
from sim_node.worlds.sde import SDEWorld


@pytest.fixture(scope="module")
def flow():
    return bifurcation()


@pytest.fixture(scope="module")
def run(flow, tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "loop.mcap"
    values = resolve(ALL_PARAMS, {"geometry": "toy-bifurcation", "policy": "greedy", "episodes": 2, "seed": 7})
    summary = run_in_process(values, path, flow=flow)
    return values, summary, path


def test_every_episode_reaches_the_target(run):
    _, summary, _ = run
    assert summary["error"] is None
    assert [o["outcome"] for o in summary["outcomes"]] == ["reached", "reached"]
    assert all(o["distance_to_target"] <= 5.0 for o in summary["outcomes"])


def test_recording_has_every_topic_with_consistent_counts(run):
    _, summary, path = run
    stamps: dict[str, set] = {}
    for m in read_ros2_messages(str(path)):
        if m.channel.topic == contract.COMMAND.name and not m.ros_msg.answer:
            continue  # the field node's own updates (its watchdog after the last step)
        h = getattr(m.ros_msg, "header", None)
        key = (h.stamp.sec, h.stamp.nanosec, getattr(m.ros_msg, "outcome", "")) if h is not None else m.log_time_ns
        stamps.setdefault(m.channel.topic, set()).add(key)
    counts = {k: len(v) for k, v in stamps.items()}  # a pose re-sent for a lost answer counts once
    steps = sum(o["steps"] for o in summary["outcomes"])
    assert set(counts) >= {t.name for t in contract.TOPICS if t is not contract.DIAGNOSTICS and not t.hardware}
    # one pose answered per control step: each episode's start pose, then one after every step but its last
    assert counts["/abf/pose"] == steps
    assert counts["/abf/direction"] == counts["/field/command"] == counts["/abf/pose"]
    assert counts["/abf/episode"] == 2 * len(summary["outcomes"])
    assert counts["/abf/target"] == len(summary["outcomes"])


def test_recording_metadata_holds_config_and_outcome(run):
    values, summary, path = run
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert reader.get_header().profile == "ros2"
    assert json.loads(meta["config"]["seed"]) == values["seed"]
    assert meta["run"]["version"]
    assert meta["outcome"]["status"] == "completed"
    outcome = {k: json.loads(v) for k, v in meta["outcome"].items() if k != "status"}
    assert outcome["reached"] == 2
    assert outcome["time_to_target_s"] == pytest.approx(summary["time_to_target_s"])


def test_independent_reader_rosbags_decodes_every_type(run):
    from rosbags.highlevel import AnyReader

    _, _, path = run
    seen = {}
    with AnyReader([Path(path)]) as reader:
        for conn, _t, raw in reader.messages():
            if conn.topic not in seen:
                seen[conn.topic] = (conn.msgtype, reader.deserialize(raw, conn.msgtype))
    assert {t.name: t.type for t in contract.TOPICS if not t.hardware} == {k: v[0] for k, v in seen.items()}
    cmd = seen["/field/command"][1]
    assert cmd.magnitude == pytest.approx(3e-3) and cmd.frequency == pytest.approx(1e3) and cmd.enabled
    assert np.linalg.norm([cmd.axis.x, cmd.axis.y, cmd.axis.z]) == pytest.approx(1.0)


def test_ros_run_equals_batch_run_walker_for_walker(run, flow):
    """Episode e of the ROS run is walker e of a batch run with the same seed: same trajectory."""
    values, summary, path = run
    poses: dict[int, list[np.ndarray]] = {}
    episode, last = -1, None
    for m in read_ros2_messages(str(path), topics=["/abf/pose", "/abf/episode"]):
        if m.channel.topic == "/abf/episode":
            if m.ros_msg.outcome == "started":
                episode = m.ros_msg.episode
            continue
        p, t = m.ros_msg.pose.position, (m.ros_msg.header.stamp.sec, m.ros_msg.header.stamp.nanosec)
        if t != last:  # a pose re-sent for a lost answer is the same state again
            poses.setdefault(episode, []).append(np.array([p.x, p.y, p.z]) / 1e-6)
        last = t
    params = build(SimConfig, values).sde
    policy = load_policy("greedy", flow)
    batch = SDEWorld(flow, params, num_walkers=2, seed=values["seed"])
    x = batch.reset()
    trajectory = [x.copy()]
    while not batch.done.all():
        x = batch.step(policy(x)).position
        trajectory.append(x.copy())
    trajectory = np.array(trajectory)
    for e, ros in poses.items():
        ros = np.array(ros)
        n = summary["outcomes"][e]["steps"]
        assert len(ros) >= n
        np.testing.assert_allclose(ros[:n], trajectory[:n, e], atol=1e-3)
