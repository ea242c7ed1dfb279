"""The emulated microscope camera: frames of the vessel network and the ABF, as a lab's camera would give them.

The scene is the capillary network seen from above (+z): the SDF's projection along z (a pixel is lumen where
any z inside it is), lumen brighter than tissue, four fiducial marks near the corners of the workspace, and the
ABF as a bright Gaussian blob, smeared along its path during the exposure (motion blur). The optics blur the
whole frame (a Gaussian PSF), then shot and read noise and 8-bit quantisation. The camera looks through a
homography ``camera_homography`` (capillary frame, um -> pixels: scale, a small rotation and an offset), which
the tracker does not know: it fits its own from the fiducials (``tracker_node.tracking.fit_homography``).
Optional faults: a second bright blob. No rclpy here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from abf_ros.errors import GeometryError, check_range
from abf_ros.geometry.world import CapillaryFlow

LUMEN, TISSUE, FIDUCIAL = 0.45, 0.25, 0.9


@dataclass(frozen=True)
class CameraSpec:
    width: int = 320
    height: int = 200
    rotation_deg: float = 3.0
    """Camera rotation against the capillary frame."""
    margin_px: float = 8.0
    blob_sigma_um: float = 1.5
    """The ABF's image: a Gaussian of this width (a 2 um head)."""
    blob_brightness: float = 0.5
    """Peak added brightness of the ABF at exposure 1 (0..1 of full scale)."""
    exposure: float = 1.0
    """Gain of the whole scene (1: as designed; 2: twice the light, more saturation)."""
    psf_sigma_px: float = 0.8
    read_noise: float = 0.01
    """Read noise, share of full scale."""

    def __post_init__(self) -> None:
        check_range("width", self.width, 16, 8192)
        check_range("height", self.height, 16, 8192)
        check_range("blob_sigma_um", self.blob_sigma_um, 0.05, 100.0)
        check_range("exposure", self.exposure, 0.0, 100.0, lo_open=True)
        check_range("read_noise", self.read_noise, 0.0, 1.0)
        check_range("psf_sigma_px", self.psf_sigma_px, 0.0, 20.0)


def camera_homography(flow: CapillaryFlow, spec: CameraSpec) -> np.ndarray:
    """H (3 x 3): pixel (col, row, 1) ~ H (x_um, y_um, 1) in the capillary frame, the workspace filling the frame."""
    lo = np.asarray(flow.grid.lower, dtype=float)[:2]
    size = flow.grid.lengths[:2]
    scale = min((spec.width - 2 * spec.margin_px) / size[0], (spec.height - 2 * spec.margin_px) / size[1]) * 0.95
    a = math.radians(spec.rotation_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) * scale
    centre_um = lo + size / 2
    centre_px = np.array([spec.width / 2, spec.height / 2])
    h = np.eye(3)
    h[:2, :2] = rot
    h[:2, 2] = centre_px - rot @ centre_um
    h[1, :] *= -1.0  # image rows grow downwards, y up
    h[1, 2] += spec.height
    return h


def fiducials_um(flow: CapillaryFlow, inset_um: float = 4.0, clearance_um: float = 8.0) -> np.ndarray:
    """The chip's four fiducial marks, (4, 2) um in the capillary frame: the first four of the workspace's
    corners, then its edges' midpoints, that lie at least ``clearance_um`` from any vessel (seen from above)."""
    lo = np.asarray(flow.grid.lower, dtype=float)[:2] + inset_um
    hi = np.asarray(flow.grid.lower, dtype=float)[:2] + flow.grid.lengths[:2] - inset_um
    mid = (lo + hi) / 2
    candidates = [(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]),
                  (mid[0], lo[1]), (hi[0], mid[1]), (mid[0], hi[1]), (lo[0], mid[1])]
    g = flow.grid
    zs = np.asarray(g.lower)[2] + np.linspace(0.0, g.lengths[2], 9)[1:-1]
    marks = [c for c in candidates if min(float(flow.sdf_at(np.array([*c, z]))) for z in zs) > clearance_um]
    if len(marks) < 4:
        raise GeometryError(f"only {len(marks)} of the workspace's corners and edge midpoints lie {clearance_um:g} um "
                            "clear of the vessels: no room for four fiducial marks")
    return np.array(marks[:4])


