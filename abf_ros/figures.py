"""abf-figures: regenerate every figure of the paper that the implemented features allow, into one folder.

Each figure is a PNG plus the numbers behind it (CSV/JSON), and ``index.json`` / ``index.md`` list them all
with the comparison to the paper's number, or say which figure is missing and why. The figures of one run
come from a recording (``abf_ros.replay.figures``); the others come from the parts that own them (the world's
SDF and velocity slices, the evaluation, the training curves, the DPD validation), called or read here, never
recomputed here.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from abf_ros.errors import AbfError
from abf_ros.replay.figures import FigureResult, recording_figures
from abf_ros.replay.recording import Recording, load_world, read_recording, world_of

#: Where the parts that own a figure leave their results.
BENCH_RESULTS = Path("bench/results")
RUNS = Path("runs")
RECORDINGS = Path("recordings")


class Missing(Exception):
    """A figure's ingredients do not exist (yet): the message says which and why."""


@dataclass
class Context:
    out: Path
    recording: Recording | None
    world: object | None
    """The CapillaryFlow of the recording (or of --world), None if unavailable."""
    world_note: str
    root: Path
    """The repository (or working) folder that bench/results, runs/ and recordings/ are relative to."""


@dataclass(frozen=True)
class Source:
    """One figure (or group) of the paper and the function that produces it."""

    name: str
    paper: str
    make: Callable[[Context], list[FigureResult]]


def _from_recording(ctx: Context) -> list[FigureResult]:
    if ctx.recording is None:
        raise Missing("no recording: pass --recording FILE.mcap, or let abf-figures make one (drop --no-run)")
    return recording_figures(ctx.recording, ctx.world, ctx.out)


def _world_slices(ctx: Context) -> list[FigureResult]:
    if ctx.world is None:
        raise Missing(f"no world to slice ({ctx.world_note})")
    try:
        from abf_ros.geometry.figures import slice_z, world_figures
    except ImportError as e:
        raise Missing(f"abf_ros.geometry.figures is not available ({e})") from e
    world = ctx.world
    z = float(np.clip(12.0, world.grid.lower[2], world.grid.upper[2]))
    paths = world_figures(world, ctx.out, z=z)
    x, y, sdf, vel = slice_z(world, z)
    inside = sdf < 0
    data = ctx.out / f"world_slice_z{z:g}.npz"
    np.savez_compressed(data, x=x, y=y, sdf=sdf, velocity=vel)
    speed = np.linalg.norm(vel, axis=-1)[inside]
    numbers = {"world": world.name, "z": z, "grid_shape": list(world.grid.shape), "spacing": world.grid.spacing,
               "fraction_inside": float(inside.mean()), "sdf_min": float(sdf.min()), "sdf_max": float(sdf.max()),
               "max_speed_U_in": float(speed.max()) if speed.size else None,
               "mean_speed_U_in": float(speed.mean()) if speed.size else None}
    shape = "x".join(str(n) for n in world.grid.shape)
    sdf_cmp = (f"SDF slice z = {z:g} of {world.name} ({shape}, {100 * numbers['fraction_inside']:.1f}% inside); "
               f"paper: retinal network of Ghassemi et al. 2015, 576x528x24, slice z = 12")
    vel_cmp = (f"Stokes velocity at z = {z:g}: max |u| = {numbers['max_speed_U_in'] or 0:.2f} U_in; paper: unit inlet "
               f"velocity, no-slip walls (Aphros)")
    json_path = ctx.out / f"world_slice_z{z:g}.json"
    json_path.write_text(json.dumps({**numbers, "comparison_sdf": sdf_cmp, "comparison_velocity": vel_cmp},
                                    indent=2))
    by_kind = {p.name.split("_z")[0]: p for p in paths}
    out = [FigureResult("sdf_slice", "supplementary Fig. 'sdf': SDF slice z = 12 with its zero isoline", sdf_cmp,
                        str(by_kind.get("sdf", "")), [str(data), str(json_path)])]
    for comp in ("x", "y"):
        out.append(FigureResult(f"velocity_{comp}", f"supplementary Fig. 'vel': Stokes velocity u_{comp} slice",
                                vel_cmp, str(by_kind.get(f"velocity_{comp}", "")), [str(data), str(json_path)]))
    return out


