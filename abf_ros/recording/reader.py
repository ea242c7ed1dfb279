"""A recording of the loop as arrays: what the replay viewer and the figures both read.

The file is streamed front to back (mcap's StreamReader) rather than opened through its summary, so a run
killed with SIGKILL, which has no summary and may end inside a chunk, reads up to its last complete chunk;
``Recording.complete`` says whether the footer was reached. Messages are decoded from their ros2msg schemas
(mcap_ros2), so no ROS installation is needed. Arrays stay in the SI units of the wire (m, s, T) and in file
order; ``episode`` indexes which episode each control step belongs to (by the order of the "started" events).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap_ros2.decoder import DecoderFactory

from abf_ros.errors import RecordingError
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.progress import progress as progress_bar
from abf_ros.recording.mcap_ros2 import RecordStream, recording_state
from abf_ros.units import run_time_s
from msgs_schema import contract

#: The window of the smoothed speed (plots and figures), in control steps; see Recording.speed.
SPEED_WINDOW_STEPS = 10


@dataclass
class Recording:
    """Every contract topic of one MCAP file as arrays (N = number of messages on that topic)."""

    path: Path
    complete: bool
    """True when the file ends with its footer; False when it was cut short (crash, SIGKILL, disk full)."""
    cut_reason: str
    """Why reading stopped early ('' for a complete file)."""
    metadata: dict[str, dict[str, object]]
    """MCAP metadata records by name ('run', 'config', 'outcome'); values parsed from JSON where they are JSON."""
    counts: dict[str, int]
    """Messages read per topic (all topics of the file, contract or not)."""
    pose_t: np.ndarray
    """Header stamps of /abf/pose less the run's clock origin (config ``clock_origin``), shape (N,), s; the other
    ``*_t`` arrays and event times likewise."""
    position: np.ndarray
    """ABF centre of mass, shape (N, 3), m."""
    orientation: np.ndarray
    """ABF orientation quaternion (x, y, z, w), shape (N, 4)."""
    episode: np.ndarray
    """Episode index of each pose, shape (N,), int."""
    target_t: np.ndarray
    """Stamps of /abf/target, shape (M,), s."""
    target: np.ndarray
    """Target positions, shape (M, 3), m."""
    direction_t: np.ndarray
    """Stamps of /abf/direction, shape (K,), s."""
    direction: np.ndarray
    """Commanded swimming direction p (unit or zero), shape (K, 3)."""
    command_t: np.ndarray
    """Stamps of /field/command, shape (L,), s."""
    command: dict[str, np.ndarray]
    """/field/command fields: axis (L, 3), frequency (L,) Hz, magnitude (L,) T, phase (L,) rad, enabled (L,),
    answer (L,): True for the answer to a pose, False for the watchdog's and the coil stream's own commands."""
    field_t: np.ndarray
    """Stamps of /field/sample, shape (S,), s."""
    field_b: np.ndarray
    """Sampled B(t), shape (S, 3), T."""
    events: list[dict] = field(default_factory=list)
    """/abf/episode events in order: episode, outcome, t (stamp, s), elapsed (s), distance_to_target (m), steps."""
    coils_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Stamps of /field/coils (empty in recordings made before the coil driver existed), s."""
    coil_names: list[str] = field(default_factory=list)
    """Coil names, in the order of the columns of currents."""
    currents: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """Coil current set points, shape (C, n_coils), A."""
    current_limits: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per-coil current limits of the first CoilState, shape (n_coils,), A."""
    coil_scale: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Share of the commanded field delivered (1 unless a current or slew limit bound), shape (C,)."""
    coil_states: list[tuple[float, str]] = field(default_factory=list)
    """(stamp s, state) at each change of the driver's state (ACTIVE, RAMPING_DOWN, IDLE, DISABLED, ESTOP)."""
    target_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    """Per pose, the index into target of the target in force (-1 if none yet)."""

    @property
    def config(self) -> dict[str, object]:
        return self.metadata.get("config", {})

    def setting(self, name: str, default: object) -> object:
        """The run's setting ``name`` (dotted, ``sde.t_max``), also from a recording made before settings had
        dotted names (``t_max``), else ``default``."""
        for key in (name, name.rpartition(".")[2]):
            if key in self.config:
                return self.config[key]
        return default

    def distance_to_target(self) -> np.ndarray:
        """|x - x_target| per pose, m (NaN before any target was heard)."""
        out = np.full(len(self.pose_t), np.nan)
        ok = self.target_index >= 0
        out[ok] = np.linalg.norm(self.position[ok] - self.target[self.target_index[ok]], axis=1)
        return out

    def speed(self, window: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(midpoint times s, |x(t + w) - x(t)| / w dt m/s) over ``window`` poses within one episode.

        One step's displacement is dominated by the noise (sqrt(D dt) per axis); a longer window shows the
        drift, the noise shrinking as 1/sqrt(window).
        """
        w = int(window)
        if w < 1 or len(self.pose_t) <= w:
            return np.zeros(0), np.zeros(0)
        dt = self.pose_t[w:] - self.pose_t[:-w]
        same = (self.episode[w:] == self.episode[:-w]) & (dt > 0)
        v = np.linalg.norm(self.position[w:] - self.position[:-w], axis=1)
        t_mid = 0.5 * (self.pose_t[w:] + self.pose_t[:-w])
        return t_mid[same], v[same] / dt[same]

    def outcome_lines(self) -> list[str]:
        """One human line per episode end, plus a warning line if the file was cut short."""
        lines = []
        for e in self.events:
            if e["outcome"] == "started":
                continue
            lines.append(f"episode {e['episode']}: {e['outcome']} after {e['elapsed'] * 1e3:.2f} ms "
                         f"({e['steps']} steps), {e['distance_to_target'] * 1e6:.2f} um from the target")
        if not self.complete:
            end = f"data end at t = {self.pose_t[-1] * 1e3:.2f} ms" if len(self.pose_t) else "no control step in it"
            lines.append(f"recording cut short ({self.cut_reason}): no summary; {end}")
        return lines


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _parse(value: str) -> object:
    try:
        return json.loads(value)
    except (json.JSONDecodeError, TypeError):
        return value


#: Files larger than this get a progress bar while they are read (decoding runs at about 1 MB/s).
PROGRESS_ABOVE_BYTES = 5 * 2**20


def read_recording(path: str | Path, progress: bool | None = None) -> Recording:
    """Read every contract topic of an abf-ros recording (a .mcap, or a rosbag2 folder holding one), complete or
    cut short. ``progress``: show a bar (default: for files above PROGRESS_ABOVE_BYTES)."""
    path = Path(path)
    if path.is_dir():  # a rosbag2 folder (ros2 bag record -s mcap): metadata.yaml beside one .mcap
        files = sorted(path.glob("*.mcap"))
        if len(files) != 1:
            raise RecordingError(f"{path} is a folder with {len(files)} .mcap files; pass one of them")
        path = files[0]
    if not path.is_file():
        raise RecordingError(f"no recording at {path}")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, object] = {}
    factory = DecoderFactory()
    metadata: dict[str, dict[str, object]] = {}
    counts: dict[str, int] = {}
    pose_t, pos, quat, episode, target_index = [], [], [], [], []
    target_t, target = [], []
    dir_t, direction = [], []
    cmd_t, cmd = [], {"axis": [], "frequency": [], "magnitude": [], "phase": [], "enabled": [], "answer": []}
    field_t, field_b = [], []
    coils: dict[str, list] = {"t": [], "currents": [], "scale": [], "names": [], "limits": [], "states": []}
    events: list[dict] = []
    current_episode = -1
    size = path.stat().st_size
    show = size > PROGRESS_ABOVE_BYTES if progress is None else progress
    with open(path, "rb") as f, progress_bar(total=size, unit="B", unit_scale=True,
                                                               desc=f"reading {path.name}", enabled=show) as bar:
        stream = RecordStream(f)
        for record in stream:
            if show and bar.n != f.tell():
                bar.update(f.tell() - bar.n)
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata):
                metadata[record.name] = {k: _parse(v) for k, v in record.metadata.items()}
            elif isinstance(record, Message) and record.channel_id in channels:
                ch = channels[record.channel_id]
                counts[ch.topic] = counts.get(ch.topic, 0) + 1
                if ch.id not in decoders:
                    try:
                        decoders[ch.id] = factory.decoder_for(ch.message_encoding, schemas.get(ch.schema_id))
                    except McapError as e:
                        raise RecordingError(f"{path}: cannot decode topic {ch.topic}: {e}") from e
                decode = decoders[ch.id]
                if decode is None:
                    continue
                msg = decode(record.data)
                topic = ch.topic
                if topic == contract.POSE.name:
                    if pose_t and _stamp_ns(msg.header) == pose_t[-1]:
                        continue  # a pose re-sent for a lost answer: the same state again
                    p, q = msg.pose.position, msg.pose.orientation
                    pose_t.append(_stamp_ns(msg.header))
                    pos.append((p.x, p.y, p.z))
                    quat.append((q.x, q.y, q.z, q.w))
                    episode.append(max(current_episode, 0))
                    target_index.append(len(target) - 1)
                elif topic == contract.TARGET.name:
                    target_t.append(_stamp_ns(msg.header))
                    target.append((msg.point.x, msg.point.y, msg.point.z))
                elif topic == contract.DIRECTION.name:
                    v = msg.vector
                    dir_t.append(_stamp_ns(msg.header))
                    direction.append((v.x, v.y, v.z))
                elif topic == contract.COMMAND.name:
                    cmd_t.append(_stamp_ns(msg.header))
                    cmd["axis"].append((msg.axis.x, msg.axis.y, msg.axis.z))
                    cmd["frequency"].append(msg.frequency)
                    cmd["magnitude"].append(msg.magnitude)
                    cmd["phase"].append(msg.phase)
                    cmd["enabled"].append(bool(msg.enabled))
                    cmd["answer"].append(bool(msg.answer))
                elif topic == contract.FIELD_SAMPLE.name:
                    b = msg.magnetic_field
                    field_t.append(_stamp_ns(msg.header))
                    field_b.append((b.x, b.y, b.z))
                elif topic == contract.EPISODE.name:
                    if msg.outcome == "started":
                        current_episode += 1
                    events.append({"episode": int(msg.episode), "outcome": str(msg.outcome),
                                   "t": _stamp_ns(msg.header), "elapsed": float(msg.elapsed),
                                   "distance_to_target": float(msg.distance_to_target), "steps": int(msg.steps)})
                elif topic == contract.COILS.name:
                    t = _stamp_ns(msg.header)
                    if not coils["names"]:
                        coils["names"], coils["limits"] = list(msg.coil_names), list(msg.current_limits)
                    if len(msg.currents) == len(coils["names"]):
                        coils["t"].append(t)
                        coils["currents"].append(list(msg.currents))
                        coils["scale"].append(msg.scale)
                    if not coils["states"] or coils["states"][-1][1] != msg.state:
                        coils["states"].append((t, str(msg.state)))
    complete = stream.complete
    cut_reason = stream.cut_reason and f"{stream.cut_reason}, {size} bytes"
    if not channels and not metadata:
        raise RecordingError(f"{path} holds no MCAP channels or metadata: not an abf-ros recording "
                             f"({cut_reason or 'empty'})")

    def arr(x: list, width: int) -> np.ndarray:
        return np.asarray(x, dtype=float).reshape(-1, width)

    origin_s = int(metadata.get("config", {}).get("clock_origin", 0))

    def seconds(stamps: list[int]) -> np.ndarray:
        return run_time_s(np.asarray(stamps, dtype=np.int64), origin_s)

    for ev in events:
        ev["t"] = run_time_s(ev["t"], origin_s)
    coils["states"] = [(run_time_s(t, origin_s), state) for t, state in coils["states"]]

    n_coils = len(coils["names"])
    return Recording(
        path=path, complete=complete, cut_reason=cut_reason, metadata=metadata, counts=counts,
        pose_t=seconds(pose_t), position=arr(pos, 3), orientation=arr(quat, 4),
        episode=np.asarray(episode, dtype=int), target_t=seconds(target_t), target=arr(target, 3),
        direction_t=seconds(dir_t), direction=arr(direction, 3),
        command_t=seconds(cmd_t),
        command={"axis": arr(cmd["axis"], 3), **{k: np.asarray(cmd[k], dtype=float)
                                                  for k in ("frequency", "magnitude", "phase", "enabled")},
                 "answer": np.asarray(cmd["answer"], dtype=bool)},
        field_t=seconds(field_t), field_b=arr(field_b, 3), events=events,
        coils_t=seconds(coils["t"]), coil_names=coils["names"],
        currents=np.asarray(coils["currents"], dtype=float).reshape(len(coils["t"]), n_coils),
        current_limits=np.asarray(coils["limits"], dtype=float), coil_scale=np.asarray(coils["scale"], dtype=float),
        coil_states=coils["states"],
        target_index=np.asarray(target_index, dtype=int))


def newest_recording(folder: str | Path = "recordings") -> tuple[Path | None, list[str]]:
    """The most recently written .mcap in ``folder`` (where abf-run puts them) that holds a finished run, and a
    line for each newer file passed over and why: an aborted, cut or empty file must not stand in for "the last
    run" silently."""
    skipped = []
    for path in sorted(Path(folder).glob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True):
        why = recording_state(path).unusable()
        if not why:
            return path, skipped
        skipped.append(f"skipped {path}: {why}")
    return None, skipped


def world_of(rec: Recording) -> CapillaryFlow:
    """The CapillaryFlow the run used, from its 'config' metadata ('geometry'), via the geometry catalog."""
    spec = rec.config.get("geometry")
    if not spec:
        raise RecordingError(f"{rec.path} has no 'geometry' in its config metadata: cannot tell which world it ran "
                             f"in (pass --geometry NAME_OR_NPZ)")
    return load_world(str(spec))


def load_world(spec: str) -> CapillaryFlow:
    """get_world(spec) with an error that says what to do when the catalog or the world is unavailable."""
    try:
        from abf_ros.geometry.catalog import get_world
    except ImportError as e:
        raise RecordingError(f"the world catalog (abf_ros.geometry.catalog) is unavailable ({e}); "
                             f"pass --geometry PATH.npz or --no-world") from e
    from abf_ros.errors import AbfError

    try:
        return get_world(spec)
    except AbfError as e:
        raise RecordingError(f"cannot load world {spec!r} of this recording: {e}") from e