def project(h: np.ndarray, xy_um: np.ndarray) -> np.ndarray:
    """Pixel (col, row) of capillary-frame points (..., 2) um."""
    xy = np.asarray(xy_um, dtype=float)
    p = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1) @ h.T
    return p[..., :2] / p[..., 2:3]


class Camera:
    def __init__(self, flow: CapillaryFlow, spec: CameraSpec | None = None, seed: int = 0) -> None:
        self.flow = flow
        self.spec = spec or CameraSpec()
        self.homography = camera_homography(flow, self.spec)
        self._inverse = np.linalg.inv(self.homography)
        self._rng = np.random.default_rng(seed)
        s = self.spec
        cols, rows = np.meshgrid(np.arange(s.width) + 0.0, np.arange(s.height) + 0.0)
        self._pixels = np.stack([cols, rows], axis=-1)
        xy = project(self._inverse, self._pixels)  # each pixel centre in um
        g = flow.grid
        zs = np.asarray(g.lower)[2] + np.linspace(0.0, g.lengths[2], 9)[1:-1]
        lumen = np.zeros(xy.shape[:2], dtype=bool)
        for z in zs:
            pts = np.concatenate([xy, np.full((*xy.shape[:2], 1), z)], axis=-1)
            lumen |= flow.sdf_at(pts) < 0
        scene = np.where(lumen, LUMEN, TISSUE)
        self.scale_px_per_um = float(np.sqrt(abs(np.linalg.det(self.homography[:2, :2]))))
        for c in project(self.homography, fiducials_um(flow)):
            scene += FIDUCIAL * np.exp(-np.sum((self._pixels - c) ** 2, axis=-1) / (2 * 1.5**2))
        self.background = scene
        self.second_blob_um: np.ndarray | None = None
        """A fault: a second bright blob at this point (um, capillary frame), or None."""

    def render_calibration(self) -> np.ndarray:
        """A frame with no ABF in view (the fiducials and the vessels only), for ``abf-calibrate``."""
        return self._expose(self.background.copy())

    def render(self, path_um: np.ndarray) -> np.ndarray:
        """An 8-bit frame with the ABF along ``path_um`` (K, 2 or 3) during the exposure."""
        s = self.spec
        img = self.background.copy()
        sig = s.blob_sigma_um * self.scale_px_per_um
        pts = [np.asarray(path_um, dtype=float)[:, :2]]
        if self.second_blob_um is not None:
            pts.append(np.asarray(self.second_blob_um, dtype=float)[None, :2])
        for path in pts:
            centres = project(self.homography, path)
            blob = np.zeros_like(img)
            for c in centres:
                lo = np.maximum(np.floor(c - 4 * sig).astype(int), 0)
                hi = np.minimum(np.ceil(c + 4 * sig).astype(int) + 1, [s.width, s.height])
                if np.any(hi <= lo):
                    continue
                win = self._pixels[lo[1]:hi[1], lo[0]:hi[0]]
                blob[lo[1]:hi[1], lo[0]:hi[0]] += np.exp(-np.sum((win - c) ** 2, axis=-1) / (2 * sig * sig))
            img += s.blob_brightness * blob / len(centres)
        return self._expose(img)

    def _expose(self, img: np.ndarray) -> np.ndarray:
        """Optics blur, exposure gain, shot and read noise, 8 bits."""
        s = self.spec
        img = s.exposure * (gaussian_filter(img, s.psf_sigma_px) if s.psf_sigma_px > 0 else img)
        photons = 2000.0  # full-well scale for shot noise
        img = self._rng.poisson(np.clip(img, 0, None) * photons) / photons
        img = img + self._rng.normal(0.0, s.read_noise, img.shape)
        return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
