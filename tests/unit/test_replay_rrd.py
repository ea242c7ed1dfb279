"""abf-replay: a real recording becomes an .rrd whose entities and rows match it, even when the file is cut."""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import subprocess
import threading
import time
from collections import Counter
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from abf_app.replay.cli import BIND, main, viewer_command
from abf_app.replay.mesh import vessel_mesh
from abf_app.replay.scene import ENTITIES, TIMELINE, write_rrd
from abf_ros.recording.reader import SPEED_WINDOW_STEPS, read_recording
from msgs_schema import contract


@pytest.fixture(scope="module")
def world(toy_world):
    return toy_world


@pytest.fixture(scope="module")
def recording(toy_recording) -> Path:
    return toy_recording


def temporal_rows(rrd: Path) -> tuple[Counter, set[str], dict[str, set[str]]]:
    """Rows per entity of the recording store (static rows left out), static entities, timelines per entity."""
    reader = RrdReader(rrd)
    rows: Counter = Counter()
    static: set[str] = set()
    timelines: dict[str, set[str]] = {}
    for chunk in reader.stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] += chunk.num_rows
            timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, static, timelines


def test_rrd_entities_and_rows_match_the_recording(recording, world, tmp_path):
    rec = read_recording(recording)
    assert rec.complete and rec.counts[contract.POSE.name] > 100
    out = write_rrd(rec, tmp_path / "run.rrd", world)
    rows, static, timelines = temporal_rows(out)
    n_pose = len(rec.pose_t)  # re-sent poses once
    # Rerun's own import keeps every message under its topic
    for topic in contract.TOPICS:
        assert rows[topic.name] == rec.counts.get(topic.name, 0), topic.name
    # ours: one row per message they come from
    for key in ("abf", "trajectory", "distance"):
        assert rows[ENTITIES[key]] == n_pose, key
    assert rows[ENTITIES["speed"]] == n_pose - 1
    assert rows[ENTITIES["speed_window"]] == n_pose - SPEED_WINDOW_STEPS
    assert rows[ENTITIES["direction"]] == rec.counts[contract.DIRECTION.name]
    assert rows[ENTITIES["field"]] == rows[ENTITIES["field_plot"]] == rec.counts[contract.FIELD_SAMPLE.name]
    assert rows[ENTITIES["target"]] == rec.counts[contract.TARGET.name]
    assert rows[ENTITIES["outcome"]] == rec.counts[contract.EPISODE.name] + len(rec.coil_states)
    assert rows[ENTITIES["currents"]] == rec.counts[contract.COILS.name] and rec.coil_names
    assert {ENTITIES["vessel"], ENTITIES["info"]} <= static
    assert TIMELINE in timelines[ENTITIES["abf"]]
    assert RrdReader(out).blueprints(), "the layout travels with the file"


def test_rrd_timeline_is_simulation_time(recording, world, tmp_path):
    rec = read_recording(recording)
    out = write_rrd(rec, tmp_path / "run.rrd", world, native_import=False)
    stamps = []
    for chunk in RrdReader(out).stream():
        if chunk.entity_path == ENTITIES["abf"] and not chunk.is_static:
            stamps += chunk.to_record_batch().column(TIMELINE).cast("int64").to_pylist()
    np.testing.assert_allclose(np.sort(stamps) * 1e-9, rec.pose_t, atol=1e-9)
    rows, _, _ = temporal_rows(out)
    assert contract.POSE.name not in rows, "--no-raw leaves Rerun's import out"


