"""Red cell meshes of a DPD run as files, one .npz per control step, for the replay (``abf-replay
--membranes``): ``membranes_<episode>_<time in ns>.npz`` with ``t_s`` (1,), the simulation time of the step's end
on the loop's clock (the pose stamps'), ``vertices_m`` (ncells, nv, 3) float32 in metres in the frame of the
published pose, and ``triangles`` (nt, 3) of one cell. numpy only, so the replay reads them without Warp.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_frame(folder: Path, episode: int, t_s: float, vertices_m: np.ndarray, triangles: np.ndarray) -> Path:
    """One frame, written aside and renamed (a kill mid-write leaves no half file)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"membranes_{int(episode):05d}_{round(t_s * 1e9):016d}.npz"
    part = path.with_name(path.name + ".part")
    with open(part, "wb") as fh:
        np.savez(fh, t_s=np.array([t_s]), vertices_m=np.asarray(vertices_m, dtype=np.float32),
                 triangles=np.asarray(triangles, dtype=np.int32))
    part.replace(path)
    return path


def read_frames(folder: Path) -> list[dict[str, np.ndarray]]:
    """The frames under ``folder`` in episode and time order."""
    frames = []
    for path in sorted(Path(folder).glob("membranes_*.npz")):
        with np.load(path, allow_pickle=False) as z:
            frames.append({k: z[k] for k in z.files})
    return frames
