"""abf-run --live: the run as it happens, in Rerun (the replay's scene) and on a Foxglove WebSocket server.

The Rerun side draws with abf_app.replay.scene (the same entities, colours, scales and layout as abf-replay, on
the simulation-time timeline), fed in batches: ``LiveView`` buffers what ``abf_ros.ros.live_node`` hears, and a
thread of its own draws the buffer at most ``rate_hz`` times a second, so that the loop's thread only appends
(drawing there cost 8-13 ms a batch, 15-20% of a lockstep run). The viewer is started as
``rerun --bind 127.0.0.1`` (without a display: its gRPC server, for a viewer that connects later), or a running
one is given by URL. The Foxglove side is a
foxglove-sdk WebSocket server on 127.0.0.1: the vessel as a glTF model and the ABF as an ellipsoid locked to
the ``abf`` frame on /scene, that frame as a FrameTransform (capillary -> abf) on /tf, the pose on /abf/pose and
episode events on /abf/episode, stamped with the wall clock (a live view shows real dates). Everything listens
on loopback only.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

import foxglove
import numpy as np
import rerun as rr
from foxglove import messages as fm
from foxglove.channels import FrameTransformsChannel, LogChannel, PoseInFrameChannel, SceneUpdateChannel

from abf_app.live_config import LiveConfig
from abf_app.replay import scene
from abf_app.replay.cli import BIND, viewer_command
from abf_app.replay.mesh import VesselMesh
from abf_ros.errors import AbfError
from abf_ros.units import run_time_s
from msgs_schema.contract import BODY_FRAME, WORLD_FRAME

#: How long a viewer we started may take to listen.
VIEWER_START_S = 15.0
#: The identity rotation, quaternion xyzw.
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
TOPICS = {"scene": "/scene", "tf": "/tf", "pose": "/abf/pose", "episode": "/abf/episode"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind((BIND, 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = VIEWER_START_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AbfError(f"the Rerun viewer exited with code {proc.returncode} before listening on {BIND}:{port}")
        try:
            socket.create_connection((BIND, port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AbfError(f"the Rerun viewer did not listen on {BIND}:{port} within {timeout_s:g} s")


def start_viewer(port: int) -> tuple[subprocess.Popen, str, bool]:
    """(process, gRPC URL, headless): a Rerun viewer on 127.0.0.1:port, or without a display its gRPC server only
    (it buffers the stream for a viewer started later)."""
    headless = sys.platform.startswith("linux") and not _has_display()
    proc = subprocess.Popen(viewer_command(None, str(port), serve_only=headless), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_listening(port, proc)
    except AbfError:
        stop_viewer(proc)
        raise
    return proc, f"rerun+http://{BIND}:{port}/proxy", headless


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def stop_viewer(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """SIGTERM to the viewer's process group (the `rerun` launcher and the binary it starts), then SIGKILL."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
            proc.wait(timeout=timeout_s)
            return
        except ProcessLookupError:
            return
        except subprocess.TimeoutExpired:
            continue


def _vector(v: np.ndarray) -> fm.Vector3:
    return fm.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(q: np.ndarray) -> fm.Quaternion:
    return fm.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose(position: np.ndarray, q: np.ndarray) -> fm.Pose:
    return fm.Pose(position=_vector(position), orientation=_quaternion(q))


def vessel_glb(mesh: VesselMesh) -> bytes:
    """The vessel surface as a binary glTF (Foxglove draws ModelPrimitive data of type model/gltf-binary)."""
    import trimesh

    return trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.triangles, vertex_normals=mesh.normals,
                           process=False).export(file_type="glb")


@dataclass
class _Batch:
    """What arrived since the last flush (stamps in s)."""

    pose_t: list[float] = field(default_factory=list)
    position: list[np.ndarray] = field(default_factory=list)
    orientation: list[np.ndarray] = field(default_factory=list)
    episode: list[int] = field(default_factory=list)
    direction_t: list[float] = field(default_factory=list)
    direction: list[np.ndarray] = field(default_factory=list)
    field_t: list[float] = field(default_factory=list)
    field_b: list[np.ndarray] = field(default_factory=list)
    target_t: list[float] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)