@pytest.mark.parametrize("fraction", [0.02, 0.45, 0.8])
def test_a_file_cut_short_still_replays_and_says_so(recording, world, tmp_path, fraction):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    rec = read_recording(cut)
    full = read_recording(recording)
    assert not rec.complete and rec.cut_reason
    assert rec.counts.get(contract.POSE.name, 0) < full.counts[contract.POSE.name]
    assert rec.config["geometry"] == "toy-bifurcation", "metadata at the head of the file survives the cut"
    np.testing.assert_array_equal(rec.position, full.position[: len(rec.position)])
    out = write_rrd(rec, tmp_path / "cut.rrd", world)
    rows, _, _ = temporal_rows(out)
    assert rows[ENTITIES["abf"]] == rec.counts.get(contract.POSE.name, 0)
    # the episode events and coil-state changes read, and the cut-short line
    assert rows[ENTITIES["outcome"]] == rec.counts.get(contract.EPISODE.name, 0) + len(rec.coil_states) + 1
    texts = []
    for chunk in RrdReader(out).stream():
        if chunk.entity_path == ENTITIES["outcome"] and not chunk.is_static:
            texts += [t[0] for t in chunk.to_record_batch().column("TextLog:text").to_pylist()]
    assert any("cut short" in t for t in texts)


def test_the_cli_writes_an_rrd_and_reports_bad_input(recording, tmp_path, capsys):
    out = tmp_path / "cli.rrd"
    assert main([str(recording), "--save", str(out)]) == 0
    assert out.is_file() and RrdReader(out).recordings()
    assert "reached" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.mcap"), "--save", str(out)]) == 2
    assert "no recording at" in capsys.readouterr().err
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    assert main([str(garbage), "--save", str(out)]) == 2


def test_without_a_file_it_replays_the_newest_finished_run_and_names_it(recording, tmp_path, monkeypatch,
                                                                        capsys):
    folder = tmp_path / "recordings"
    folder.mkdir()
    shutil.copyfile(recording, folder / "finished.mcap")
    (folder / "zz-cut.mcap").write_bytes(recording.read_bytes()[:4000])  # newer, and cut short
    monkeypatch.chdir(tmp_path)
    assert main(["--save", str(tmp_path / "n.rrd"), "--no-world", "--no-raw"]) == 0
    err = capsys.readouterr().err
    assert "skipped recordings/zz-cut.mcap: unfinished" in err
    assert "replaying the newest finished recording, recordings/finished.mcap" in err


def test_a_recording_is_dated_by_the_wall_clock(recording):
    run = read_recording(recording).metadata["run"]
    dated = datetime.fromisoformat(run["start_time"])
    assert dated.utcoffset() == timedelta(0)
    assert abs(dated.timestamp() - run["start_time_ns"] / 1e9) < 1e-3
    assert dated.year >= 2024, "a wall-clock date, not the simulation clock's (which starts at the epoch)"


def test_camera_frames_of_a_hardware_run_show_beside_the_3d_view(recording, tmp_path):
    """Frames recorded on /camera/image reach the .rrd as images and get a 2D view; a simulated run has none."""
    from rclpy.serialization import serialize_message

    from abf_app.replay.scene import blueprint, scales_for
    from abf_ros.recording.mcap_ros2 import McapRecorder
    from abf_ros.ros import convert, convert_hil

    path = tmp_path / "hil.mcap"
    rec_file = McapRecorder(path)
    rec_file.add_channel(contract.POSE.name, contract.POSE.type)
    rec_file.add_channel(contract.CAMERA.name, contract.CAMERA.type)
    for k in range(5):
        t = (k + 1) * 100_000_000
        rec_file.write(contract.POSE.name, serialize_message(convert.pose_msg(
            np.array([k * 1e-6, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]), t)), t)
        rec_file.write(contract.CAMERA.name, serialize_message(convert_hil.image_msg(
            np.full((20, 30), 40 * k, dtype=np.uint8), t)), t)
    rec_file.close()
    rec = read_recording(path)
    image_rows = sum(chunk.num_rows for chunk in RrdReader(write_rrd(rec, tmp_path / "hil.rrd", None)).stream()
                     if chunk.entity_path == contract.CAMERA.name and not chunk.is_static
                     and "DepthImage:buffer" in chunk.to_record_batch().schema.names)
    assert image_rows == 5

    def views(rec) -> list[tuple[str, str | None]]:
        right = blueprint(rec, scales_for(rec, None)).root_container.contents[1]
        return [(type(v).__name__, getattr(v, "origin", None)) for v in right.contents]

    assert views(rec)[0] == ("Spatial2DView", contract.CAMERA.name)
    assert "Spatial2DView" not in [kind for kind, _ in views(read_recording(recording))]