def _copy(src: Path, dst_dir: Path) -> str:
    dst = dst_dir / src.name
    shutil.copyfile(src, dst)
    return str(dst)


def _dpd_fig2(ctx: Context) -> list[FigureResult]:
    results = ctx.root / BENCH_RESULTS
    numbers, png = results / "dpd_abf_validation.json", results / "dpd_abf_speed_vs_frequency.png"
    if not numbers.is_file() or not png.is_file():
        raise Missing(f"no DPD sweep results ({numbers} and {png}); run bench/dpd_validation.py --part abf, then "
                      f"--part figure (GPU, sim_node/worlds/dpd)")
    d = json.loads(numbers.read_text())
    err = d.get("max_relative_error_below_step_out")
    dpd_hz, exp_hz = d["fit_dpd"]["step_out_hz"], d["fit_experiment"]["step_out_hz"]
    cmp = (f"ABF speed vs frequency (DPD): step-out {dpd_hz:.1f} Hz, max error below step-out "
           f"{'n/a' if err is None else f'{100 * err:.0f}%'}; paper: DPD matches Mhanna et al. 2014, step-out "
           f"{exp_hz:.1f} Hz (fit to the experiments)")
    return [FigureResult("dpd_speed_vs_frequency", "main text Fig. 2: ABF swimming speed against field frequency",
                         cmp, _copy(png, ctx.out), [_copy(numbers, ctx.out)])]


def _training(ctx: Context) -> list[FigureResult]:
    logs = sorted((ctx.root / RUNS).glob("*/metrics.jsonl"), key=lambda p: p.stat().st_mtime)
    if not logs:
        raise Missing(f"no training run under {ctx.root / RUNS} (abf-train writes runs/<world>-vracer-seed<seed>/"
                      f"metrics.jsonl)")
    try:
        from policy_node.rl.train import plot_training
    except ImportError as e:
        raise Missing(f"policy_node.rl.train.plot_training is not available ({e})") from e
    log = logs[-1]
    summary_path = log.with_name("metrics.json")
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    rate = _find(summary, "success_rate")
    cmp = (f"V-RACER training ({log.parent.name}): final evaluation success "
           f"{'n/a' if rate is None else f'{100 * rate:.0f}%'}; paper: 10,000 episodes of about 500 experiences, "
           f"then 100% success at D = D_sim")
    png = plot_training(log, ctx.out / "training_curves.png", title=cmp.replace("; paper:", "\npaper:"))
    data = [_copy(log, ctx.out)] + ([_copy(summary_path, ctx.out)] if summary_path.is_file() else [])
    return [FigureResult("training_curves", "training of the policy (V-RACER, Korali in the paper)", cmp, str(png),
                         data)]


def _find(d: object, key: str) -> float | None:
    """The first number under ``key`` anywhere in a nested dict (metrics summaries nest it differently)."""
    if isinstance(d, dict):
        for k, v in d.items():
            if k.endswith(key) and isinstance(v, int | float):
                return float(v)
        for v in d.values():
            found = _find(v, key)
            if found is not None:
                return found
    return None


def _evaluation(ctx: Context) -> list[FigureResult]:
    raise Missing("policy_node/evaluation.py (success rate vs noise D/D_sim, Fig. 8; 100 tracer and swimmer "
                  "trajectories, Fig. 7) does not exist yet")


SOURCES: tuple[Source, ...] = (
    Source("run", "main Fig. 7/9, supplementary comparison and DPD-trajectory figures (one recorded run)",
           _from_recording),
    Source("world", "supplementary SDF and velocity slices", _world_slices),
    Source("evaluation", "main Fig. 7 (100 trajectories) and Fig. 8 (success rate vs noise)", _evaluation),
    Source("training", "training curves", _training),
    Source("dpd", "main Fig. 2 (ABF speed vs frequency, DPD)", _dpd_fig2),
)