class LiveView:
    """A ``LiveSink``: buffers the loop's samples; flush() hands the batch to a drawing thread (Rerun and Foxglove),
    so the loop's thread pays only for the appends (measured: about 60 us per control step)."""

    def __init__(self, stream: rr.RecordingStream, server, context: foxglove.Context, scales: scene.SceneScales,
                 target_radius_m: float, vessel: bytes | None, clock_origin_s: int = 0) -> None:
        self.stream, self.server, self.scales, self.target_radius_m = stream, server, scales, target_radius_m
        self.clock_origin_s = clock_origin_s
        """The run's clock origin: drawn at stamp less it, as its recording's replay is (``run_time_s``)."""
        self.vessel = vessel
        self.context = context  # foxglove closes a context's channels when the context is collected
        self.channels = {"scene": SceneUpdateChannel(TOPICS["scene"], context=context),
                         "tf": FrameTransformsChannel(TOPICS["tf"], context=context),
                         "pose": PoseInFrameChannel(TOPICS["pose"], context=context),
                         "episode": LogChannel(TOPICS["episode"], context=context)}
        self.batch = _Batch()
        self.episode_index = 0
        self.target_t: list[float] = []
        self.targets: list[np.ndarray] = []
        self.last_pose: tuple[float, np.ndarray, int] | None = None
        """(stamp s, position, episode) of the last pose drawn: the next batch's trajectory starts there."""
        self.queue: queue.Queue[_Batch | None] = queue.Queue()
        self.drawer = threading.Thread(target=self._draw_queued, name="live-view", daemon=True)
        self.drawer.start()

    # LiveSink, called on the loop's thread
    def pose(self, t_ns: int, position: np.ndarray, quaternion: np.ndarray) -> None:
        b = self.batch
        b.pose_t.append(run_time_s(t_ns, self.clock_origin_s))
        b.position.append(position)
        b.orientation.append(quaternion)
        b.episode.append(self.episode_index)

    def target(self, t_ns: int, position: np.ndarray) -> None:
        self.batch.target_t.append(run_time_s(t_ns, self.clock_origin_s))
        self.batch.targets.append(position)

    def direction(self, t_ns: int, p: np.ndarray) -> None:
        self.batch.direction_t.append(run_time_s(t_ns, self.clock_origin_s))
        self.batch.direction.append(p)

    def field(self, t_ns: int, b: np.ndarray) -> None:
        self.batch.field_t.append(run_time_s(t_ns, self.clock_origin_s))
        self.batch.field_b.append(b)

    def episode(self, t_ns: int, event: dict) -> None:
        if event["outcome"] == "started":
            self.episode_index = event["episode"]
        self.batch.events.append({**event, "t": run_time_s(t_ns, self.clock_origin_s)})

    def flush(self) -> None:
        """Hand what arrived to the drawing thread."""
        b, self.batch = self.batch, _Batch()
        self.queue.put(b)

    # the drawing thread
    def _draw_queued(self) -> None:
        while (b := self.queue.get()) is not None:
            self.draw(b)

    def draw(self, b: _Batch) -> None:
        """Draw a batch: Rerun gets every sample, Foxglove the latest pose."""
        s = self.stream
        for t, position in zip(b.target_t, b.targets, strict=True):
            self.target_t.append(t)
            self.targets.append(position)
            scene.log_targets(s, np.array([t]), position[None, :], self.target_radius_m)
            self.channels["scene"].log(self._target_update())
        if b.pose_t:
            t, pos, quat, ep = (np.array(b.pose_t), np.array(b.position), np.array(b.orientation),
                                np.array(b.episode))
            before = None if self.last_pose is None else self.last_pose[1:]
            scene.log_poses(s, t, pos, quat, ep, self.scales, before=before)
            if self.targets:
                k = np.searchsorted(self.target_t, t, side="right") - 1
                ok = k >= 0
                if ok.any():
                    dist_um = np.linalg.norm(pos[ok] - np.array(self.targets)[k[ok]], axis=1) * 1e6
                    scene.log_series(s, "distance", t[ok], dist_um)
                    scene.log_series(s, "target_radius", t[ok], np.full(ok.sum(), self.target_radius_m * 1e6))
            self._foxglove_pose(pos[-1], quat[-1])
            pose_t, pose_pos = t, pos
            if self.last_pose is not None:  # arrows early in the batch start at the last pose drawn
                pose_t, pose_pos = np.r_[self.last_pose[0], t], np.vstack([self.last_pose[1], pos])
            self.last_pose = (float(t[-1]), pos[-1], int(ep[-1]))
        elif self.last_pose is not None:
            pose_t, pose_pos = np.array([self.last_pose[0]]), self.last_pose[1][None, :]
        else:
            pose_t, pose_pos = np.zeros(0), np.zeros((0, 3))
        scene.log_arrows(s, "direction", np.array(b.direction_t), np.array(b.direction).reshape(-1, 3), pose_t,
                         pose_pos, self.scales)
        if b.field_t:
            ft, fb = np.array(b.field_t), np.array(b.field_b)
            scene.log_arrows(s, "field", ft, fb, pose_t, pose_pos, self.scales)
            scene.log_series(s, "field_plot", ft, fb * 1e3)
        if b.events:
            lines = [scene.episode_line(e) for e in b.events]
            scene.log_texts(s, [e["t"] for e in b.events], [text for text, _ in lines], [level for _, level in lines])
            for e, (text, level) in zip(b.events, lines, strict=True):
                self.channels["episode"].log(fm.Log(
                    timestamp=fm.Timestamp.from_epoch_secs(time.time()), name="abf-run",
                    level=fm.LogLevel.Info if level == "INFO" else fm.LogLevel.Warning,
                    message=f"t = {e['t']:.6f} s (sim): {text}"))

    def _foxglove_pose(self, position: np.ndarray, q: np.ndarray) -> None:
        now = fm.Timestamp.from_epoch_secs(time.time())
        self.channels["tf"].log(fm.FrameTransforms(transforms=[fm.FrameTransform(
            timestamp=now, parent_frame_id=WORLD_FRAME, child_frame_id=BODY_FRAME, translation=_vector(position),
            rotation=_quaternion(q))]))
        self.channels["pose"].log(fm.PoseInFrame(timestamp=now, frame_id=WORLD_FRAME, pose=_pose(position, q)))

    def _static_scene(self) -> fm.SceneUpdate:
        """The vessel (in the capillary frame) and the ABF's ellipsoid (locked to the abf frame)."""
        now = fm.Timestamp.from_epoch_secs(time.time())
        size = abf_size_m(self.scales)
        entities = [fm.SceneEntity(timestamp=now, frame_id=BODY_FRAME, id="abf", frame_locked=True, spheres=[
            fm.SpherePrimitive(pose=_pose(np.zeros(3), IDENTITY),
                               size=_vector(size),
                               color=fm.Color(r=0.98, g=0.78, b=0.16, a=1.0))])]
        if self.vessel is not None:
            entities.append(fm.SceneEntity(timestamp=now, frame_id=WORLD_FRAME, id="vessel", models=[
                fm.ModelPrimitive(pose=_pose(np.zeros(3), IDENTITY), scale=fm.Vector3(x=1.0, y=1.0, z=1.0),
                color=fm.Color(r=0.8, g=0.35, b=0.35, a=0.3), override_color=True, media_type="model/gltf-binary",
                data=self.vessel)]))
        return fm.SceneUpdate(entities=entities)

    def _target_update(self) -> fm.SceneUpdate:
        now = fm.Timestamp.from_epoch_secs(time.time())
        d = 2.0 * self.target_radius_m
        return fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=now, frame_id=WORLD_FRAME, id="target", spheres=[
            fm.SpherePrimitive(pose=_pose(self.targets[-1], IDENTITY), size=fm.Vector3(x=d, y=d, z=d),
                               color=fm.Color(r=0.16, g=0.78, b=0.24, a=0.45))])])

    def on_subscribe(self, client, channel) -> None:
        """foxglove ServerListener: a client subscribing to /scene gets the static scene (and the target) again,
        as a late RViz gets a latched marker."""
        if channel.topic == TOPICS["scene"]:
            self.channels["scene"].log(self._static_scene())
            if self.targets:
                self.channels["scene"].log(self._target_update())

    def close(self) -> None:
        """Draw what is left, then disconnect from Rerun and stop the Foxglove server."""
        self.flush()
        self.queue.put(None)
        self.drawer.join()
        self.stream.flush()
        self.stream.disconnect()
        self.server.stop()


