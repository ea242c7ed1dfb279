"""Blob tracking of the ABF in microscope frames, and the pixel -> capillary-frame calibration.

Detection (scikit-image and scipy): a difference of Gaussians tuned to the ABF's image width keeps compact
bright spots and suppresses the wide vessels and their edges; spots above ``min_snr`` times the frame's robust
noise (median absolute deviation of the response) are labelled, the fiducials' own spots masked out, and each
spot located by its response-weighted centroid (sub-pixel). One spot: tracked. None: lost. A second spot at
least ``ambiguity_ratio`` as strong as the first: ambiguous. Both publish nothing, so the watchdogs downstream
act. The quality figure is the localisation variance, (blob width / SNR)^2 in the capillary frame (m^2).

Every frame is first reduced by the calibration's background frame (the same view with no ABF in it, taken
when the calibration was fitted), so the vessels, their junctions and the fiducials do not look like spots.

Calibration: a homography H from pixels (col, row) to the capillary frame (x, y in metres), fitted by
``fit_homography`` from the fiducial marks of the chip (four or more points whose capillary coordinates are
known from its design), saved as JSON:

    {"format": "abf-ros-camera-calibration", "version": 1,
     "homography_px_to_m": [[h11, h12, h13], [h21, h22, h23], [h31, h32, h33]],
     "z_m": 1.2e-05,                      # the focal plane, reported as the pose's z
     "image_size": [width, height],
     "fiducials_px": [[col, row], ...], "fiducials_m": [[x, y], ...], "rms_residual_px": 0.05,
     "background": "cal.background.npy"}  # the background frame, float32 0..1, beside the JSON (or null)
No rclpy here.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter
from skimage.measure import label, regionprops
from skimage.transform import ProjectiveTransform

from abf_ros.errors import ConfigError, MessageRejected
from abf_ros.params import setting

FORMAT = "abf-ros-camera-calibration"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Calibration:
    homography: np.ndarray
    """3 x 3, pixel (col, row, 1) -> capillary (x, y, 1) in metres, up to scale."""
    z_m: float
    image_size: tuple[int, int]
    fiducials_px: np.ndarray
    fiducials_m: np.ndarray
    rms_residual_px: float
    background: np.ndarray | None = None
    """(H, W) float32 0..1: the view with no ABF in it, subtracted from every frame."""

    def to_frame(self, px: np.ndarray) -> np.ndarray:
        """Capillary (x, y) metres of pixel points (..., 2)."""
        p = np.asarray(px, dtype=float)
        q = np.concatenate([p, np.ones((*p.shape[:-1], 1))], axis=-1) @ self.homography.T
        return q[..., :2] / q[..., 2:3]

    def metres_per_pixel(self, px: np.ndarray) -> float:
        """Local scale at pixel px (the square root of the Jacobian's determinant)."""
        d = 0.5
        p = np.asarray(px, dtype=float)
        j = np.stack([self.to_frame(p + [d, 0]) - self.to_frame(p - [d, 0]),
                      self.to_frame(p + [0, d]) - self.to_frame(p - [0, d])], axis=1) / (2 * d)
        return math.sqrt(abs(float(np.linalg.det(j))))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        background = None
        if self.background is not None:
            background = path.with_suffix(".background.npy")
            np.save(background, np.asarray(self.background, dtype=np.float32), allow_pickle=False)
        path.write_text(json.dumps({
            "format": FORMAT, "version": FORMAT_VERSION, "homography_px_to_m": self.homography.tolist(),
            "z_m": self.z_m, "image_size": list(self.image_size), "fiducials_px": self.fiducials_px.tolist(),
            "fiducials_m": self.fiducials_m.tolist(), "rms_residual_px": self.rms_residual_px,
            "background": None if background is None else background.name}, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError("calibration", str(path), f"a readable calibration JSON file ({e})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("version") != FORMAT_VERSION:
            raise ConfigError("calibration", str(path), f"a file of format {FORMAT!r} version {FORMAT_VERSION}")
        h = np.asarray(doc["homography_px_to_m"], dtype=float)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-300:
            raise ConfigError("calibration.homography_px_to_m", h.tolist(), "a finite invertible 3 x 3 matrix")
        size = tuple(int(v) for v in doc["image_size"])
        background = None
        if doc.get("background"):
            bg_path = Path(path).parent / str(doc["background"])
            try:
                background = np.load(bg_path, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise ConfigError("calibration.background", str(bg_path), f"a readable .npy frame ({e})") from None
            if background.shape != size[::-1]:
                raise ConfigError("calibration.background", background.shape, f"a frame of {size[0]} x {size[1]} px")
        return cls(h, float(doc["z_m"]), size, np.asarray(doc["fiducials_px"], dtype=float),
                   np.asarray(doc["fiducials_m"], dtype=float), float(doc["rms_residual_px"]), background)


def fit_homography(fiducials_px: np.ndarray, fiducials_m: np.ndarray, z_m: float, image_size: tuple[int, int],
                   background: np.ndarray | None = None) -> Calibration:
    """The homography through >= 4 point pairs (least squares beyond 4), with its RMS residual in pixels."""
    src = np.asarray(fiducials_px, dtype=float)
    dst = np.asarray(fiducials_m, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or src.shape[0] < 4:
        raise ConfigError("fiducials", (src.shape, dst.shape), "two matching (N, 2) arrays with N >= 4")
    t = ProjectiveTransform.from_estimate(src, dst)
    if not t:
        raise ConfigError("fiducials", src.tolist(), "points not all on one line (the fit is degenerate)")
    back = t.inverse(dst)
    rms = float(np.sqrt(np.mean(np.sum((back - src) ** 2, axis=1))))
    return Calibration(np.asarray(t.params, dtype=float), float(z_m), tuple(int(v) for v in image_size), src, dst,
                       rms, background)


@dataclass(frozen=True)
class Spot:
    px: np.ndarray
    """(col, row) sub-pixel centre."""
    snr: float


@dataclass(frozen=True)
class TrackerConfig:
    blob_sigma_px: float = setting(3.3, "Expected width of the ABF's image (Gaussian sigma), PSF included",
                                   "px", (0.3, 100.0))
    min_snr: float = setting(8.0, "A spot counts above this many robust noise levels", "", (1.0, 1e4))
    ambiguity_ratio: float = setting(0.5, "A second spot this strong relative to the first makes a frame "
                                     "ambiguous (nothing published)", "", (0.01, 1.0))
    fiducial_mask_px: float = 7.0
    """Spots within this distance of a fiducial are the fiducial's."""


def find_spots(frame: np.ndarray, config: TrackerConfig, mask_px: np.ndarray | None = None) -> list[Spot]:
    """Compact bright spots of a float frame (0..1), strongest first, outside ``mask_px`` (K, 2) points."""
    s = config.blob_sigma_px
    img = np.asarray(frame, dtype=np.float32)
    response = gaussian_filter(img, s / math.sqrt(2)) - gaussian_filter(img, 2.5 * s)
    noise = 1.4826 * float(np.median(np.abs(response - np.median(response)))) + 1e-6
    cand = response > config.min_snr * noise
    if mask_px is not None and len(mask_px):
        rows, cols = np.ogrid[: img.shape[0], : img.shape[1]]
        for c, r in mask_px:
            cand &= (cols - c) ** 2 + (rows - r) ** 2 > config.fiducial_mask_px**2
    spots = []
    for region in regionprops(label(cand), intensity_image=response):
        r, c = region.centroid_weighted
        spots.append(Spot(np.array([c, r]), float(region.intensity_max) / noise))
    return sorted(spots, key=lambda sp: -sp.snr)


@dataclass(frozen=True)
class Track:
    position_m: np.ndarray
    """(x, y, z) in the capillary frame, metres (z: the calibration's focal plane)."""
    variance_m2: float
    """Localisation variance along x and y, m^2: the tracking-quality figure."""
    snr: float
    px: np.ndarray


def track(frame: np.ndarray, calibration: Calibration, config: TrackerConfig) -> Track:
    """The ABF in one frame; MessageRejected('lost' or 'ambiguous') when there is not exactly one clear spot."""
    if tuple(frame.shape[::-1]) != tuple(calibration.image_size):
        raise MessageRejected(f"frame is {frame.shape[1]} x {frame.shape[0]} px, the calibration "
                              f"{calibration.image_size[0]} x {calibration.image_size[1]}", "frame size")
    if calibration.background is not None:
        frame = frame - calibration.background
    spots = find_spots(frame, config, calibration.fiducials_px)
    if not spots:
        raise MessageRejected(f"no spot above {config.min_snr:g} x noise: ABF lost", "lost")
    if len(spots) > 1 and spots[1].snr >= config.ambiguity_ratio * spots[0].snr:
        raise MessageRejected(f"{len(spots)} spots, the second at SNR {spots[1].snr:.1f} against "
                              f"{spots[0].snr:.1f}: ambiguous", "ambiguous")
    best = spots[0]
    xy = calibration.to_frame(best.px)
    sigma_m = config.blob_sigma_px / best.snr * calibration.metres_per_pixel(best.px)
    return Track(np.array([xy[0], xy[1], calibration.z_m]), sigma_m**2, best.snr, best.px)


def match_fiducials(frame: np.ndarray, fiducials_m: np.ndarray, config: TrackerConfig) -> np.ndarray:
    """The fiducials' pixel positions in a frame with no ABF in view, in the order of ``fiducials_m``.

    Matched by their angle about the centroid: the camera may be rotated and the image's rows run down (a
    mirror), so both sets are sorted by angle with the image's orientation flipped back.
    """
    spots = find_spots(frame, config)
    n = len(fiducials_m)
    if len(spots) < n:
        raise ConfigError("calibration frame", f"{len(spots)} spots", f"at least the {n} fiducials in view")
    px = np.array([sp.px for sp in spots[:n]])
    def order(p: np.ndarray, flip: float) -> np.ndarray:
        d = p - p.mean(axis=0)
        return np.argsort(np.arctan2(flip * d[:, 1], d[:, 0]))
    out = np.empty_like(px)
    out[order(np.asarray(fiducials_m, dtype=float), 1.0)] = px[order(px, -1.0)]
    return out
