"""Write ROS 2 messages (already CDR-serialised) to MCAP the way rosbag2 does, and survive crashes.

Schemas use rosbag2's 'ros2msg' encoding: the type's own .msg text, then for each dependency (depth-first,
each once) a line of 80 '=', 'MSG: pkg/Type' and its text (as rosbag2's local_message_definition_source does).
The .msg files come from the installed packages' share folders, so custom types (abf_interfaces) work too.

Crash safety: the file is written in small chunks, each flushed to the OS as soon as it is complete, so a run
killed with SIGKILL leaves every finished chunk readable (mcap's recovery readers stop at the cut); ``close()``
writes the summary, which Ctrl-C and normal ends reach.
"""

from __future__ import annotations

import json
import os
import re
import struct
import sys
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from mcap.writer import CompressionType, Writer

from abf_ros.errors import ConfigError, RecordingError
from msgs_schema.contract import POSE

_SEPARATOR = "=" * 80
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
               "int64", "uint64", "string", "wstring", "time", "duration"}
_FIELD = re.compile(r"^\s*([A-Za-z][\w/]*)(?:<=\d+)?(?:\[[^\]]*\])?\s+([a-z]\w*)(\s*=.*|\s+.*)?$")


def _msg_path(pkg: str, name: str) -> Path:
    """The installed .msg file: AMENT_PREFIX_PATH entries first, then this interpreter's prefix (the venv)."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    for prefix in prefixes:
        path = Path(prefix) / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    raise RecordingError(f"no message definition for {pkg}/{name} under {', '.join(prefixes)}")


def _dependencies(pkg: str, text: str) -> list[str]:
    deps: list[str] = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].rstrip()
        m = _FIELD.match(line)
        if not m:
            continue
        ftype, _name, rest = m.groups()
        if rest and rest.lstrip().startswith("=") and ftype in _PRIMITIVES:
            continue  # a constant
        if ftype in _PRIMITIVES:
            continue
        if ftype == "Header":
            ftype = "std_msgs/Header"
        if "/" not in ftype:
            ftype = f"{pkg}/{ftype}"
        ftype = ftype.replace("/msg/", "/")
        if ftype not in deps:
            deps.append(ftype)
    return deps


@cache
def ros2msg_schema(type_name: str) -> str:
    """The ros2msg schema text for 'pkg/Type' or 'pkg/msg/Type', dependencies appended depth-first."""
    pkg, _, name = type_name.replace("/msg/", "/").partition("/")
    root = _msg_path(pkg, name).read_text()
    parts = [root.rstrip("\n")]
    seen: set[str] = {f"{pkg}/{name}"}

    def visit(p: str, text: str) -> None:
        for dep in _dependencies(p, text):
            if dep in seen:
                continue
            seen.add(dep)
            dpkg, _, dname = dep.partition("/")
            dtext = _msg_path(dpkg, dname).read_text()
            parts.append(f"{_SEPARATOR}\nMSG: {dep}\n{dtext.rstrip(chr(10))}")
            visit(dpkg, dtext)

    visit(pkg, root)
    return "\n".join(parts) + "\n"


class _FlushingFile:
    """A write-through file: every complete record block the writer emits reaches the OS at once."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb", buffering=0)  # noqa: SIM115 (closed by McapRecorder.close)

    def write(self, data: bytes) -> int:
        return self._f.write(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()


class McapRecorder:
    """One MCAP file with profile 'ros2': channels per topic, CDR messages, metadata, crash-tolerant chunks."""

    def __init__(self, path: str | Path, metadata: dict[str, dict[str, object]] | None = None,
                 chunk_size: int = 64 * 1024) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _FlushingFile(self.path)
        except OSError as e:
            raise ConfigError("output", str(self.path), f"a file this user can write ({e.strerror or e})") from None
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile="ros2", library="abf-ros")
            for name, data in (metadata or {}).items():
                self.add_metadata(name, data)
        except BaseException:  # Ctrl-C included: no half-begun file stays behind
            self.discard()
            raise

    def discard(self) -> None:
        """Close and remove a recording that never started (its recorder failed or was stopped while it was made)."""
        self._file.close()
        self.path.unlink(missing_ok=True)
        self.closed = True

    def add_metadata(self, name: str, data: dict[str, object]) -> None:
        """MCAP metadata is string -> string; non-strings are stored as JSON."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()})

    def add_channel(self, topic: str, type_name: str, qos_yaml: str = "") -> int:
        pkg, _, name = type_name.replace("/msg/", "/").partition("/")
        full = f"{pkg}/msg/{name}"  # rosbag2 names schemas by the full type, dependencies by pkg/Type
        if full not in self._schemas:
            self._schemas[full] = self._writer.register_schema(
                name=full, encoding="ros2msg", data=ros2msg_schema(f"{pkg}/{name}").encode())
        if topic not in self._channels:
            meta = {"offered_qos_profiles": qos_yaml} if qos_yaml else {}
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[full], metadata=meta)
            self._sequence[topic] = 0
            self.counts[topic] = 0
        return self._channels[topic]

    def write(self, topic: str, cdr: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if self.closed:
            return
        if topic not in self._channels:
            raise RecordingError(f"topic {topic} has no channel: call add_channel first")
        self._writer.add_message(channel_id=self._channels[topic], log_time=int(log_time_ns), data=bytes(cdr),
                                 publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                                 sequence=self._sequence[topic])
        self._sequence[topic] += 1
        self.counts[topic] += 1

    def close(self, metadata: dict[str, dict[str, object]] | None = None) -> Path:
        """Write final metadata (e.g. the outcome) and the summary; safe to call twice."""
        if self.closed:
            return self.path
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)
        self._writer.finish()
        self._file.close()
        self.closed = True
        return self.path


def recording_path(directory: str | Path, world: str, policy: str, when: float | None = None) -> Path:
    """recordings/<time>_<world>_<policy>.mcap, with names made filesystem-safe."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if when is None else when))
    safe = [re.sub(r"[^A-Za-z0-9.-]+", "-", s).strip("-") or "x" for s in (world, Path(policy).stem)]
    path = Path(directory) / f"{stamp}_{safe[0]}_{safe[1]}.mcap"
    n = 1
    while path.exists():
        path = Path(directory) / f"{stamp}_{safe[0]}_{safe[1]}-{n}.mcap"
        n += 1
    return path


