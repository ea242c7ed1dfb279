"""abf-replay: open any abf-ros recording in the Rerun viewer, or write it as an .rrd file.

The viewer is started as ``rerun --bind 127.0.0.1`` on the written .rrd: rerun-sdk 0.41's own ``spawn()``
passes no bind address and the viewer's gRPC server would listen on 0.0.0.0, which this project never allows.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

from abf_app.replay.scene import recording_id, write_rrd
from abf_ros.cli import Parser, add_geometry_argument, fail, writable_file
from abf_ros.errors import AbfError
from abf_ros.recording.reader import load_world, newest_recording, read_recording, world_of
from sim_node.worlds.dpd.membrane_frames import read_frames

#: The only address a viewer of ours listens on.
BIND = "127.0.0.1"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="abf-replay",
        description="Replay an abf-ros recording (.mcap) in the Rerun viewer: the vessel surface, the target, the "
                    "ABF's pose and trajectory, the commanded direction and the field B(t) as arrows, distance to "
                    "target, speed and B plots, and the episode outcome, on the simulation-time timeline sim_time, "
                    "in a ready-made layout. Raw messages are imported too (Rerun's own MCAP importer). Works on "
                    "recordings cut short by a crash (shown up to their last complete chunk, and flagged). The "
                    "viewer listens on 127.0.0.1 only. With --save, writes the .rrd file and opens nothing.",
    )
    parser.add_argument("recording", type=Path, nargs="?", default=None,
                        help="The .mcap file written by abf-run or abf-record (default: the newest under "
                             "recordings/)")
    parser.add_argument("--save", type=Path, default=None, metavar="OUT.rrd",
                        help="Write the replay to this .rrd file (headless) instead of opening the viewer; open it "
                             "later with `rerun --bind 127.0.0.1 OUT.rrd`")
    add_geometry_argument(parser, default=None,
                          help="Network to draw the vessels from, a catalog name or a saved world .npz (default: "
                               "the 'geometry' in the recording's config metadata)")
    parser.add_argument("--no-world", action="store_true", help="Do not draw the vessel surface")
    parser.add_argument("--membranes", type=Path, default=None, metavar="DIR",
                        help="Draw the red blood cells of a DPD run with blood as meshes: the folder its "
                             "--dpd.membranes-dir wrote (one file per control step)")
    parser.add_argument("--no-raw", dest="raw", action="store_false",
                        help="Leave out Rerun's import of the raw topics (smaller file; derived entities only)")
    parser.add_argument("--port", default="auto",
                        help="Port of the viewer's gRPC server on 127.0.0.1 (default 'auto': a free one)")
    return parser


def _world(args, rec):
    """(world or None, a line saying where it came from)."""
    if args.no_world:
        return None, "vessel surface not drawn (--no-world)"
    if args.geometry:
        return load_world(args.geometry), f"vessels of world {args.geometry!r} (--geometry)"
    try:
        return world_of(rec), f"vessels of world {rec.config.get('geometry')!r} (from the recording's config)"
    except AbfError as e:
        print(f"abf-replay: warning: {e}; replaying without the vessel surface", file=sys.stderr)
        return None, f"vessel surface not drawn: {e}"


def _viewer_cache(rec_path: Path) -> Path:
    from abf_ros.geometry.catalog import cache_dir

    return cache_dir() / "replay" / f"{rec_path.stem}-{recording_id(rec_path)[:12]}.rrd"


def viewer_command(rrd: Path | None, port: str = "auto", serve_only: bool = False) -> list[str]:
    """The command that opens ``rrd`` (or awaits a stream) in a Rerun viewer whose gRPC server listens on
    127.0.0.1 only; ``serve_only``: that gRPC server without a window (it buffers for a viewer started later)."""
    here = Path(sys.executable).with_name("rerun")
    found = str(here) if here.is_file() else shutil.which("rerun")
    if not found:
        raise AbfError("the `rerun` viewer executable was not found next to this Python or on PATH "
                       "(pip install rerun-sdk==0.41.0)")
    return [found, "--bind", BIND, "--port", str(port), *(["--serve-grpc"] if serve_only else []),
            *([str(rrd)] if rrd is not None else [])]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.save is not None:
        try:
            writable_file("--save", args.save)
        except AbfError as e:
            fail("abf-replay", e)
    if args.recording is None:
        args.recording, skipped = newest_recording()
        for line in skipped:
            print(f"abf-replay: {line}", file=sys.stderr)
        if args.recording is None:
            parser.error("no recording given and no finished run under recordings/ (run abf-run first)")
        print(f"abf-replay: replaying the newest finished recording, {args.recording}", file=sys.stderr)
    try:
        rec = read_recording(args.recording)
        if not rec.complete:
            print(f"abf-replay: {args.recording} was cut short ({rec.cut_reason}); replaying its "
                  f"{sum(rec.counts.values())} readable messages", file=sys.stderr)
        world, note = _world(args, rec)
        out = args.save if args.save is not None else _viewer_cache(rec.path)
        frames = None
        if args.membranes is not None:
            frames = read_frames(args.membranes)
            if not frames:
                raise AbfError(f"--membranes {args.membranes}: no membranes_*.npz frames there")
        write_rrd(rec, out, world, note, native_import=args.raw, membranes=frames)
    except AbfError as e:
        print(f"abf-replay: error: {e}", file=sys.stderr)
        return 2
    for line in rec.outcome_lines():
        print(line, file=sys.stderr)
    if args.save is not None:
        print(f"abf-replay: wrote {out} (open with: rerun --bind {BIND} {out})", file=sys.stderr)
        return 0
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"abf-replay: no display here (DISPLAY and WAYLAND_DISPLAY unset): the replay is at {out}; copy it to "
              f"a machine with a screen and open it with `rerun --bind {BIND} {out.name}`, or use --save",
              file=sys.stderr)
        return 2
    try:
        cmd = viewer_command(out, args.port)
    except AbfError as e:
        print(f"abf-replay: error: {e}; the replay is at {out}", file=sys.stderr)
        return 2
    print(f"abf-replay: opening {out} in the Rerun viewer (listening on {BIND} only)", file=sys.stderr)
    subprocess.Popen(cmd, start_new_session=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