def _newest_recording(root: Path) -> Path | None:
    found = sorted((root / RECORDINGS).glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def _make_recording(out: Path, geometry: str, policy: str) -> Path:
    """One episode with abf-run, in a child process (this library never imports rclpy)."""
    path = out / f"run_{geometry}_{Path(policy).stem}.mcap"
    cmd = [sys.executable, "-m", "abf_ros.launch", "--geometry", geometry, "--policy", policy, "--output", str(path),
           "--quiet"]
    print(f"abf-figures: no recording given: running {' '.join(cmd[2:])}", file=sys.stderr)
    done = subprocess.run(cmd, capture_output=True, text=True)
    if not path.is_file():
        raise AbfError(f"abf-run made no recording (exit {done.returncode}): {done.stderr.strip()[-500:]}")
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="abf-figures",
        description="Regenerate the paper's figures that this project can make, into one folder: from a recorded "
                    "run, the trajectory over the network with the target circle, the distance to the target, the "
                    "ABF's z with the policy's p_z, and its speed; the world's SDF and velocity slices; and, where "
                    "their results exist, the evaluation, the training curves and the DPD speed-vs-frequency "
                    "figure. Every figure is a PNG plus its numbers (CSV/JSON), titled with the comparison to the "
                    "paper; index.md lists them and says why any is missing.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("figures"), help="Folder to write the figures into")
    p.add_argument("--recording", type=Path, default=None,
                   help="Recording (.mcap) for the figures of one run (default: the newest under recordings/, "
                        "else a fresh run)")
    p.add_argument("--no-run", dest="run", action="store_false",
                   help="Never start abf-run when there is no recording (skip the run's figures instead)")
    p.add_argument("--geometry", default="retina", help="World of the fresh run made when there is no recording")
    p.add_argument("--policy", default="greedy", help="Policy of the fresh run made when there is no recording")
    p.add_argument("--world", default=None, help="World for the slices and the run's background (default: the "
                   "recording's geometry, else --geometry)")
    p.add_argument("--root", type=Path, default=Path("."),
                   help="Folder holding bench/results, runs/ and recordings/ (the repository)")
    p.add_argument("--only", nargs="*", choices=[s.name for s in SOURCES], default=None,
                   help="Make only these groups")
    return p


def _write_index(out: Path, results: list[FigureResult]) -> None:
    (out / "index.json").write_text(json.dumps([r.to_dict() for r in results], indent=2))
    lines = ["# Figures", "", "| figure | paper | comparison | files |", "|---|---|---|---|"]
    for r in results:
        files = ", ".join(Path(f).name for f in ([r.png] if r.png else []) + r.data)
        what = r.comparison if r.status == "written" else f"**missing**: {r.reason}"
        lines.append(f"| {r.name} | {r.paper} | {what} | {files} |")
    (out / "index.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    wanted = [s for s in SOURCES if args.only is None or s.name in args.only]
    rec, world, note = None, None, ""
    try:
        path = args.recording or _newest_recording(args.root)
        if path is None and args.run and any(s.name == "run" for s in wanted):
            path = _make_recording(out, args.geometry, args.policy)
        rec = read_recording(path) if path is not None else None
        if args.world:
            world, note = load_world(args.world), f"world {args.world!r}"
        elif rec is not None:
            world, note = world_of(rec), f"world of {rec.path.name}"
        else:
            world, note = load_world(args.geometry), f"world {args.geometry!r}"
    except AbfError as e:
        note = str(e)
        print(f"abf-figures: warning: {e}", file=sys.stderr)
    ctx = Context(out=out, recording=rec, world=world, world_note=note, root=args.root)
    results: list[FigureResult] = []
    for source in wanted:
        try:
            results += source.make(ctx)
        except Missing as e:
            results.append(FigureResult(source.name, source.paper, "", status="skipped", reason=str(e)))
    _write_index(out, results)
    for r in results:
        if r.status == "written":
            print(f"{r.name}: {Path(r.png).name if r.png else '-'}: {r.comparison}", file=sys.stderr)
        else:
            print(f"{r.name}: MISSING: {r.reason}", file=sys.stderr)
    print(f"abf-figures: {sum(r.status == 'written' for r in results)} figures in {out} (index.md lists them)",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
