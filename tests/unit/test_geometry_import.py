"""User geometry: a triangle mesh or a 2D vessel mask becomes a usable world; bad files are refused clearly."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError, GeometryError
from abf_ros.flow import solve_world
from abf_ros.geometry.mask import MaskImport, import_mask
from abf_ros.geometry.mesh import MeshPreprocess, check_closed, import_mesh, self_intersections
from abf_ros.geometry.tubes import Tubes

trimesh = pytest.importorskip("trimesh")


def y_mesh(h: float = 0.5):
    """A watertight Y-shaped vessel surface (marching cubes of a capsule union, ends cut flat)."""
    from skimage import measure

    tubes = Tubes(np.array([[0.0, 30.0, 10.0], [30.0, 30.0, 10.0], [30.0, 30.0, 10.0]]),
                  np.array([[30.0, 30.0, 10.0], [70.0, 45.0, 10.0], [70.0, 15.0, 10.0]]), np.array([5.1, 3.6, 3.6]))
    axes = [np.arange(0.0, n + h / 2, h) for n in (72.0, 60.0, 20.0)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    d = np.maximum(tubes.signed_distance(x), np.maximum(2.2 - x[..., 0], x[..., 0] - 67.8))
    v, f, _, _ = measure.marching_cubes(d, 0.0, spacing=(h, h, h))
    return trimesh.Trimesh(v, f)


def test_mesh_becomes_a_world_with_flow(tmp_path):
    path = tmp_path / "y.stl"
    y_mesh().export(path)
    world = import_mesh(path, MeshPreprocess(smoothing_iterations=5, keep_fraction=0.2), spacing=1.0)
    assert world.meta["provenance"]["faces_kept"] < 0.25 * world.meta["provenance"]["faces_read"]
    assert world.inlet[0] < 10.0 and world.outlet[0] > 60.0
    solved = solve_world(world)
    flow = solved.meta["flow"]
    assert flow["inlet_mean"] == pytest.approx(1.0)
    assert flow["flux_spread_over_x_planes"] < 0.005
    assert np.linalg.norm(solved.velocity_at(solved.target)) > 0.1


def test_open_or_self_intersecting_meshes_are_refused(tmp_path):
    tube = trimesh.creation.capsule(height=20.0, radius=4.0, count=[16, 16])
    check_closed(tube)  # a clean closed surface passes
    open_tube = tube.copy()
    open_tube.update_faces(np.arange(len(tube.faces)) > 5)
    open_tube.export(tmp_path / "open.stl")
    with pytest.raises(GeometryError, match="not watertight"):
        import_mesh(tmp_path / "open.stl")
    other = tube.copy()
    other.apply_translation([0.0, 3.0, 5.0])
    overlapping = trimesh.util.concatenate([tube, other])  # two closed shells through each other
    assert overlapping.is_watertight
    assert self_intersections(np.asarray(overlapping.vertices), np.asarray(overlapping.faces)) > 0
    overlapping.export(tmp_path / "overlap.ply")
    with pytest.raises(GeometryError, match="intersects itself"):
        import_mesh(tmp_path / "overlap.ply")
    with pytest.raises(GeometryError, match="no mesh file"):
        import_mesh(tmp_path / "missing.obj")
    (tmp_path / "junk.stl").write_text("solid junk\nnot a facet\n")
    with pytest.raises(GeometryError):
        import_mesh(tmp_path / "junk.stl")


def y_mask() -> np.ndarray:
    from scipy import ndimage
    from skimage import draw

    mask = np.zeros((64, 100), dtype=bool)
    for r0, c0, r1, c1 in ((32, 0, 32, 40), (32, 40, 10, 99), (32, 40, 54, 99)):
        rr, cc = draw.line(r0, c0, r1, c1)
        mask[rr, cc] = True
    return ndimage.binary_dilation(mask, iterations=3)  # vessels 7 pixels wide


def test_mask_becomes_a_world_with_flow(tmp_path):
    from skimage import io

    path = tmp_path / "vessels.png"
    io.imsave(path, (y_mask() * 255).astype(np.uint8), check_contrast=False)
    world = import_mask(path, MaskImport(pixel_size=1.0, slab=16.0))
    assert world.grid.shape == (100, 64, 16)
    assert 2.5 <= world.meta["port_radius"] <= 4.0  # half of 7 pixels, as the distance transform sees it
    # The en-face footprint at mid-slab follows the mask (up to the staircase at the edges).
    footprint = world.sdf[:, ::-1, 8].T < 0
    mask = y_mask()
    assert (footprint & mask).sum() > 0.8 * mask.sum()
    solved = solve_world(world)
    assert solved.meta["flow"]["inlet_mean"] == pytest.approx(1.0)
    assert solved.meta["flow"]["flux_spread_over_x_planes"] < 0.005


def test_bad_masks_are_refused(tmp_path):
    np.save(tmp_path / "empty.npy", np.zeros((20, 30)))
    with pytest.raises(GeometryError, match="empty"):
        import_mask(tmp_path / "empty.npy")
    np.save(tmp_path / "cube.npy", np.ones((4, 5, 6)))
    with pytest.raises(GeometryError, match="2D"):
        import_mask(tmp_path / "cube.npy")
    broken = y_mask()
    broken[:, 60:64] = False  # cut every vessel: inlet and outlet no longer connected
    np.save(tmp_path / "broken.npy", broken)
    with pytest.raises(GeometryError, match="not connected to the outlet"):
        import_mask(tmp_path / "broken.npy")
    with pytest.raises(ConfigError, match="pixel_size"):
        MaskImport(pixel_size=0.0)
