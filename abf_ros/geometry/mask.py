"""Import a 2D vessel segmentation (a binary mask, as segmented from a fundus image) as tubes in the slab.

The mask's skeleton gives the vessel centrelines and its distance transform the local half-width; every pair of
neighbouring skeleton pixels becomes a capsule of that radius in the mid-plane of the slab. The union of these
capsules is a network of round vessels whose en-face footprint follows the mask.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from abf_ros.errors import GeometryError, check_range
from abf_ros.geometry.tubes import Tubes

MASK_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".gif", ".npy")


@dataclass(frozen=True)
class MaskImport:
    """How mask pixels map into the simulation domain."""

    pixel_size: float = 1.0
    """Simulation length units per pixel."""
    slab: float = 24.0
    """Thickness of the slab along z (paper: 24); vessels are centred at slab / 2."""
    threshold: float = 0.5
    """Pixels above threshold * (max value) are vessel."""

    def __post_init__(self) -> None:
        check_range("pixel_size", self.pixel_size, 0.0, None, lo_open=True)
        check_range("slab", self.slab, 0.0, None, lo_open=True)
        check_range("threshold", self.threshold, 0.0, 1.0, hi_open=True)

    def to_dict(self) -> dict:
        return asdict(self)


def load_mask(path: str | Path, threshold: float = 0.5) -> np.ndarray:
    """A boolean image (rows, cols) from an image file or .npy (GeometryError if unreadable, not 2D or empty)."""
    path = Path(path)
    if path.suffix.lower() not in MASK_SUFFIXES:
        raise GeometryError(f"{path}: unknown mask format {path.suffix!r} (expected {', '.join(MASK_SUFFIXES)})")
    if not path.is_file():
        raise GeometryError(f"no mask file at {path}")
    try:
        if path.suffix.lower() == ".npy":
            img = np.load(path, allow_pickle=False)
        else:
            from skimage import io

            img = io.imread(path)
    except (OSError, ValueError) as e:
        raise GeometryError(f"{path}: cannot read the mask: {e}") from e
    img = np.asarray(img, dtype=float)
    if img.ndim == 3 and img.shape[-1] in (3, 4):  # colour (alpha dropped): any channel marks vessel
        img = img[..., :3].max(axis=-1)
    return binarise(img, threshold, str(path))


def binarise(img: np.ndarray, threshold: float = 0.5, name: str = "mask") -> np.ndarray:
    img = np.asarray(img, dtype=float)
    if img.ndim != 2:
        raise GeometryError(f"{name} must be a 2D image, it has shape {img.shape}")
    top = float(np.nanmax(img)) if img.size else 0.0
    mask = img > threshold * top if top > 0 else np.zeros(img.shape, dtype=bool)
    if not mask.any():
        raise GeometryError(f"{name} is empty: no pixel above {threshold:g} of the maximum, so there is no vessel")
    return mask


def mask_tubes(mask: np.ndarray, cfg: MaskImport) -> Tubes:
    """Capsules along the skeleton of ``mask`` (row 0 is the top of the image, placed at the largest y)."""
    from skimage.morphology import skeletonize

    if not mask.any():
        raise GeometryError("the mask is empty: no vessel pixel")
    skeleton = skeletonize(mask)
    # Distance from a centreline pixel to the nearest background pixel centre, minus half a pixel: the radius.
    half_width = np.maximum(ndimage.distance_transform_edt(mask) - 0.5, 0.5)
    r_max = cfg.slab / 2 - cfg.pixel_size
    if r_max <= 0:
        raise GeometryError(f"slab={cfg.slab:g} leaves no room for a vessel at pixel_size={cfg.pixel_size:g}")
    rows, cols = np.nonzero(skeleton)
    height = mask.shape[0]

    def position(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        return np.stack([(c + 0.5) * cfg.pixel_size, (height - r - 0.5) * cfg.pixel_size,
                         np.full(r.shape, cfg.slab / 2)], axis=-1)

    radius = np.minimum(half_width[rows, cols] * cfg.pixel_size, r_max)
    degree = ndimage.convolve(skeleton.astype(np.int32), np.ones((3, 3), dtype=np.int32), mode="constant") - 1
    alone = degree[rows, cols] == 0  # a skeleton pixel without neighbours is a ball, not a segment
    a, b, rad = [position(rows[alone], cols[alone])], [position(rows[alone], cols[alone])], [radius[alone]]
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = rows + dr, cols + dc
        ok = (r2 < mask.shape[0]) & (c2 >= 0) & (c2 < mask.shape[1])
        ok[ok] = skeleton[r2[ok], c2[ok]]
        a.append(position(rows[ok], cols[ok]))
        b.append(position(r2[ok], c2[ok]))
        rad.append(np.minimum(np.maximum(radius[ok], half_width[r2[ok], c2[ok]] * cfg.pixel_size), r_max))
    return Tubes(np.concatenate(a), np.concatenate(b), np.concatenate(rad))


def import_mask(path: str | Path, cfg: MaskImport | None = None, spacing: float | None = None,
                inlet: np.ndarray | None = None, outlet: np.ndarray | None = None,
                target: np.ndarray | None = None, port_radius: float | None = None, progress: bool = False):
    """A world without flow from a vessel mask file: domain = image extent x slab, grid spacing = pixel size
    unless given; ports, join and target as in ``abf_ros.geometry.ports.geometry_world``."""
    from abf_ros.geometry.ports import geometry_world
    from abf_ros.geometry.tubes import periodic_grid, sdf_on_grid

    cfg = MaskImport() if cfg is None else cfg
    mask = load_mask(path, cfg.threshold)
    h = cfg.pixel_size if spacing is None else float(spacing)
    extent = (mask.shape[1] * cfg.pixel_size, mask.shape[0] * cfg.pixel_size, cfg.slab)
    domain = tuple(np.ceil(np.asarray(extent) / h - 1e-9) * h)
    grid = periodic_grid(domain, h)
    tubes = mask_tubes(mask, cfg)
    sdf = sdf_on_grid(tubes, grid, progress=progress)
    meta = {"name": Path(path).stem,
            "provenance": {"source": str(Path(path).resolve()), "importer": "abf_ros.geometry.mask.import_mask",
                           "mask_shape": list(mask.shape), "vessel_pixels": int(mask.sum()), "tubes": len(tubes),
                           **cfg.to_dict()}}
    return geometry_world(grid, sdf, meta, inlet, outlet, target, port_radius)