@dataclass
class Live:
    """A running live view: the sink, the servers' addresses, and the viewer we started (if any)."""

    view: LiveView
    rerun_url: str
    foxglove_url: str
    viewer: subprocess.Popen | None
    headless: bool

    def close(self) -> None:
        """Stop the Foxglove server and disconnect from Rerun; a viewer with a window stays open, a headless gRPC
        server of ours stops (the recording keeps the run: abf-replay)."""
        self.view.close()
        if self.viewer is not None and self.headless:
            stop_viewer(self.viewer)


def start_live(options: LiveConfig, scales: scene.SceneScales, target_radius_m: float, mesh: VesselMesh | None,
               info: str, clock_origin_s: int = 0) -> Live:
    """Start (or connect to) the Rerun viewer and the Foxglove server, and draw the static scene."""
    viewer, headless = None, False
    url = options.rerun_url
    if not url:
        viewer, url, headless = start_viewer(options.rerun_port or free_port())
    stream = rr.RecordingStream("abf-run", recording_id=uuid.uuid4())
    stream.connect_grpc(url, default_blueprint=scene.layout(scales, note=": LIVE"))
    scene.log_world(stream, mesh)
    for key in ("distance", "target_radius", "field_plot"):
        scene.log_series_style(stream, key)
    rr.log(scene.ENTITIES["info"], rr.TextDocument(info, media_type=rr.MediaType.MARKDOWN), static=True,
           recording=stream)
    context = foxglove.Context()
    port = options.foxglove_port
    view = LiveView(stream, None, context, scales, target_radius_m, vessel_glb(mesh) if mesh is not None else None,
                    clock_origin_s)
    try:
        view.server = foxglove.start_server(name="abf-run", host=BIND, port=port, server_listener=view,
                                            context=context)
    except RuntimeError as e:  # foxglove-sdk: "FoxgloveError: Failed to bind port: Address already in use"
        view.queue.put(None)
        stream.disconnect()
        if viewer is not None:
            stop_viewer(viewer)
        raise AbfError(f"the Foxglove server could not listen on {BIND}:{port}: {e}") from None
    view.channels["scene"].log(view._static_scene())
    return Live(view, url, f"ws://{BIND}:{view.server.port}", viewer, headless)


