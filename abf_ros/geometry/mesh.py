"""Import a triangle mesh of a vessel network (STL, OBJ, PLY) as an SDF world: the paper's own route.

The supplementary smooths the reconstructed mesh with a Laplacian filter, decimates it to 10% of its faces
(Meshlab) and samples its SDF on the periodic grid, merged with the inlet/outlet cylinders. Here trimesh does
the smoothing (volume-preserving Laplacian) and the quadric decimation (fast-simplification), and Warp's mesh
BVH answers the closest-point and ray queries on CPU or GPU.

A mesh must bound a volume: watertight (every edge shared by two faces) and free of self-intersections (no edge
pierces another face), otherwise inside and outside are not defined; both are checked before any sampling.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import warp as wp

from abf_ros import warp_init
from abf_ros.errors import ConfigError, GeometryError, check_range
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.tubes import SDF_BYTES_PER_CELL, check_grid_memory, complete_far_field

MESH_SUFFIXES = (".stl", ".obj", ".ply")


@dataclass(frozen=True)
class MeshPreprocess:
    """The paper's mesh clean-up before sampling."""

    smoothing_iterations: int = 10
    """Laplacian smoothing passes (volume-preserving); 0 skips smoothing."""
    keep_fraction: float = 0.1
    """Fraction of faces kept by quadric decimation (paper: 10%); 1 skips decimation."""
    scale: float = 1.0
    """Mesh units -> simulation length units (e.g. 1e6 for a mesh in metres at 1 unit = 1 um)."""

    def __post_init__(self) -> None:
        if not isinstance(self.smoothing_iterations, (int, np.integer)) or not 0 <= self.smoothing_iterations <= 1000:
            raise ConfigError("smoothing_iterations", self.smoothing_iterations, "an integer in [0, 1000]")
        check_range("keep_fraction", self.keep_fraction, 0.0, 1.0, lo_open=True)
        check_range("scale", self.scale, 0.0, None, lo_open=True)

    def to_dict(self) -> dict:
        return asdict(self)


