"""A recording as a Rerun scene: Rerun's own MCAP import for the raw topics, plus what it cannot know.

Rerun's importer (``rerun.chunk.McapReader``) decodes every topic, turns PoseStamped into poses and
MagneticField into arrows, and keeps the raw messages browsable; we send its chunks unchanged under the topic
names. What it lacks, and this module adds under ``/world``, ``/plots``, ``/outcome`` and ``/info``: the vessel
surface from the world's SDF, the target sphere, the ABF with its orientation, the trajectory, the commanded
direction and B(t) as arrows scaled to the network's size (tesla drawn as metres would be 30x the network),
distance and speed plots, coil currents when recorded, and the episode outcome, with a blueprint that opens on
the simulation-time timeline ``sim_time`` (the header stamps; Rerun's import calls them ``ros2_timestamp``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from abf_app.replay.mesh import VesselMesh, vessel_mesh
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.recording.reader import SPEED_WINDOW_STEPS, Recording
from abf_ros.units import PAPER_UNITS, UnitSystem
from msgs_schema import contract

#: The timeline everything of ours is logged on: simulation time from the header stamps.
TIMELINE = "sim_time"
#: Rerun's MCAP import names the header-stamp timeline this; ours also carry it, so either works.
IMPORT_TIMELINE = "ros2_timestamp"
#: Arrow length as a fraction of the network's largest extent (direction: a unit vector; B: at its magnitude).
ARROW_FRACTION = 0.08
#: The 3D view draws /world (metres) scaled by this, i.e. in micrometres: Rerun's camera clips at a fixed near
#: distance suited to scenes of metres, and a network a tenth of a millimetre across would not show at all.
VIEW_SCALE = 1e6
#: Trajectory colour of episode k: EPISODE_COLORS[k % 6] (red first, then colours distinct from the vessels).
EPISODE_COLORS = np.array([[230, 60, 40], [40, 140, 250], [250, 200, 40], [60, 200, 120], [200, 90, 230],
                           [240, 240, 240]], dtype=np.uint8)
#: Drawn half-sizes of the ABF body (helix axis = body x) as fractions of its half-length, and that half-length:
#: at least 3 um, else 1% of the network's extent so it stays visible in a large network. A marker, not the
#: paper's 15.75 um helix.
ABF_SHAPE = (1.0, 0.4, 0.4)
ABF_MIN_HALF_LENGTH_M = 3e-6
ABF_EXTENT_FRACTION = 0.01

#: Entities this module writes (besides Rerun's import under the topic names).
ENTITIES = {
    "vessel": "/world/vessel",
    "target": "/world/target",
    "abf": "/world/abf",
    "trajectory": "/world/trajectory",
    "direction": "/world/direction",
    "field": "/world/field_B",
    "membranes": "/world/red_cells",
    "distance": "/plots/distance/to_target",
    "target_radius": "/plots/distance/target_radius",
    "speed": "/plots/speed/per_step",
    "speed_window": "/plots/speed/window",
    "field_plot": "/plots/field_B",
    "currents": "/plots/coil_currents",
    "outcome": "/outcome",
    "info": "/info",
}


@dataclass(frozen=True)
class SceneScales:
    """How vectors are drawn in the 3D view (reported in /info so a reader can undo them)."""

    lower_m: np.ndarray
    upper_m: np.ndarray
    """Corners of the box the view frames: the network's grid (or the trajectory's when there is no world), m."""
    extent_m: float
    """Largest extent of that box, metres."""
    direction_m: float
    """Drawn length of a unit direction, metres."""
    field_m_per_t: float
    """Drawn length per tesla of B, metres."""
    abf_half_length_m: float
    """Drawn half-length of the ABF marker, metres."""


def recording_id(path: Path) -> str:
    """Stable per file content size and name, so re-opening a replay replaces rather than duplicates it."""
    st = path.stat()
    return hashlib.sha256(f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest()[:32]


def _times(t: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(TIMELINE, duration=t), rr.TimeColumn(IMPORT_TIMELINE, duration=t)]


def scales_for(rec: Recording, world: CapillaryFlow | None, units: UnitSystem = PAPER_UNITS) -> SceneScales:
    if world is not None:
        lower, upper = world.grid.lower * units.length_m, world.grid.upper * units.length_m
    elif len(rec.position):
        lower, upper = rec.position.min(axis=0), rec.position.max(axis=0)
    else:
        lower, upper = np.zeros(3), np.full(3, 1e-4)
    b_max = float(np.max(rec.command["magnitude"])) if len(rec.command["magnitude"]) else 0.0
    if b_max <= 0 and len(rec.field_b):
        b_max = float(np.max(np.linalg.norm(rec.field_b, axis=1)))
    return scales_from_box(lower, upper, b_max)


def scales_from_box(lower_m: np.ndarray, upper_m: np.ndarray, b_max_t: float) -> SceneScales:
    """Drawing scales for a view framing the box [lower_m, upper_m] whose largest field is ``b_max_t`` tesla."""
    extent = float(np.max(upper_m - lower_m))
    extent = extent if extent > 0 else 1e-4
    b_max = b_max_t if b_max_t > 0 else 1e-3
    return SceneScales(lower_m=lower_m, upper_m=upper_m, extent_m=extent, direction_m=ARROW_FRACTION * extent,
                       field_m_per_t=ARROW_FRACTION * extent / b_max,
                       abf_half_length_m=max(ABF_MIN_HALF_LENGTH_M, ABF_EXTENT_FRACTION * extent))


def blueprint(rec: Recording, scales: SceneScales) -> rrb.Blueprint:
    """The layout of a replay of ``rec``: a camera view if it holds frames, a currents plot if it holds currents."""
    return layout(scales, camera=bool(rec.counts.get(contract.CAMERA.name)), currents=bool(len(rec.coils_t)),
                  note="" if rec.complete else ": RECORDING CUT SHORT")


def layout(scales: SceneScales, camera: bool = False, currents: bool = False, note: str = "") -> rrb.Blueprint:
    """Layout: the capillary in 3D on the left (``note`` appended to its title); on the right the camera frames
    of a hardware run (Rerun's import of /camera/image), distance, speed, B (and currents) and the outcome.

    The 3D view draws /world at VIEW_SCALE (micrometres), and its eye and grid are set from the network's box,
    so it opens framed on the network rather than on Rerun's default metre-sized scene.
    """
    centre = VIEW_SCALE * 0.5 * (scales.lower_m + scales.upper_m)
    extent = VIEW_SCALE * scales.extent_m
    eye = centre + extent * np.array([0.0, -0.75, 0.65])
    trail = rrb.VisibleTimeRanges([
        rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())
        for tl in (TIMELINE, IMPORT_TIMELINE)])
    # Rerun's import makes mono frames depth images; a microscope frame reads as grey levels, not as a depth map.
    gray = rr.DepthImage.from_fields(colormap=rr.components.Colormap.Grayscale)
    plots: list = [rrb.Spatial2DView(origin=contract.CAMERA.name, name="camera",
                                     overrides={contract.CAMERA.name: gray})] if camera else []
    plots += [
        rrb.TimeSeriesView(origin="/plots/distance", name="distance to target (um)"),
        rrb.TimeSeriesView(origin="/plots/speed", name="ABF speed (mm/s)"),
        rrb.TimeSeriesView(origin=ENTITIES["field_plot"], name="B(t) (mT)"),
    ]
    if currents:
        plots.append(rrb.TimeSeriesView(origin=ENTITIES["currents"], name="coil currents (A)"))
    plots.append(rrb.Tabs(rrb.TextLogView(origin=ENTITIES["outcome"], name="outcome"),
                          rrb.TextDocumentView(origin=ENTITIES["info"], name="run")))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/", contents="/world/**",
                              name="capillary (drawn in um; data in m)" + note,
                              overrides={ENTITIES["trajectory"]: trail},
                              eye_controls=rrb.EyeControls3D(position=eye, look_target=centre, eye_up=(0, 0, 1),
                                                             speed=0.5 * extent),
                              line_grid=rrb.LineGrid3D(spacing=10 ** np.floor(np.log10(extent / 5)),
                                                       plane=rr.components.Plane3D.XY.with_distance(
                                                           float(VIEW_SCALE * scales.lower_m[2])))),
            rrb.Vertical(*plots),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline=TIMELINE),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def _field_summary(rec: Recording) -> str:
    """What the field driver commanded, from the commands themselves (config names change, the wire does not)."""
    mag, freq = rec.command["magnitude"], rec.command["frequency"]
    if not len(mag):
        return "no /field/command in the recording"
    on = rec.command["enabled"] > 0
    return (f"{np.median(mag) * 1e3:.3g} mT rotating at {np.median(freq):.4g} Hz, enabled in {100 * on.mean():.0f}% "
            f"of {len(mag)} commands")


def _info_markdown(rec: Recording, world_note: str, scales: SceneScales) -> str:
    run = rec.metadata.get("run", {})
    cfg = rec.config
    lines = [f"# {rec.path.name}", ""]
    if not rec.complete:
        lines += [f"**Recording cut short** ({rec.cut_reason}): no summary section (the run was killed or the disk "
                  f"filled); shown up to its last complete chunk.", ""]
    lines += [f"- policy **{run.get('policy', cfg.get('policy', '?'))}**, world **{run.get('world', '?')}** in "
              f"geometry **{cfg.get('geometry', '?')}**",
              f"- {world_note}",
              f"- sde.swim_speed {rec.setting('sde.swim_speed', '?')}, sde.noise_D {rec.setting('sde.noise_D', '?')}, "
              f"sde.target_radius {rec.setting('sde.target_radius', '?')}, sde.dt {rec.setting('sde.dt', '?')} "
              "(simulation units)",
              f"- field: {_field_summary(rec)}", ""]
    lines += ["## Outcome", *[f"- {s}" for s in rec.outcome_lines() or ["no episode ended in this recording"]], ""]
    lines += ["## Drawing scales",
              f"- direction p: unit vector drawn {scales.direction_m * 1e6:.2f} um long",
              f"- B(t): {scales.field_m_per_t * 1e-3 * 1e6:.2f} um per mT",
              f"- ABF marker: {2 * scales.abf_half_length_m * 1e6:.1f} um long (a marker, not to scale)",
              "- positions in metres in the `capillary` frame; plots in um, mm/s and mT", "",
              "## Messages", "| topic | messages |", "|---|---|",
              *[f"| `{k}` | {v} |" for k, v in sorted(rec.counts.items())], "",
              "Raw messages (Rerun's MCAP import) are under their topic names; timeline `sim_time` equals "
              "`ros2_timestamp` (header stamps)."]
    return "\n".join(lines)


def log_recording(rec: Recording, stream: rr.RecordingStream, world: CapillaryFlow | None, world_note: str = "",
                  units: UnitSystem = PAPER_UNITS, native_import: bool = True) -> SceneScales:
    """Send everything of ``rec`` to ``stream``: Rerun's MCAP import, then our derived entities."""
    if native_import:
        from rerun.chunk import McapReader

        reader = McapReader(rec.path, timeline_type="duration_ns", recover=not rec.complete)
        rr.send_chunks(reader.stream(), recording=stream)
    scales = scales_for(rec, world, units)
    _log_scene(rec, stream, world, scales, units)
    _log_plots(rec, stream, units)
    _log_events(rec, stream)
    rr.log(ENTITIES["info"], rr.TextDocument(_info_markdown(rec, world_note, scales),
                                             media_type=rr.MediaType.MARKDOWN), static=True, recording=stream)
    return scales


def _log_scene(rec: Recording, stream: rr.RecordingStream, world: CapillaryFlow | None, scales: SceneScales,
               units: UnitSystem) -> None:
    """The 3D entities under /world: vessel, target, ABF, trajectory, direction and field arrows."""
    log_world(stream, vessel_mesh(world, units) if world is not None else None)
    log_targets(stream, rec.target_t, rec.target, units.to_si_length(float(rec.setting("sde.target_radius", 5.0))))
    log_poses(stream, rec.pose_t, rec.position, rec.orientation, rec.episode, scales)
    for key, ts, vec in (("direction", rec.direction_t, rec.direction), ("field", rec.field_t, rec.field_b)):
        log_arrows(stream, key, ts, vec, rec.pose_t, rec.position, scales)


def log_world(stream: rr.RecordingStream, mesh: VesselMesh | None) -> None:
    """The static part of /world: its drawing scale and the vessel surface (when there is one)."""
    rr.log("/world", rr.Transform3D(scale=VIEW_SCALE), static=True, recording=stream)
    if mesh is not None:
        rr.log(ENTITIES["vessel"], rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.triangles,
                                             vertex_normals=mesh.normals, albedo_factor=[205, 90, 90, 70]),
               static=True, recording=stream)


