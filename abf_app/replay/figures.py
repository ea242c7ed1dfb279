"""The paper's figures that one recorded run can regenerate, each as a PNG plus the numbers behind it.

From any recording (any world, any policy): the trajectory over the network (seen from above) with the target circle
(main text, Fig. 7 and 9), the distance to the target against time (supplementary, comparison of DPD and the
reduced-order model), the ABF's z with the commanded direction's z and the vessel's vertical extent, and the
speed against time (supplementary, DPD trajectory figure). Lengths are shown in um and speeds in mm/s through
``abf_ros.units`` (1 unit = 1 um, U_in = 1 mm/s), times in ms. Each title states the paper's claim or number
next to ours, so a reader sees the comparison without opening the paper.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from abf_ros.geometry.world import CapillaryFlow  # noqa: E402
from abf_ros.recording.reader import SPEED_WINDOW_STEPS, Recording  # noqa: E402
from abf_ros.units import PAPER_UNITS, UnitSystem  # noqa: E402

#: Trajectory colour per episode (the first red, as in the paper).
EPISODE_COLORS = ("tab:red", "tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")
#: Metres to micrometres and m/s to mm/s, the units lengths and speeds are plotted in.
UM = 1e6
MM_S = 1e3


@dataclass
class FigureResult:
    """One figure of the set: where it is, what it shows and how it compares with the paper."""

    name: str
    paper: str
    """Which figure of the paper this regenerates."""
    comparison: str
    """Ours against the paper's number or claim, one line (also the figure's title)."""
    png: str = ""
    data: list[str] = field(default_factory=list)
    """Files with the numbers behind the figure (CSV and JSON)."""
    status: str = "written"
    """'written' or 'skipped'."""
    reason: str = ""
    """Why the figure was skipped."""

    def to_dict(self) -> dict:
        return asdict(self)


def _write_csv(path: Path, header: list[str], columns: list[np.ndarray]) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in zip(*columns, strict=True):
            w.writerow([f"{v:.9g}" if isinstance(v, float | np.floating) else v for v in row])
    return path


def _write_json(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data, indent=2, default=float))
    return path


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return str(path)


def _title(ax, comparison: str, extra: str = "") -> None:
    """Ours on the first line, the paper's on the second (the comparison string reads 'ours; paper: ...')."""
    ax.set_title(comparison.replace("; paper:", "\npaper:") + (f"\n{extra}" if extra else ""), fontsize=9)


def _ended(rec: Recording) -> dict | None:
    ends = [e for e in rec.events if e["outcome"] != "started"]
    return ends[-1] if ends else None


def _outcome_phrase(rec: Recording) -> str:
    e = _ended(rec)
    if e is None:
        return "no episode ended" + ("" if rec.complete else " (recording cut short)")
    return f"{e['outcome']} after {e['elapsed'] * 1e3:.1f} ms"