def load_mesh(path: str | Path):
    """Read a mesh file into one trimesh.Trimesh (GeometryError for a missing, unreadable or empty file)."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise GeometryError(f"{path}: unknown mesh format {path.suffix!r} (expected {', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise GeometryError(f"no mesh file at {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds; all mean the same thing to the user
        raise GeometryError(f"{path}: cannot read the mesh: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise GeometryError(f"{path}: the file holds no triangles")
    return mesh


def check_closed(mesh, name: str = "mesh") -> None:
    """GeometryError unless ``mesh`` is watertight, consistently wound and free of self-intersections."""
    if not mesh.is_watertight:
        edges = mesh.edges_sorted
        _, counts = np.unique(edges, axis=0, return_counts=True)
        raise GeometryError(f"{name} is not watertight: {int(np.sum(counts != 2))} edges are not shared by exactly "
                            "two faces, so inside and outside are undefined (close the holes, e.g. fill the vessel "
                            "ends, before importing)")
    if not mesh.is_winding_consistent:
        raise GeometryError(f"{name} has inconsistently oriented faces (normals flip across edges)")
    hits = self_intersections(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    if hits:
        raise GeometryError(f"{name} intersects itself: {hits} edges pierce other faces (overlapping shells or "
                            "folded triangles); repair it or merge the shells into one surface first")


@wp.kernel
def eval_edge_hits(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.int32),
                   edges: wp.array(dtype=wp.vec2i), hits: wp.array(dtype=wp.int32)):
    i = wp.tid()
    ia = edges[i][0]
    ib = edges[i][1]
    a = points[ia]
    d = points[ib] - a
    length = wp.length(d)
    if length <= 0.0:
        return
    u = d / length
    eps = 1.0e-4 * length
    t0 = eps
    for _attempt in range(16):
        q = wp.mesh_query_ray(mesh, a + t0 * u, u, length - eps - t0)
        if not q.result:
            return
        f0 = faces[3 * q.face]
        f1 = faces[3 * q.face + 1]
        f2 = faces[3 * q.face + 2]
        if f0 == ia or f1 == ia or f2 == ia or f0 == ib or f1 == ib or f2 == ib:
            t0 = t0 + q.t + eps  # a grazing hit on a face that shares this edge's vertex: look further on
        else:
            hits[i] = 1
            return


def self_intersections(vertices: np.ndarray, faces: np.ndarray, device: str | None = None) -> int:
    """Number of mesh edges that cross a face they share no vertex with.

    Two triangles that intersect (and are not coplanar) always have an edge of one crossing the other, so
    casting every edge as a ray against the BVH, ignoring faces that share its end vertices, finds every one.
    """
    edges = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1),
                      axis=0).astype(np.int32)
    warp_init.init(device)
    flat = wp.array(faces.reshape(-1).astype(np.int32), dtype=wp.int32, device=device)
    points = wp.array(vertices, dtype=wp.vec3, device=device)
    mesh = wp.Mesh(points=points, indices=flat)
    hits = wp.zeros(len(edges), dtype=wp.int32, device=device)
    wp.launch(eval_edge_hits, dim=len(edges), inputs=[mesh.id, points, flat, wp.array(edges, dtype=wp.vec2i,
              device=device), hits], device=device)
    return int(hits.numpy().sum())


def preprocess(mesh, cfg: MeshPreprocess):
    """Scaled, Laplacian-smoothed and decimated copy of ``mesh`` (the paper's preprocessing)."""
    import trimesh

    m = mesh.copy()
    if cfg.scale != 1.0:
        m.apply_scale(cfg.scale)
    if cfg.smoothing_iterations > 0:
        trimesh.smoothing.filter_laplacian(m, lamb=0.5, iterations=cfg.smoothing_iterations, volume_constraint=True)
    if cfg.keep_fraction < 1.0:
        target = max(4, int(round(cfg.keep_fraction * len(m.faces))))
        try:
            m = m.simplify_quadric_decimation(face_count=target)
        except ImportError as e:
            raise GeometryError("mesh decimation needs the fast-simplification package "
                                "(pip install fast-simplification), or keep_fraction=1") from e
    return m


@wp.kernel
def eval_mesh_sdf(mesh: wp.uint64, lower: wp.vec3, h: float, ny: int, nz: int, shifts: wp.array(dtype=wp.vec3),
                  max_dist: float, sdf: wp.array(dtype=float)):
    tid = wp.tid()
    i = tid // (ny * nz)
    j = (tid // nz) % ny
    k = tid % nz
    x = lower + h * wp.vec3(float(i), float(j), float(k))
    best = max_dist
    for s in range(shifts.shape[0]):
        p = x - shifts[s]
        q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
        if q.result:
            d = q.sign * wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
            best = wp.min(best, d)
    sdf[tid] = best


def mesh_sdf(mesh, grid: Grid, band: float | None = None, device: str | None = None) -> np.ndarray:
    """SDF of the union of ``mesh`` and its periodic images on ``grid`` (negative inside), exact within
    ``band`` of the surface (default max(6, 3 h)), completed beyond by a distance transform."""
    check_grid_memory(grid, SDF_BYTES_PER_CELL, "signed distance")
    band = max(6.0, 3.0 * grid.spacing) if band is None else float(band)
    lo, hi = np.asarray(mesh.bounds[0]), np.asarray(mesh.bounds[1])
    L = grid.lengths
    shifts = []
    for s in itertools.product(*[(-1, 0, 1) if p else (0,) for p in grid.periodic]):
        shift = np.asarray(s, dtype=float) * L
        if np.all(lo + shift - band <= grid.upper) and np.all(hi + shift + band >= grid.lower):
            shifts.append(shift)
    warp_init.init(device)
    wmesh = wp.Mesh(points=wp.array(np.asarray(mesh.vertices), dtype=wp.vec3, device=device),
                    indices=wp.array(np.asarray(mesh.faces).reshape(-1).astype(np.int32), dtype=wp.int32,
                                     device=device))
    out = wp.zeros(int(np.prod(grid.shape)), dtype=float, device=device)
    max_dist = float(band + grid.spacing)
    wp.launch(eval_mesh_sdf, dim=out.shape[0],
              inputs=[wmesh.id, wp.vec3(*grid.lower), float(grid.spacing), grid.shape[1], grid.shape[2],
                      wp.array(np.asarray(shifts), dtype=wp.vec3, device=device), max_dist, out], device=device)
    sdf = out.numpy().astype(np.float64).reshape(grid.shape)
    sdf[sdf >= max_dist] = np.inf
    if not np.any(sdf < 0):
        raise GeometryError("the mesh encloses no grid sample: it lies outside the domain or is thinner than "
                            f"the spacing {grid.spacing:g}")
    return complete_far_field(sdf, grid, band)


def import_mesh(path: str | Path, cfg: MeshPreprocess | None = None, spacing: float = 1.0,
                domain: tuple[float, float, float] | None = None, lower: tuple[float, float, float] | None = None,
                inlet: np.ndarray | None = None, outlet: np.ndarray | None = None,
                target: np.ndarray | None = None, port_radius: float | None = None, device: str | None = None):
    """A world without flow from a mesh file: checked, preprocessed, sampled on a periodic grid that spans the
    mesh (or ``domain`` from ``lower``), then ports, join and target as in ``ports.geometry_world``."""
    from abf_ros.geometry.ports import geometry_world
    from abf_ros.geometry.tubes import periodic_grid

    cfg = MeshPreprocess() if cfg is None else cfg
    raw = load_mesh(path)
    check_closed(raw, f"mesh {Path(path).name}")
    mesh = preprocess(raw, cfg)
    check_closed(mesh, f"mesh {Path(path).name} after smoothing and decimation")
    h = check_range("spacing", spacing, 0.0, None, lo_open=True)
    lo, hi = np.asarray(mesh.bounds[0]), np.asarray(mesh.bounds[1])
    margin = np.array([1.0, 3.0, 3.0]) * h
    lower = lo - margin if lower is None else np.asarray(lower, dtype=float)
    if domain is None:
        domain = np.ceil((hi + margin - lower) / h - 1e-9) * h
    grid = periodic_grid(tuple(domain), h, tuple(lower))
    sdf = mesh_sdf(mesh, grid, device=device)
    meta = {"name": Path(path).stem,
            "provenance": {"source": str(Path(path).resolve()), "importer": "abf_ros.geometry.mesh.import_mesh",
                           "faces_read": int(len(raw.faces)), "faces_kept": int(len(mesh.faces)), **cfg.to_dict()}}
    return geometry_world(grid, sdf, meta, inlet, outlet, target, port_radius)
