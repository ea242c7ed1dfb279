"""Replaying files the recorder never closed (a killed run) and recordings whose world is unavailable.

The files are made from the golden toy recording (tests/data), rewritten into a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from abf_app.replay.cli import main
from abf_app.replay.scene import ENTITIES, write_rrd
from abf_ros.recording.mcap_ros2 import McapRecorder
from abf_ros.recording.reader import read_recording
from msgs_schema import contract
from tests.unit.test_replay_rrd import temporal_rows


@pytest.fixture(scope="module")
def recording(toy_recording) -> Path:
    return toy_recording


def rerecord(source: Path, dest: Path, config: dict, max_messages: int | None = None, close: bool = True) -> int:
    """Copy ``source``'s messages into a new McapRecorder file with another config; returns messages written."""
    with open(source, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        rec = McapRecorder(dest, {"run": meta["run"], "config": {**meta["config"], **config}}, chunk_size=4096)
        n = 0
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if max_messages is not None and n >= max_messages:
                break
            rec.add_channel(channel.topic, schema.name)
            rec.write(channel.topic, message.data, message.log_time)
            n += 1
    if close:
        rec.close()
    return n  # an unclosed recorder is what SIGKILL leaves: finished chunks on disk, no summary


def test_a_never_closed_recording_replays_up_to_its_last_chunk(recording, tmp_path):
    killed = tmp_path / "killed.mcap"
    written = rerecord(recording, killed, {}, max_messages=1500, close=False)
    rec = read_recording(killed)
    assert not rec.complete
    got = sum(rec.counts.values())
    assert 0 < got <= written, "the open chunk is lost, the finished ones are read"
    out = tmp_path / "killed.rrd"
    assert main([str(killed), "--save", str(out)]) == 0
    rows, _, _ = temporal_rows(out)
    assert rows[ENTITIES["abf"]] == rec.counts[contract.POSE.name]
    assert rows[contract.POSE.name] == rec.counts[contract.POSE.name], "Rerun's own recovery agrees with ours"


def test_a_recording_whose_world_is_unavailable_replays_without_vessels(recording, tmp_path, capsys):
    odd = tmp_path / "odd.mcap"
    rerecord(recording, odd, {"geometry": str(tmp_path / "no-such-world.npz")})
    out = tmp_path / "odd.rrd"
    assert main([str(odd), "--save", str(out)]) == 0
    assert "replaying without the vessel surface" in capsys.readouterr().err
    rows, static, _ = temporal_rows(out)
    assert ENTITIES["vessel"] not in static
    assert rows[ENTITIES["abf"]] == read_recording(odd).counts[contract.POSE.name]


def test_an_explicit_world_that_does_not_exist_is_an_error(recording, tmp_path, capsys):
    assert main([str(recording), "--save", str(tmp_path / "x.rrd"), "--geometry", "no-such-world"]) == 2
    assert "no-such-world" in capsys.readouterr().err


def test_no_world_at_all_still_frames_the_trajectory(recording, tmp_path):
    rec = read_recording(recording)
    out = write_rrd(rec, tmp_path / "bare.rrd", world=None, native_import=False)
    rows, static, _ = temporal_rows(out)
    assert rows[ENTITIES["trajectory"]] == rec.counts[contract.POSE.name]
    assert ENTITIES["vessel"] not in static


def test_a_rosbag2_folder_with_one_mcap_is_read(recording, tmp_path):
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "bag_0.mcap").write_bytes(recording.read_bytes())
    assert read_recording(bag).counts == read_recording(recording).counts