class RecordStream:
    """The records of a possibly cut file, front to back; after iterating, ``complete`` and ``cut_reason`` tell
    whether the file was closed properly or where it was cut.

    A run killed with SIGKILL has no summary section and may end inside a chunk; mcap's indexed reader refuses
    such files, so this streams through the records and stops quietly at the cut, having yielded all before it.
    """

    def __init__(self, file) -> None:
        self._file = file
        self.complete = False
        self.cut_reason = ""

    def __iter__(self):
        from mcap.exceptions import McapError
        from mcap.records import Footer
        from mcap.stream_reader import StreamReader
        from zstandard import ZstdError

        records = StreamReader(self._file, skip_magic=False, emit_chunks=False).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (McapError, EOFError, ValueError, struct.error, ZstdError) as e:
                self.cut_reason = f"the file ends inside a record ({type(e).__name__})"
                return
            if isinstance(record, Footer):
                self.complete = True
            yield record


def iter_recovered(path: str | Path):
    """(schema, channel, message) of every message of a possibly cut file, up to its last complete chunk."""
    from mcap.records import Channel, Message, Schema

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        for record in RecordStream(f):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                channel = channels[record.channel_id]
                yield schemas.get(channel.schema_id), channel, record


def close_as_aborted(path: str | Path, reason: str) -> Path:
    """Rewrite a recording, closed or cut, as a closed file whose 'outcome' says it was aborted for ``reason``.

    For a run whose recorder could not say so itself (it was killed, or another process failed first): every
    message up to the last complete chunk is kept, with its channel, schema and metadata; the outcome the file
    had, if any, is kept too, with status and reason set. Written aside and renamed, so a failure keeps the
    original."""
    from mcap.records import Channel, Message, Metadata, Schema

    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    schemas: dict[int, Schema] = {}
    channel_ids: dict[int, int] = {}
    schema_ids: dict[int, int] = {}
    metadata: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f, open(tmp, "wb") as out:
        writer = Writer(out, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="abf-ros")
        for record in RecordStream(f):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel) and record.id not in channel_ids:  # the summary repeats them
                s = schemas.get(record.schema_id)
                if s is not None and s.id not in schema_ids:
                    schema_ids[s.id] = writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
                channel_ids[record.id] = writer.register_channel(
                    topic=record.topic, message_encoding=record.message_encoding,
                    schema_id=schema_ids.get(record.schema_id, 0), metadata=record.metadata)
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_id=channel_ids[record.channel_id], log_time=record.log_time,
                                   data=record.data, publish_time=record.publish_time, sequence=record.sequence)
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
        outcome = metadata.pop("outcome", {})
        outcome.update(status="aborted", reason=reason)
        for name, data in metadata.items():
            writer.add_metadata(name, data)
        writer.add_metadata("outcome", outcome)
        writer.finish()
    tmp.replace(path)
    return path


@dataclass(frozen=True)
class RecordingState:
    """What a tool needs to know before it trusts a recording as "a run": closed, how it ended, poses in it."""

    closed: bool
    """The file has its summary (closed properly, or rewritten by close_as_aborted)."""
    status: str
    """The 'outcome' metadata's status (completed / aborted), '' when there is none."""
    poses: int
    """Messages on /abf/pose: 0 means no control step ran."""

    def unusable(self) -> str:
        """'' for a closed, completed run with at least one pose; else why it is no such run."""
        if not self.closed:
            return "unfinished (no summary: still being written, or cut short)"
        if self.status != "completed":
            return f"status {self.status or 'unknown'}"
        return "" if self.poses else "empty (no pose)"


def recording_state(path: str | Path) -> RecordingState:
    """Read from the file's summary only (cheap for any size); a cut or unreadable file is not closed."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                return RecordingState(False, "", 0)
            outcome = next((m.metadata for m in reader.iter_metadata() if m.name == "outcome"), {})
    except (OSError, McapError, EOFError, ValueError, struct.error):
        return RecordingState(False, "", 0)
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    poses = sum(n for cid, n in counts.items() if summary.channels.get(cid) and
                summary.channels[cid].topic == POSE.name)
    return RecordingState(True, str(outcome.get("status", "")), poses)
