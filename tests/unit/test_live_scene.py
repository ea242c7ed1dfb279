"""The live view draws abf-replay's scene: fed a recording's messages in batches, it writes the same rows to the
same entities as the replay of that recording, and its Foxglove server binds 127.0.0.1."""

from __future__ import annotations

import foxglove
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from abf_app.live import LiveView
from abf_app.replay.cli import BIND
from abf_app.replay.scene import ENTITIES, TIMELINE, scales_for, write_rrd
from abf_ros.recording.reader import read_recording

#: Entities both draw from the loop's messages (the replay's speed plots and coil currents and states are not
#: live).
SHARED = ("abf", "trajectory", "direction", "field", "distance", "target_radius", "field_plot", "target", "outcome")


def _rows(path) -> dict[str, list]:
    """Per entity, its temporal rows as (sim_time, data columns) in time order."""
    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n and not n.endswith(":indicator")]
        t = batch.column(TIMELINE).cast("int64").to_pylist()  # ns
        cols = [batch.column(n).to_pylist() for n in sorted(names)]
        out.setdefault(chunk.entity_path, []).extend(zip(t, *cols, strict=True))
    return {k: sorted(v, key=lambda r: r[0]) for k, v in out.items()}


def _feed(view: LiveView, rec, flush_every: int) -> None:
    """The recording's messages in the loop's order (for one stamp: episode start, target, pose, direction, B,
    episode end), flushed every ``flush_every`` poses as the node's timer would."""
    ns = lambda t: int(round(t * 1e9))  # noqa: E731
    items = [(e["t"], 0 if e["outcome"] == "started" else 5, "episode", e) for e in rec.events]
    items += [(t, 1, "target", x) for t, x in zip(rec.target_t, rec.target, strict=True)]
    items += [(t, 2, "pose", (x, q)) for t, x, q in zip(rec.pose_t, rec.position, rec.orientation, strict=True)]
    items += [(t, 3, "direction", p) for t, p in zip(rec.direction_t, rec.direction, strict=True)]
    items += [(t, 4, "field", b) for t, b in zip(rec.field_t, rec.field_b, strict=True)]
    poses = 0
    for t, _, kind, value in sorted(items, key=lambda i: (i[0], i[1])):
        if kind == "pose":
            view.pose(ns(t), *value)
            poses += 1
            if poses % flush_every == 0:
                view.flush()
        elif kind == "episode":
            view.episode(ns(t), value)
        else:
            getattr(view, kind)(ns(t), value)


@pytest.mark.parametrize("flush_every", [1, 37])
def test_live_batches_write_the_replays_rows(toy_recording, toy_world, tmp_path, flush_every):
    rec = read_recording(toy_recording, progress=False)
    replay = _rows(write_rrd(rec, tmp_path / "replay.rrd", toy_world, native_import=False))
    stream = rr.RecordingStream("abf-run", recording_id="live-test")
    stream.save(tmp_path / "live.rrd")
    context = foxglove.Context()
    server = foxglove.start_server(host=BIND, port=0, context=context)
    assert server.port > 0
    view = LiveView(stream, server, context, scales_for(rec, toy_world),
                    float(rec.setting("sde.target_radius", 5.0)) * 1e-6, None)
    _feed(view, rec, flush_every)
    view.close()
    live = _rows(tmp_path / "live.rrd")
    replay[ENTITIES["outcome"]] = [r for r in replay[ENTITIES["outcome"]] if not r[2][0].startswith("coil driver")]
    for key in SHARED:
        entity = ENTITIES[key]
        assert len(live[entity]) == len(replay[entity]) > 0, key
        assert live[entity] == replay[entity], key