def log_membranes(stream: rr.RecordingStream, frames: list[dict[str, np.ndarray]]) -> None:
    """The DPD world's red cells (``sim_node.worlds.dpd.membrane_frames``), one mesh per cell at each frame's
    time: their vertices (ncells, nv, 3) in metres, the triangles of one cell."""
    for frame in frames:
        x = frame["vertices_m"]
        nc, nv = x.shape[:2]
        tri = (frame["triangles"][None] + nv * np.arange(nc)[:, None, None]).reshape(-1, 3)
        t = float(frame["t_s"][0])
        stream.set_time(TIMELINE, duration=t)
        stream.set_time(IMPORT_TIMELINE, duration=t)
        rr.log(ENTITIES["membranes"], rr.Mesh3D(vertex_positions=x.reshape(-1, 3), triangle_indices=tri,
                                                albedo_factor=[200, 30, 40, 255]), recording=stream)


def log_targets(stream: rr.RecordingStream, t: np.ndarray, centers: np.ndarray, radius_m: float) -> None:
    """Target spheres of radius ``radius_m`` at stamps ``t`` (s), centres (M, 3) m."""
    if len(t):
        rr.send_columns(ENTITIES["target"], indexes=_times(t), columns=rr.Ellipsoids3D.columns(
            centers=centers, half_sizes=np.full((len(t), 3), radius_m), colors=np.tile([40, 200, 60, 110], (len(t), 1)),
            fill_mode=[rr.components.FillMode.Solid] * len(t)), recording=stream)


