"""A recording of the loop as arrays: what the replay viewer and the figures both read.

The file is streamed front to back (mcap's StreamReader) rather than opened through its summary, so a run
killed with SIGKILL, which has no summary and may end inside a chunk, reads up to its last complete chunk;
``Recording.complete`` says whether the footer was reached. Messages are decoded from their ros2msg schemas
(mcap_ros2), so no ROS installation is needed. Arrays stay in the SI units of the wire (m, s, T) and in file
order; ``episode`` indexes which episode each control step belongs to (by the order of the "started" events).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from zstandard import ZstdError

from abf_ros.errors import RecordingError
from msgs_schema import contract

#: A topic for coil currents that a hardware field driver may publish later; plotted when present.
CURRENTS_TOPIC = "/field/currents"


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
    """Header stamps of /abf/pose, shape (N,), s."""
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
    """/field/command fields: axis (L, 3), frequency (L,) Hz, magnitude (L,) T, phase (L,) rad, enabled (L,)."""
    field_t: np.ndarray
    """Stamps of /field/sample, shape (S,), s."""
    field_b: np.ndarray
    """Sampled B(t), shape (S, 3), T."""
    events: list[dict] = field(default_factory=list)
    """/abf/episode events in order: episode, outcome, t (stamp, s), elapsed (s), distance_to_target (m), steps."""
    currents_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Stamps of /field/currents (empty when the topic is absent), s."""
    currents: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """Coil currents, shape (C, n_coils), A, from the message's numeric array field."""
    target_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    """Per pose, the index into target of the target in force (-1 if none yet)."""

    @property
    def config(self) -> dict[str, object]:
        return self.metadata.get("config", {})

    @property
    def duration_s(self) -> float:
        """Simulation time covered by the poses."""
        return float(self.pose_t[-1] - self.pose_t[0]) if len(self.pose_t) > 1 else 0.0

    def target_at(self, i: int) -> np.ndarray | None:
        """The target in force at pose i (the latest one published before it in file order), m."""
        k = int(self.target_index[i])
        return None if k < 0 else self.target[k]

    def distance_to_target(self) -> np.ndarray:
        """|x - x_target| per pose, m (NaN before any target was heard)."""
        out = np.full(len(self.pose_t), np.nan)
        ok = self.target_index >= 0
        out[ok] = np.linalg.norm(self.position[ok] - self.target[self.target_index[ok]], axis=1)
        return out

    def speed(self) -> tuple[np.ndarray, np.ndarray]:
        """(midpoint times s, |dx/dt| m/s) between consecutive poses of the same episode."""
        dt = np.diff(self.pose_t)
        same = (np.diff(self.episode) == 0) & (dt > 0)
        v = np.linalg.norm(np.diff(self.position, axis=0), axis=1)
        t_mid = 0.5 * (self.pose_t[1:] + self.pose_t[:-1])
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


