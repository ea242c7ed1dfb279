"""abf-run --live: a Rerun client receives the run, a Foxglove WebSocket client sees the channels and messages, and
the vessel and ABF markers and the ABF's frame (/tf) are on the ROS graph; everything on 127.0.0.1 and ephemeral
ports.

The Rerun client is a `rerun --save` process (a gRPC server on 127.0.0.1 that writes what it is sent to an .rrd
file), given to abf-run with --live.rerun-url; the Foxglove client speaks the Foxglove WebSocket protocol v1
(foxglove.sdk.v1) over the `websockets` package; the ROS client is a node of this process on the run's domain.
The run is free-running at a fiftieth of real time (about 3 s of wall clock for the toy episode), so all three can
connect while it lasts.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from abf_app.live import free_port
from abf_app.replay.cli import BIND, viewer_command

ROOT = Path(__file__).resolve().parents[2]
#: foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol v1 under this name (earlier: foxglove.websocket.v1).
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _listening(port: int) -> bool:
    try:
        socket.create_connection((BIND, port), timeout=0.2).close()
        return True
    except OSError:
        return False


def _wait(cond, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


class FoxgloveClient:
    """Subscribes to every channel the server advertises and counts the messages per topic."""

    def __init__(self, port: int) -> None:
        self.ws = connect(f"ws://{BIND}:{port}", subprotocols=SUBPROTOCOLS, open_timeout=5)
        self.channels: dict[int, dict] = {}
        self.topic_of: dict[int, str] = {}
        self.messages: dict[str, list[bytes]] = {}
        self.closed = False

    def poll(self, timeout_s: float) -> None:
        if self.closed:
            return
        try:
            frame = self.ws.recv(timeout=timeout_s)
        except TimeoutError:
            return
        except ConnectionClosed:  # the run ended and its server with it
            self.closed = True
            return
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "advertise":
                new = [c for c in op["channels"] if c["id"] not in self.channels]
                for c in new:
                    self.channels[c["id"]] = c
                    self.topic_of[c["id"]] = c["topic"]  # subscription id = channel id
                if new:
                    self.ws.send(json.dumps({"op": "subscribe",
                                             "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in new]}))
        elif frame[0] == 0x01:  # MessageData: opcode, uint32 subscription id, uint64 log time, payload
            sub, _ = struct.unpack_from("<IQ", frame, 1)
            self.messages.setdefault(self.topic_of[sub], []).append(bytes(frame[13:]))


@pytest.fixture
def rerun_client(tmp_path):
    port = free_port()
    rrd = tmp_path / "live.rrd"
    proc = subprocess.Popen([*viewer_command(None, str(port)), "--save", str(rrd)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait(lambda: _listening(port), 15.0), "the rerun --save client did not listen"
        yield f"rerun+http://{BIND}:{port}/proxy", rrd
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)


@pytest.fixture
def ros():
    from tests.ros_helpers import RosHarness

    h = RosHarness()
    yield h
    h.close()


@pytest.mark.parametrize("processes", [False, True], ids=["in-process", "processes"])
def test_live_run_reaches_rerun_foxglove_and_ros(rerun_client, ros, processes):
    import rclpy
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import Marker, MarkerArray

    from abf_app.replay.mesh import vessel_mesh
    from abf_ros.geometry.catalog import get_world
    from abf_ros.ros import convert
    from abf_ros.ros.qos import subscriber_profile
    from msgs_schema import contract

    url, rrd = rerun_client
    fox_port = free_port()
    heard: dict[str, list] = {"vessel": [], "abf": [], "tf": []}
    node = ros.add(rclpy.create_node("live_probe", context=ros.context))
    node.create_subscription(MarkerArray, contract.VESSEL_MARKER.name, heard["vessel"].append,
                             subscriber_profile(contract.VESSEL_MARKER.qos))
    node.create_subscription(Marker, contract.ABF_MARKER.name, heard["abf"].append,
                             subscriber_profile(contract.ABF_MARKER.qos))
    node.create_subscription(TFMessage, contract.TF.name, heard["tf"].append, subscriber_profile(contract.TF.qos))
    run = subprocess.Popen(
        [sys.executable, "-m", "abf_app.launch", "--geometry", "toy-bifurcation", "--policy", "greedy", "--no-record",
         "--mode", "free", "--real-time-factor", "0.02", "--quiet", "--live", "--live.rerun-url", url,
         "--live.foxglove-port", str(fox_port), *(["--processes"] if processes else [])],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    fox = None
    try:
        deadline = time.monotonic() + 240
        while run.poll() is None and time.monotonic() < deadline:
            if fox is None and _listening(fox_port):
                fox = FoxgloveClient(fox_port)
            if fox is not None:
                fox.poll(0.02)
            ros.executor.spin_once(timeout_sec=0.02)
        out, err = run.communicate(timeout=60)
        for _ in range(20):  # what is still in flight
            ros.executor.spin_once(timeout_sec=0.01)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == 0, err[-3000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["error"] is None and summary["outcomes"][0]["outcome"] == "reached"
    assert "Foxglove at ws://127.0.0.1:" in err and "Rerun at rerun+http://127.0.0.1:" in err

    # Foxglove: the advertised channels, and messages on the scene and the ABF's frame.
    assert fox is not None, "the Foxglove server never listened"
    topics = {c["topic"]: c["schemaName"] for c in fox.channels.values()}
    assert topics == {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms",
                      "/abf/pose": "foxglove.PoseInFrame", "/abf/episode": "foxglove.Log"}
    assert fox.messages.get("/tf") and fox.messages.get("/scene"), sorted(fox.messages)
    assert b"capillary" in fox.messages["/tf"][-1] and b"abf" in fox.messages["/tf"][-1]
    assert any(b"model/gltf-binary" in m for m in fox.messages["/scene"]), "the vessel model reached Foxglove"

    # ROS: the latched vessel marker (the vessel surface as a triangle list) and the ABF marker.
    mesh = vessel_mesh(get_world("toy-bifurcation", progress=False))
    assert heard["vessel"], "no /vessel/marker"
    vessel = heard["vessel"][0].markers[0]
    assert vessel.type == Marker.TRIANGLE_LIST and vessel.header.frame_id == contract.WORLD_FRAME
    assert len(vessel.points) == 3 * len(mesh.triangles)
    assert heard["abf"], "no /abf/marker"
    abf = heard["abf"][-1]
    p = np.array([abf.pose.position.x, abf.pose.position.y, abf.pose.position.z])
    assert abf.header.frame_id == contract.WORLD_FRAME
    assert np.all(p >= mesh.vertices.min(axis=0) - 1e-6) and np.all(p <= mesh.vertices.max(axis=0) + 1e-6), p
    # ... and the ABF's frame on /tf, as tf2 listeners and RViz hear it: capillary -> abf at the marker's pose.
    assert heard["tf"], "no /tf"
    frames = {(t.header.frame_id, t.child_frame_id) for m in heard["tf"] for t in m.transforms}
    assert frames == {("capillary", "abf")}, frames
    drawn = {convert.time_ns(m.header.stamp): m.pose for m in heard["abf"]}
    same = [(t.transform, drawn[convert.time_ns(t.header.stamp)]) for m in heard["tf"] for t in m.transforms
            if convert.time_ns(t.header.stamp) in drawn]
    assert same, "no /tf stamped like an ABF marker"
    for transform, pose in same:
        assert (transform.translation.x, transform.translation.y, transform.translation.z) == (
            pose.position.x, pose.position.y, pose.position.z)
        assert (transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w) == (
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w)

    # Rerun: the replay's entities, one ABF row per pose heard.
    assert _wait(lambda: rrd.is_file() and rrd.stat().st_size > 0, 10.0)
    time.sleep(1.0)  # the client writes what it received
    rows: dict[tuple[str, bool], int] = {}
    from rerun.chunk import RrdReader

    for chunk in RrdReader(rrd).stream():
        key = (chunk.entity_path, chunk.is_static)
        rows[key] = rows.get(key, 0) + chunk.num_rows
    assert rows.get(("/world/vessel", True)) == 1
    steps = summary["outcomes"][0]["steps"]
    for entity in ("/world/abf", "/world/trajectory", "/plots/distance/to_target"):
        assert rows.get((entity, False), 0) >= steps, (entity, rows)
    assert rows.get(("/outcome", False), 0) == 2  # started, reached


def _abf_run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "abf_app.launch", "--geometry", "toy-bifurcation", "--policy",
                           "greedy", "--no-record", *args], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                          capture_output=True, text=True, timeout=300)


def test_a_live_view_that_cannot_start_ends_in_one_line(rerun_client):
    url, _ = rerun_client
    with socket.socket() as busy:
        busy.bind((BIND, 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = _abf_run("--live", "--live.rerun-url", url, "--live.foxglove-port", str(port))
    assert out.returncode == 2, out.stderr[-2000:]
    assert f"the Foxglove server could not listen on 127.0.0.1:{port}" in out.stderr
    assert "Traceback" not in out.stderr
    out = _abf_run("--live", "--hil", "emulated")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--live='with --hil' is not allowed" in out.stderr, out.stderr


def _listen_addresses(port: int) -> set[str]:
    """The local IPv4/IPv6 addresses (hex, as /proc/net/tcp* has them) with a socket listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, hex_port = local.split(":")
                if state == "0A" and int(hex_port, 16) == port:
                    found.add(addr)
    return found


def test_without_a_display_the_live_viewer_is_a_loopback_grpc_server_we_stop(monkeypatch):
    from abf_app.live import start_viewer, stop_viewer

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    port = free_port()
    proc, url, headless = start_viewer(port)
    try:
        assert headless and url == f"rerun+http://127.0.0.1:{port}/proxy" and "--serve-grpc" in proc.args
        assert _listen_addresses(port) == {"0100007F"}, "listening on 127.0.0.1 only"
    finally:
        stop_viewer(proc)
    # the launcher is gone when stop_viewer returns; the binary, signalled with it, closes its port 3-15 ms later
    stopped = _wait(lambda: not _listen_addresses(port), 5.0)
    assert stopped, "the viewer's server (the rerun binary, a child of its launcher) stopped"
