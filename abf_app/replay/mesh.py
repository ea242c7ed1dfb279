"""The vessel wall as a triangle mesh: the SDF's zero level set (marching cubes), in metres, cached on disk.

Extracting the surface of the full retina (576 x 528 x 24 samples) takes seconds, and every replay of a run in
the same world needs the same mesh, so it is cached under the world cache, keyed by a hash of the SDF itself
(a rebuilt world gets a new mesh). Vessels that leave the grid through a domain face stay open there, which is
where the inlet and outlet connect periodically.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from skimage.measure import marching_cubes

from abf_ros.errors import GeometryError
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.units import PAPER_UNITS, UnitSystem

#: Bumped when the extraction changes, so stale cached meshes are not reused.
MESH_VERSION = 2
#: Above this many grid samples the SDF is read every other sample, which keeps the mesh near a million
#: triangles (comfortable for the viewer) while staying finer than the smallest vessel radius.
COARSEN_ABOVE = 4_000_000


@dataclass(frozen=True)
class VesselMesh:
    vertices: np.ndarray
    """Vertex positions, shape (V, 3), metres, in the capillary frame."""
    triangles: np.ndarray
    """Vertex indices of each triangle, shape (T, 3), uint32."""
    normals: np.ndarray
    """Unit vertex normals, shape (V, 3), pointing out of the vessels."""


def _cache_dir() -> Path:
    from abf_ros.geometry.catalog import cache_dir

    return cache_dir() / "meshes"


def mesh_key(world: CapillaryFlow, step: int, units: UnitSystem) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(world.sdf).tobytes())
    h.update(repr((world.grid.to_dict(), step, units.length_m, MESH_VERSION)).encode())
    return h.hexdigest()[:20]


def vessel_mesh(world: CapillaryFlow, units: UnitSystem = PAPER_UNITS, cache: bool = True) -> VesselMesh:
    """The zero level set of ``world.sdf`` in metres (cached unless ``cache`` is False)."""
    step = 2 if world.sdf.size > COARSEN_ABOVE else 1
    path = _cache_dir() / f"{world.name}-{mesh_key(world, step, units)}.npz"
    if cache and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return VesselMesh(z["vertices"], z["triangles"], z["normals"])
    if not (world.sdf.min() < 0.0 < world.sdf.max()):
        raise GeometryError(f"world {world.name!r} has no vessel wall: sdf spans [{world.sdf.min():.3g}, "
                            f"{world.sdf.max():.3g}], which does not cross 0")
    h = world.grid.spacing
    verts, faces, normals, _ = marching_cubes(world.sdf, level=0.0, spacing=(h, h, h), step_size=step,
                                              allow_degenerate=False)
    # skimage's normals point down the SDF's gradient, into the vessels; the viewer looks at them from outside.
    mesh = VesselMesh(vertices=((verts + world.grid.lower) * units.length_m).astype(np.float32),
                      triangles=faces.astype(np.uint32), normals=(-normals).astype(np.float32))
    if cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, vertices=mesh.vertices, triangles=mesh.triangles, normals=mesh.normals)
        os.replace(tmp, path)
    return mesh