def log_poses(stream: rr.RecordingStream, t: np.ndarray, position: np.ndarray, orientation: np.ndarray,
              episode: np.ndarray, scales: SceneScales, before: tuple[np.ndarray, int] | None = None) -> None:
    """The ABF at each pose (stamps (N,) s, positions (N, 3) m, quaternions xyzw (N, 4), episodes (N,)) and one
    trajectory segment per step; ``before`` (position, episode) is the pose preceding t[0], so that a batch of
    a live run joins the one before it."""
    n = len(t)
    if not n:
        return
    half_sizes = np.tile(np.multiply(ABF_SHAPE, scales.abf_half_length_m), (n, 1))
    rr.send_columns(ENTITIES["abf"], indexes=_times(t), columns=rr.Ellipsoids3D.columns(
        centers=position, quaternions=orientation, half_sizes=half_sizes,
        colors=np.tile([250, 200, 40], (n, 1)), fill_mode=[rr.components.FillMode.Solid] * n), recording=stream)
    # One segment per step (from the previous pose), shown from the start to the cursor by the blueprint.
    prev_pos = np.roll(position, 1, axis=0)
    prev_ep = np.roll(episode, 1)
    if before is not None:
        prev_pos[0], prev_ep[0] = before
    same = prev_ep == episode
    same[0] &= before is not None
    seg = np.where(same[:, None, None], np.stack([prev_pos, position], axis=1), np.stack([position, position], axis=1))
    rr.send_columns(ENTITIES["trajectory"], indexes=_times(t), columns=rr.LineStrips3D.columns(
        strips=list(seg), colors=EPISODE_COLORS[episode % len(EPISODE_COLORS)],
        radii=[rr.Radius.ui_points(2.0)] * n), recording=stream)