def _stamp_s(header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


def _parse(value: str) -> object:
    try:
        return json.loads(value)
    except (json.JSONDecodeError, TypeError):
        return value


def _numeric_array(msg) -> list[float]:
    """The first list/array field of numbers in a message (for currents of an as-yet-unspecified type)."""
    for name in getattr(msg, "__slots__", ()) or vars(msg):
        value = getattr(msg, name)
        if isinstance(value, list | tuple | np.ndarray) and len(value) and all(
                isinstance(v, int | float) for v in value):
            return [float(v) for v in value]
    return []


def read_recording(path: str | Path) -> Recording:
    """Read every contract topic of an abf-ros recording, complete or cut short."""
    path = Path(path)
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
    cmd_t, cmd = [], {"axis": [], "frequency": [], "magnitude": [], "phase": [], "enabled": []}
    field_t, field_b = [], []
    cur_t, cur = [], []
    events: list[dict] = []
    current_episode = -1
    complete, cut_reason = False, ""
    with open(path, "rb") as f:
        records = StreamReader(f, skip_magic=False, emit_chunks=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except (McapError, EOFError, ValueError, struct.error, ZstdError) as e:
                # The cut: a partial record, or a chunk whose compressed body ends early; all before it is read.
                cut_reason = f"the file ({path.stat().st_size} bytes) ends inside a record: {type(e).__name__}"
                break
            if isinstance(record, Footer):
                complete = True
            elif isinstance(record, Schema):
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
                    p, q = msg.pose.position, msg.pose.orientation
                    pose_t.append(_stamp_s(msg.header))
                    pos.append((p.x, p.y, p.z))
                    quat.append((q.x, q.y, q.z, q.w))
                    episode.append(max(current_episode, 0))
                    target_index.append(len(target) - 1)
                elif topic == contract.TARGET.name:
                    target_t.append(_stamp_s(msg.header))
                    target.append((msg.point.x, msg.point.y, msg.point.z))
                elif topic == contract.DIRECTION.name:
                    v = msg.vector
                    dir_t.append(_stamp_s(msg.header))
                    direction.append((v.x, v.y, v.z))
                elif topic == contract.COMMAND.name:
                    cmd_t.append(_stamp_s(msg.header))
                    cmd["axis"].append((msg.axis.x, msg.axis.y, msg.axis.z))
                    cmd["frequency"].append(msg.frequency)
                    cmd["magnitude"].append(msg.magnitude)
                    cmd["phase"].append(msg.phase)
                    cmd["enabled"].append(bool(msg.enabled))
                elif topic == contract.FIELD_SAMPLE.name:
                    b = msg.magnetic_field
                    field_t.append(_stamp_s(msg.header))
                    field_b.append((b.x, b.y, b.z))
                elif topic == contract.EPISODE.name:
                    if msg.outcome == "started":
                        current_episode += 1
                    events.append({"episode": int(msg.episode), "outcome": str(msg.outcome),
                                   "t": _stamp_s(msg.header), "elapsed": float(msg.elapsed),
                                   "distance_to_target": float(msg.distance_to_target), "steps": int(msg.steps)})
                elif topic == CURRENTS_TOPIC:
                    values = _numeric_array(msg)
                    if values:
                        cur_t.append(_stamp_s(msg.header) if hasattr(msg, "header") else record.log_time * 1e-9)
                        cur.append(values)
    if not channels and not metadata:
        raise RecordingError(f"{path} holds no MCAP channels or metadata: not an abf-ros recording "
                             f"({cut_reason or 'empty'})")

    def arr(x: list, width: int) -> np.ndarray:
        return np.asarray(x, dtype=float).reshape(-1, width)

    n_coils = min((len(c) for c in cur), default=0)
    return Recording(
        path=path, complete=complete, cut_reason=cut_reason, metadata=metadata, counts=counts,
        pose_t=np.asarray(pose_t, dtype=float), position=arr(pos, 3), orientation=arr(quat, 4),
        episode=np.asarray(episode, dtype=int), target_t=np.asarray(target_t, dtype=float), target=arr(target, 3),
        direction_t=np.asarray(dir_t, dtype=float), direction=arr(direction, 3),
        command_t=np.asarray(cmd_t, dtype=float),
        command={"axis": arr(cmd["axis"], 3), **{k: np.asarray(cmd[k], dtype=float)
                                                  for k in ("frequency", "magnitude", "phase", "enabled")}},
        field_t=np.asarray(field_t, dtype=float), field_b=arr(field_b, 3), events=events,
        currents_t=np.asarray(cur_t, dtype=float), currents=np.asarray([c[:n_coils] for c in cur], dtype=float),
        target_index=np.asarray(target_index, dtype=int))


def world_of(rec: Recording):
    """The CapillaryFlow the run used, from its 'config' metadata ('geometry'), via the geometry catalog."""
    spec = rec.config.get("geometry")
    if not spec:
        raise RecordingError(f"{rec.path} has no 'geometry' in its config metadata: cannot tell which world it ran "
                             f"in (pass --world NAME_OR_PATH)")
    return load_world(str(spec))


def load_world(spec: str):
    """get_world(spec) with an error that says what to do when the catalog or the world is unavailable."""
    try:
        from abf_ros.geometry.catalog import get_world
    except ImportError as e:
        raise RecordingError(f"the world catalog (abf_ros.geometry.catalog) is unavailable ({e}); "
                             f"pass --world PATH.npz or --no-world") from e
    from abf_ros.errors import AbfError

    try:
        return get_world(spec)
    except AbfError as e:
        raise RecordingError(f"cannot load world {spec!r} of this recording: {e}") from e
