"""MCAP recordings as rosbag2 writes them, readable by independent readers, and readable after a crash."""

from __future__ import annotations

import struct

import pytest
from mcap.reader import make_reader
from rclpy.serialization import serialize_message  # serialisation only: no node, no context

from abf_ros.errors import RecordingError
from abf_ros.recording.mcap_ros2 import McapRecorder, iter_recovered, recording_path, ros2msg_schema


def test_schema_lists_dependencies_depth_first_once():
    text = ros2msg_schema("geometry_msgs/PoseStamped")
    assert text.startswith("# A Pose with reference coordinate frame and timestamp")
    deps = [ln[5:] for ln in text.splitlines() if ln.startswith("MSG: ")]
    assert deps == ["std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose", "geometry_msgs/Point",
                    "geometry_msgs/Quaternion"]
    assert all(line == "=" * 80 for line in text.splitlines() if line.startswith("===="))


def test_custom_type_schema_comes_from_the_built_package():
    text = ros2msg_schema("abf_interfaces/msg/RotatingField")
    assert "float64 frequency" in text and "MSG: geometry_msgs/Vector3" in text


def test_unknown_type_is_a_clear_error():
    with pytest.raises(RecordingError, match="no_such_pkg/Thing"):
        ros2msg_schema("no_such_pkg/Thing")


def _pose_bytes(i: int) -> bytes:
    from geometry_msgs.msg import PoseStamped

    m = PoseStamped()
    m.header.stamp.sec = i
    m.pose.position.x = float(i)
    return serialize_message(m)


def test_writer_then_reader_round_trip(tmp_path):
    rec = McapRecorder(tmp_path / "a.mcap", {"config": {"seed": 3, "name": "x"}})
    rec.add_channel("/abf/pose", "geometry_msgs/msg/PoseStamped")
    for i in range(100):
        rec.write("/abf/pose", _pose_bytes(i), i * 1000)
    rec.close({"outcome": {"reached": 1}})
    with open(tmp_path / "a.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == 100
        schema = next(iter(reader.get_summary().schemas.values()))
        assert schema.name == "geometry_msgs/msg/PoseStamped" and schema.encoding == "ros2msg"
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["config"] == {"seed": "3", "name": "x"} and meta["outcome"] == {"reached": "1"}


def test_cut_file_is_recovered_up_to_its_last_chunk(tmp_path):
    rec = McapRecorder(tmp_path / "b.mcap", chunk_size=2048)
    rec.add_channel("/abf/pose", "geometry_msgs/msg/PoseStamped")
    for i in range(2000):
        rec.write("/abf/pose", _pose_bytes(i), i)
    size_before_close = (tmp_path / "b.mcap").stat().st_size  # flushed chunks are already on disk
    rec.close()
    data = (tmp_path / "b.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: size_before_close // 2 + 7])  # mid-chunk, no summary
    got = [m.log_time for _s, _c, m in iter_recovered(tmp_path / "cut.mcap")]
    assert 100 < len(got) < 2000 and got == list(range(len(got)))


def test_recording_names_are_safe_and_unique(tmp_path):
    a = recording_path(tmp_path, "sde", "policy_node/data/retina vracer.pt", when=0)
    a.write_bytes(b"")
    b = recording_path(tmp_path, "sde", "policy_node/data/retina vracer.pt", when=0)
    assert a.name.endswith("_sde_retina-vracer.mcap") and a != b


def test_a_cut_recording_is_closed_as_aborted_with_every_message_it_held(tmp_path):
    from abf_ros.recording.mcap_ros2 import close_as_aborted

    path = tmp_path / "cut.mcap"
    rec = McapRecorder(path, {"run": {"world": "sde"}}, chunk_size=256)
    rec.add_channel("/clock", "rosgraph_msgs/msg/Clock")
    for k in range(200):
        rec.write("/clock", b"\x00\x01\x00\x00" + struct.pack("<iI", 0, k), k)
    kept = len(list(iter_recovered(path)))  # what a killed recorder left: up to its last complete chunk
    assert 0 < kept < 200
    close_as_aborted(path, "abf-record exited first (code -9)")
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # closed properly now
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        logs = [m.log_time for _s, _c, m in reader.iter_messages()]
    assert logs == list(range(kept))
    assert meta["run"]["world"] == "sde"
    assert meta["outcome"] == {"status": "aborted", "reason": "abf-record exited first (code -9)"}


def _run_file(path, status: str | None, poses: int, close: bool = True) -> None:
    rec = McapRecorder(path, {"run": {"world": "sde"}})
    rec.add_channel("/abf/pose", "geometry_msgs/msg/PoseStamped")
    for i in range(poses):
        rec.write("/abf/pose", _pose_bytes(i), i)
    if close:
        rec.close({"outcome": {"status": status}} if status else None)


def test_the_newest_pick_skips_unfinished_aborted_and_empty_runs_and_says_so(tmp_path):
    import os

    from abf_ros.recording.reader import newest_recording

    for age, (name, status, poses, close) in enumerate([("empty", "completed", 0, True), ("open", None, 5, False),
                                                        ("aborted", "aborted", 5, True), ("good", "completed", 5, True),
                                                        ("older", "completed", 5, True)]):
        _run_file(tmp_path / f"{name}.mcap", status, poses, close)
        os.utime(tmp_path / f"{name}.mcap", (1e9 - age, 1e9 - age))
    path, skipped = newest_recording(tmp_path)
    assert path == tmp_path / "good.mcap"
    assert [line.split(": ", 1)[1] for line in skipped] == [
        "empty (no pose)", "unfinished (no summary: still being written, or cut short)", "status aborted"]
    assert newest_recording(tmp_path / "none") == (None, [])