#: Colour of each arrow entity.
ARROW_COLORS = {"direction": [40, 120, 250], "field": [170, 60, 220]}


def log_arrows(stream: rr.RecordingStream, key: str, ts: np.ndarray, vectors: np.ndarray, pose_t: np.ndarray,
               position: np.ndarray, scales: SceneScales) -> None:
    """Arrows ``key`` ('direction': unit vectors, 'field': tesla) at stamps ``ts``, starting at the ABF: the pose
    of the same stamp (or the latest before it) among ``pose_t``/``position``."""
    if not len(ts) or not len(pose_t):
        return
    scale = scales.direction_m if key == "direction" else scales.field_m_per_t
    k = np.clip(np.searchsorted(pose_t, ts, side="right") - 1, 0, len(pose_t) - 1)
    rr.send_columns(ENTITIES[key], indexes=_times(ts), columns=rr.Arrows3D.columns(
        origins=position[k], vectors=vectors * scale, colors=[ARROW_COLORS[key]] * len(ts)), recording=stream)


#: Style of each time series under /plots: (legend names, colours, extra SeriesLines arguments).
SERIES_STYLE = {
    "distance": {"names": "distance to target", "colors": [230, 60, 40]},
    "target_radius": {"names": "target radius", "colors": [40, 200, 60]},
    "speed": {"names": "per control step (noise dominated)", "colors": [150, 150, 150]},
    "speed_window": {"names": f"over {SPEED_WINDOW_STEPS} steps", "colors": [230, 60, 40]},
    # MinMax: zoomed out, an average of a 1 kHz rotation would draw a flat zero instead of its envelope.
    "field_plot": {"names": ["Bx", "By", "Bz"], "colors": [[220, 60, 60], [60, 180, 60], [60, 90, 230]],
                   "aggregation_policy": "MinMax"},
    "currents": {"aggregation_policy": "MinMax"},
}