def trajectory_figure(rec: Recording, world: CapillaryFlow | None, out_dir: Path,
                      units: UnitSystem = PAPER_UNITS) -> FigureResult:
    """The ABF's path over the network seen from above, with the target circle (Fig. 7 / Fig. 9)."""
    res = FigureResult("trajectory", "main text Fig. 7 (reduced order) and Fig. 9 (blood): trajectory to the target",
                       "")
    if not len(rec.pose_t):
        res.status, res.reason = "skipped", "the recording has no /abf/pose message"
        return res
    x = rec.position * UM
    tgt = rec.target[-1] * UM if len(rec.target) else None
    radius = units.to_si_length(float(rec.setting("sde.target_radius", 5.0))) * UM
    paper = "paper: the RL swimmer reaches the target (100% at D = D_sim)"
    res.comparison = f"Trajectory ({rec.config.get('policy', '?')}): {_outcome_phrase(rec)}; {paper}"
    fig, ax = plt.subplots(figsize=(7, 5.5))
    if world is not None:
        # The network seen from above: a point (x, y) is shaded if the vessels pass over it at any height, so the
        # 3D path, projected, stays on the drawn network even where a vessel dips in z.
        g = world.grid
        xs, ys = (g.axis(i) * units.length_m * UM for i in (0, 1))
        top = world.sdf.min(axis=2).T * units.length_m * UM
        ax.contourf(xs, ys, (top < 0).astype(float), levels=[0.5, 1.5], colors=["#f3dcdc"])
        ax.contour(xs, ys, top, levels=[0.0], colors="k", linewidths=0.8)
    starts = np.flatnonzero(np.concatenate([[True], np.diff(rec.episode) != 0]))
    for i, s in enumerate(starts):
        e = starts[i + 1] if i + 1 < len(starts) else len(x)
        ax.plot(x[s:e, 0], x[s:e, 1], "-", color=EPISODE_COLORS[i % len(EPISODE_COLORS)], lw=1.2,
                label="ABF trajectory" + (" (one colour per episode)" if len(starts) > 1 else "") if i == 0 else None)
        ax.plot(x[s, 0], x[s, 1], "o", color="tab:blue", ms=5, label="start" if i == 0 else None)
    if tgt is not None:
        ax.add_patch(plt.Circle((tgt[0], tgt[1]), radius, fill=False, color="tab:red", lw=1.5))
        ax.plot([], [], "o", mfc="none", color="tab:red", label=f"target (radius {radius:g} um)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.legend(loc="best", fontsize=8)
    _title(ax, res.comparison, "network seen from above (vessels shaded, walls black)" if world is not None else "")
    res.png = _save(fig, out_dir / "trajectory.png")
    res.data = [str(_write_csv(out_dir / "trajectory.csv", ["t_ms", "episode", "x_um", "y_um", "z_um"],
                               [rec.pose_t * 1e3, rec.episode, x[:, 0], x[:, 1], x[:, 2]])),
                str(_write_json(out_dir / "trajectory.json", {
                    "recording": str(rec.path), "complete": rec.complete, "outcome": _ended(rec),
                    "target_um": None if tgt is None else tgt.tolist(), "target_radius_um": radius,
                    "comparison": res.comparison}))]
    return res


def distance_figure(rec: Recording, out_dir: Path, units: UnitSystem = PAPER_UNITS) -> FigureResult:
    """Distance to the target against time (supplementary: DPD vs reduced-order comparison)."""
    res = FigureResult("distance_to_target", "supplementary Fig. 'comparison': distance to the target against time",
                       "")
    d = rec.distance_to_target() * UM
    ok = np.isfinite(d)
    if not ok.any():
        res.status, res.reason = "skipped", "no pose was recorded after a target"
        return res
    t_ms = rec.pose_t * 1e3
    radius = units.to_si_length(float(rec.setting("sde.target_radius", 5.0))) * UM
    t_max_ms = units.to_si_time(float(rec.setting("sde.t_max", 500.0))) * 1e3
    res.comparison = (f"Distance to target: {d[ok][0]:.0f} -> {d[ok][-1]:.1f} um, {_outcome_phrase(rec)} "
                      f"(T_max = {t_max_ms:.0f} ms); paper: DPD and reduced order take similar times")
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t_ms[ok], d[ok], color="tab:red", label="ABF (this run)")
    ax.axhline(radius, color="tab:green", ls="--", lw=1, label=f"target radius delta = {radius:g} um")
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("distance to target (um)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    _title(ax, res.comparison)
    res.png = _save(fig, out_dir / "distance_to_target.png")
    res.data = [str(_write_csv(out_dir / "distance_to_target.csv", ["t_ms", "distance_um"], [t_ms[ok], d[ok]])),
                str(_write_json(out_dir / "distance_to_target.json", {
                    "initial_um": float(d[ok][0]), "final_um": float(d[ok][-1]), "target_radius_um": radius,
                    "outcome": _ended(rec), "t_max_ms": t_max_ms, "comparison": res.comparison}))]
    return res


def comparison_figure(recs: list[Recording], out_dir: Path, units: UnitSystem = PAPER_UNITS) -> FigureResult:
    """Distance to the target against time for several runs (supplementary: DPD, solid, vs reduced order, dashed)."""
    res = FigureResult("comparison", "supplementary Fig. 'comparison': DPD (solid) and reduced order (dashed) "
                       "distance to the target against time", "")
    fig, ax = plt.subplots(figsize=(7, 4))
    parts, table = [], {}
    for i, rec in enumerate(recs):
        d = rec.distance_to_target() * UM
        ok = np.isfinite(d)
        if not ok.any():
            continue
        world = str(rec.metadata.get("run", {}).get("world", rec.config.get("world", "?")))
        label = f"{world} / {rec.config.get('policy', '?')} ({rec.path.stem})"
        ax.plot(rec.pose_t[ok] * 1e3, d[ok], "--" if world == "sde" else "-", color=EPISODE_COLORS[i % 6],
                label=label)
        parts.append(f"{world} {_outcome_phrase(rec)}")
        table[label] = {"t_ms": (rec.pose_t[ok] * 1e3).tolist(), "distance_um": d[ok].tolist(),
                        "outcome": _ended(rec)}
    if not table:
        plt.close(fig)
        res.status, res.reason = "skipped", "none of the recordings has a pose after a target"
        return res
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("distance to target (um)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    res.comparison = f"Distance to target: {', '.join(parts)}; paper: similar trajectories and times in both models"
    _title(ax, res.comparison)
    res.png = _save(fig, out_dir / "comparison.png")
    res.data = [str(_write_json(out_dir / "comparison.json", {"runs": table, "comparison": res.comparison}))]
    return res


def _vessel_z_extent(world: CapillaryFlow, xy_m: np.ndarray, units: UnitSystem) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest z (um) inside the vessels on the vertical line through each (x, y) (given in m)."""
    g = world.grid
    zs = np.linspace(g.lower[2], g.upper[2], 8 * g.shape[2])  # finer than the grid: the wall is interpolated
    xy = xy_m / units.length_m
    pts = np.concatenate([np.repeat(xy[:, None, :], len(zs), axis=1),
                          np.broadcast_to(zs[None, :, None], (len(xy), len(zs), 1))], axis=2)
    inside = world.sdf_at(pts) < 0
    lo = np.where(inside.any(1), zs[np.argmax(inside, axis=1)], np.nan)
    hi = np.where(inside.any(1), zs[len(zs) - 1 - np.argmax(inside[:, ::-1], axis=1)], np.nan)
    return lo * units.length_m * UM, hi * units.length_m * UM


def z_figure(rec: Recording, world: CapillaryFlow | None, out_dir: Path,
             units: UnitSystem = PAPER_UNITS) -> FigureResult:
    """ABF z against time with the commanded direction's z and the vessel's vertical extent (supp. DPD figure)."""
    res = FigureResult("z_vs_time", "supplementary Fig. 'dpd_traj_z' (left): ABF z and the policy's p_z", "")
    if not len(rec.pose_t):
        res.status, res.reason = "skipped", "the recording has no /abf/pose message"
        return res
    t_ms = rec.pose_t * 1e3
    z = rec.position[:, 2] * UM
    fig, ax = plt.subplots(figsize=(7, 4))
    lo = hi = None
    if world is not None:
        lo, hi = _vessel_z_extent(world, rec.position[:, :2], units)
        ax.fill_between(t_ms, lo, hi, color="0.9", label="vessel (inside) at the ABF's x, y")
        ax.plot(t_ms, 0.5 * (lo + hi), "k--", lw=0.8, label="vessel centre")
    ax.plot(t_ms, z, color="tab:red", label="ABF z")
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("z (um)")
    ax2 = ax.twinx()
    if len(rec.direction_t):
        step = max(1, len(rec.direction_t) // 60)
        td = rec.direction_t[::step] * 1e3
        pz = rec.direction[::step, 2]
        ax2.quiver(td, np.zeros_like(td), np.zeros_like(td), pz, angles="uv", scale_units="y", scale=1, width=0.003,
                   color="tab:blue", alpha=0.7)
        ax2.plot([], [], color="tab:blue", label="p_z (arrows, right axis)")
        ax2.set_ylim(-1.05, 1.05)
        ax2.legend(loc="lower right", fontsize=8)
    ax2.set_ylabel("p_z of the commanded direction")
    ax.legend(loc="upper right", fontsize=8)
    off = None if lo is None else np.nanmean(np.abs(z - 0.5 * (lo + hi)))
    half = None if lo is None else np.nanmean(0.5 * (hi - lo))
    ours = f"mean |z - centre| = {off:.2f} um of a {half:.1f} um half-height" if off is not None else \
        f"z in [{z.min():.1f}, {z.max():.1f}] um"
    res.comparison = f"ABF z: {ours}; paper: the ABF stays near the vessel centre, off it at bifurcations"
    _title(ax, res.comparison)
    res.png = _save(fig, out_dir / "z_vs_time.png")
    k = np.clip(np.searchsorted(rec.direction_t, rec.pose_t, side="right") - 1, 0, max(len(rec.direction_t) - 1, 0))
    pz_at = rec.direction[k, 2] if len(rec.direction_t) else np.full(len(t_ms), np.nan)
    cols = [t_ms, z, pz_at] + ([lo, hi] if lo is not None else [])
    res.data = [str(_write_csv(out_dir / "z_vs_time.csv",
                               ["t_ms", "z_um", "p_z"] + (["vessel_z_low_um", "vessel_z_high_um"] if lo is not None
                                                          else []), cols)),
                str(_write_json(out_dir / "z_vs_time.json", {
                    "mean_abs_offset_from_centre_um": off, "mean_half_height_um": half, "comparison": res.comparison}))]
    return res


def speed_figure(rec: Recording, world: CapillaryFlow | None, out_dir: Path,
                 units: UnitSystem = PAPER_UNITS) -> FigureResult:
    """ABF speed against time, per step and over SPEED_WINDOW_STEPS, with the drift |u(x) + U p| (supp. DPD)."""
    res = FigureResult("speed_vs_time", "supplementary Fig. 'dpd_traj_z' (right): ABF speed against time", "")
    ts, v = rec.speed()
    if not len(ts):
        res.status, res.reason = "skipped", "fewer than two poses in one episode"
        return res
    swim = float(rec.setting("sde.swim_speed", 0.2))
    u_in = units.velocity_m_s * MM_S  # the mean inlet velocity, mm/s
    t_ms = rec.pose_t * 1e3
    w = SPEED_WINDOW_STEPS
    tw, v_w = rec.speed(w)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(ts * 1e3, v * MM_S, color="0.75", lw=0.6, label="per control step (noise dominated)")
    if len(tw):
        ax.plot(tw * 1e3, v_w * MM_S, color="tab:red", label=f"over {w} steps")
    drift = None
    if world is not None and len(rec.direction_t):
        x_sim = rec.position / units.length_m
        k = np.clip(np.searchsorted(rec.direction_t, rec.pose_t, side="right") - 1, 0, len(rec.direction_t) - 1)
        drift = u_in * np.linalg.norm(world.velocity_at(x_sim) + swim * rec.direction[k], axis=1)
        ax.plot(t_ms, drift, color="tab:blue", lw=1, label="|u(x) + U p| (deterministic drift)")
    ax.axhline(swim * u_in, color="tab:green", ls="--", lw=1, label=f"swim speed U = {swim:g} U_in")
    ax.set_xlabel("time (ms)")
    ax.set_ylabel(f"speed (mm/s; U_in = {u_in:g} mm/s)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    mean_w = float(np.mean(v_w) * MM_S) if len(tw) else float("nan")
    res.comparison = (f"ABF speed: mean {mean_w:.2f} mm/s over {w} steps (U = {swim:g} U_in swim + flow); paper: "
                      f"U = 0.2 U_in reduced order, about 1 mm/s in blood (DPD)")
    _title(ax, res.comparison)
    res.png = _save(fig, out_dir / "speed_vs_time.png")
    res.data = [str(_write_csv(out_dir / "speed_vs_time.csv", ["t_ms", "speed_per_step_mm_s"], [ts * 1e3, v * MM_S])),
                str(_write_json(out_dir / "speed_vs_time.json", {
                    "mean_speed_window_mm_s": mean_w, "window_steps": w, "swim_speed_U_in": swim,
                    "mean_drift_mm_s": None if drift is None else float(np.mean(drift)),
                    "comparison": res.comparison}))]
    return res


def recording_figures(rec: Recording, world: CapillaryFlow | None, out_dir: str | Path,
                      units: UnitSystem = PAPER_UNITS) -> list[FigureResult]:
    """Every figure of one run, written into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [trajectory_figure(rec, world, out_dir, units), distance_figure(rec, out_dir, units),
            z_figure(rec, world, out_dir, units), speed_figure(rec, world, out_dir, units)]