def test_the_viewer_listens_on_loopback_only(tmp_path):
    cmd = viewer_command(tmp_path / "x.rrd")
    assert cmd[cmd.index("--bind") + 1] == BIND == "127.0.0.1"
    assert shutil.which(cmd[0]) or Path(cmd[0]).is_file()


def test_vessel_mesh_is_the_wall_in_metres_with_outward_normals(world, tmp_path, monkeypatch):
    monkeypatch.setenv("ABF_ROS_CACHE", str(tmp_path))
    mesh = vessel_mesh(world)
    x_sim = mesh.vertices / 1e-6
    assert np.all(x_sim >= world.grid.lower - 1e-3) and np.all(x_sim <= world.grid.upper + 1e-3)
    assert np.abs(world.sdf_at(x_sim)).max() < 0.5 * world.grid.spacing
    assert np.mean(world.sdf_at(x_sim + 0.5 * mesh.normals) > 0) > 0.95
    assert list(tmp_path.rglob("*.npz")), "the mesh is cached"
    again = vessel_mesh(world)
    np.testing.assert_array_equal(again.triangles, mesh.triangles)


def test_without_a_display_the_viewer_is_not_started_and_the_replay_is_kept(recording, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert main([str(recording)]) == 2
    err = capsys.readouterr().err
    kept = Path(err.split("the replay is at ")[1].split(";")[0])
    assert kept.is_file() and RrdReader(kept).recordings()
    assert "--bind 127.0.0.1" in err


def test_the_real_viewer_listens_on_loopback(recording, world, tmp_path):
    """Start the viewer abf-replay would start (headless) and read where its gRPC server listens."""
    rrd = write_rrd(read_recording(recording), tmp_path / "v.rrd", world, native_import=False)
    proc = subprocess.Popen([*viewer_command(rrd), "--headless"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "RUST_LOG": "info", "NO_COLOR": "1"},
                            start_new_session=True)  # .venv/bin/rerun is a wrapper: end its whole group
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    address = None
    deadline = time.monotonic() + 30
    try:
        while address is None and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                if proc.poll() is not None:
                    break
                continue
            m = re.search(r"Listening for gRPC connections on (\S+?)[.]?\s", line)
            address = m.group(1) if m else None
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    if address is None:
        pytest.skip("the Rerun viewer could not start its server on this machine")
    assert address.startswith("127.0.0.1:"), address


def test_red_cells_of_a_dpd_run_replay_as_meshes(recording, tmp_path, capsys):
    from sim_node.worlds.dpd.membrane_frames import write_frame
    from sim_node.worlds.dpd.rbc_mesh import rbc_mesh

    mesh = rbc_mesh(42)
    cells = np.stack([mesh.vertices, mesh.vertices + 8.0]) * 1e-6  # two cells, metres
    for k, t in enumerate((0.001, 0.002, 0.003)):
        write_frame(tmp_path / "cells", 0, t, cells + 1e-7 * k, mesh.triangles)
    out = tmp_path / "blood.rrd"
    assert main([str(recording), "--save", str(out), "--no-raw", "--membranes", str(tmp_path / "cells")]) == 0
    rows, _, timelines = temporal_rows(out)
    assert rows[ENTITIES["membranes"]] == 3 and TIMELINE in timelines[ENTITIES["membranes"]]
    (tmp_path / "empty").mkdir()
    assert main([str(recording), "--save", str(out), "--membranes", str(tmp_path / "empty")]) == 2
    assert "no membranes_*.npz" in capsys.readouterr().err