def log_series_style(stream: rr.RecordingStream, key: str, **extra) -> None:
    rr.log(ENTITIES[key], rr.SeriesLines(**SERIES_STYLE[key], **extra), static=True, recording=stream)


def log_series(stream: rr.RecordingStream, key: str, t: np.ndarray, values: np.ndarray) -> None:
    """Samples of the time series ``key`` (distance in um, speed in mm/s, B in mT, currents in A) at ``t`` s."""
    if len(t):
        rr.send_columns(ENTITIES[key], indexes=_times(t), columns=rr.Scalars.columns(scalars=values),
                        recording=stream)


def _log_plots(rec: Recording, stream: rr.RecordingStream, units: UnitSystem) -> None:
    """Time series under /plots: distance to target (um), speed (mm/s), B (mT), coil currents (A)."""
    dist = rec.distance_to_target()
    ok = np.isfinite(dist)
    if ok.any():
        radius_um = units.to_si_length(float(rec.setting("sde.target_radius", 5.0))) * 1e6
        for key, values in (("distance", dist[ok] * 1e6), ("target_radius", np.full(ok.sum(), radius_um))):
            log_series_style(stream, key)
            log_series(stream, key, rec.pose_t[ok], values)
    for key, window in (("speed", 1), ("speed_window", SPEED_WINDOW_STEPS)):
        ts, speed = rec.speed(window)
        if len(ts):
            log_series_style(stream, key)
            log_series(stream, key, ts, speed * 1e3)
    if len(rec.field_t):
        log_series_style(stream, "field_plot")
        log_series(stream, "field_plot", rec.field_t, rec.field_b * 1e3)
    if len(rec.coils_t):
        log_series_style(stream, "currents", names=rec.coil_names)
        log_series(stream, "currents", rec.coils_t, rec.currents)


def episode_line(event: dict) -> tuple[str, str]:
    """(text, level) of an /abf/episode event (episode, outcome, elapsed s, distance_to_target m, steps)."""
    if event["outcome"] == "started":
        return (f"episode {event['episode']} started, {event['distance_to_target'] * 1e6:.1f} um from the target",
                "INFO")
    return (f"episode {event['episode']}: {event['outcome']} after {event['elapsed'] * 1e3:.2f} ms "
            f"({event['steps']} steps), {event['distance_to_target'] * 1e6:.2f} um from the target",
            "INFO" if event["outcome"] == "reached" else "WARN")


def log_texts(stream: rr.RecordingStream, stamps: list[float], texts: list[str], levels: list[str]) -> None:
    """Lines of the text log /outcome at ``stamps`` s (sorted here, stably)."""
    if texts:
        order = np.argsort(stamps, kind="stable")
        rr.send_columns(ENTITIES["outcome"], indexes=_times(np.asarray(stamps)[order]),
                        columns=rr.TextLog.columns(text=[texts[i] for i in order], level=[levels[i] for i in order]),
                        recording=stream)


def _log_events(rec: Recording, stream: rr.RecordingStream) -> None:
    """The text log /outcome: episode starts and ends, coil-driver state changes, and a cut-short warning."""
    texts, levels, stamps = [], [], []
    for e in rec.events:
        text, level = episode_line(e)
        texts.append(text)
        levels.append(level)
        stamps.append(e["t"])
    for t_state, state in rec.coil_states:
        texts.append(f"coil driver {state}")
        levels.append("INFO" if state == "ACTIVE" else "WARN")
        stamps.append(t_state)
    if not rec.complete:
        texts.append(f"recording cut short ({rec.cut_reason}): no summary section; the data end here")
        levels.append("ERROR")
        stamps.append(float(rec.pose_t[-1]) if len(rec.pose_t) else 0.0)
    log_texts(stream, stamps, texts, levels)


def write_rrd(rec: Recording, out: str | Path, world: CapillaryFlow | None, world_note: str = "",
              native_import: bool = True, membranes: list[dict[str, np.ndarray]] | None = None) -> Path:
    """The replay of ``rec`` as an .rrd file (with its blueprint), written headlessly; ``membranes``: the DPD
    world's red cell frames to draw as meshes."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stream = rr.RecordingStream("abf-replay", recording_id=recording_id(rec.path))
    stream.save(out, default_blueprint=blueprint(rec, scales_for(rec, world)))
    log_recording(rec, stream, world, world_note, native_import=native_import)
    if membranes:
        log_membranes(stream, membranes)
    stream.flush()
    stream.disconnect()
    return out