def info_markdown(values: dict, rate_hz: float) -> str:
    return "\n".join([
        "# abf-run --live", "",
        f"- policy **{values['policy']}**, world **{values['world']}** in geometry **{values['geometry']}**, "
        f"seed {values['seed']}, {values['episodes']} episode(s)",
        f"- drawn in batches at most {rate_hz:g} times a second (wall clock); every pose is drawn",
        "- the run is recorded as usual: `abf-replay` shows it afterwards with speed plots and the outcome", ""])


def open_for_run(options: LiveConfig, values: dict, world, units) -> tuple[Live, VesselMesh]:
    """The live view of a run of ``values`` in ``world`` (a CapillaryFlow in ``units``), and the vessel mesh."""
    from abf_app.replay.mesh import vessel_mesh

    mesh = vessel_mesh(world, units)
    scales = scene.scales_from_box(world.grid.lower * units.length_m, world.grid.upper * units.length_m,
                                   float(values["magnitude_t"]))
    live = start_live(options, scales, units.to_si_length(float(values["sde.target_radius"])), mesh,
                      info_markdown(values, options.rate_hz), int(values.get("clock_origin", 0)))
    return live, mesh


def abf_size_m(scales: scene.SceneScales) -> np.ndarray:
    """Diameters of the drawn ABF along its body axes, m (as the replay draws it)."""
    return 2.0 * np.multiply(scene.ABF_SHAPE, scales.abf_half_length_m)
