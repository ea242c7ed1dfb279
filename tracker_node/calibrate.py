"""abf-calibrate: fit the camera calibration (pixel -> capillary frame homography) from the chip's fiducials.

Give it a frame with no ABF in view (a PNG, or a .npy of the pixels) and where the fiducials are on the chip
(``--fiducials-um`` 'x,y;x,y;x,y;x,y', or ``--geometry`` for the emulated lab's marks), or ``--emulated`` to
photograph the emulated lab's chip. The frame is kept as the tracker's background. Prints the fit's residual;
exit 2 when the fiducials cannot be found or fitted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from skimage.io import imread

from abf_ros.errors import AbfError, ConfigError
from tracker_node.tracking import Calibration, TrackerConfig, fit_homography, match_fiducials

UM = 1e-6


def _frame(path: str) -> np.ndarray:
    p = Path(path)
    try:
        raw = np.load(p, allow_pickle=False) if p.suffix == ".npy" else imread(p)
    except (OSError, ValueError) as e:
        raise ConfigError("--image", path, f"a readable PNG or .npy frame ({e})") from None
    if raw.ndim != 2:
        raise ConfigError("--image", f"{path} of shape {raw.shape}", "a single-channel (mono) frame")
    return raw.astype(np.float32) / (255.0 if raw.dtype == np.uint8 else 65535.0 if raw.dtype == np.uint16 else 1.0)


def _fiducials(text: str) -> np.ndarray:
    try:
        pts = np.array([[float(v) for v in pair.split(",")] for pair in text.split(";")])
    except ValueError:
        raise ConfigError("--fiducials-um", text, "'x,y;x,y;...' numbers in um") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 4:
        raise ConfigError("--fiducials-um", text, "at least four 'x,y' points in um")
    return pts


def calibrate_emulated(geometry: str, z_um: float, out: str | Path) -> Calibration:
    """The emulated lab's chip photographed with no ABF in view, and its calibration saved to ``out``."""
    from abf_ros.camera import Camera, fiducials_um
    from abf_ros.geometry.catalog import get_world

    flow = get_world(geometry)
    camera = Camera(flow)
    frame = camera.render_calibration().astype(np.float32) / 255.0
    fid = fiducials_um(flow) * UM
    cal = fit_homography(match_fiducials(frame, fid, TrackerConfig()), fid, z_um * UM,
                         (camera.spec.width, camera.spec.height), background=frame)
    cal.save(out)
    return cal


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="abf-calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", help="Frame with no ABF in view: PNG (8 or 16 bit) or .npy")
    parser.add_argument("--fiducials-um", help="Fiducial marks in the capillary frame, 'x,y;x,y;x,y;x,y' um")
    parser.add_argument("--geometry", help="Take the fiducials of the emulated lab's chip for this network")
    parser.add_argument("--emulated", action="store_true", help="Photograph the emulated lab's chip (--geometry)")
    parser.add_argument("--z-um", type=float, default=12.0, help="Focal plane z, um (reported as the pose's z)")
    parser.add_argument("--out", required=True, help="Calibration JSON to write (the background frame beside it)")
    args = parser.parse_args(argv)
    try:
        if args.emulated:
            if not args.geometry:
                raise ConfigError("--geometry", None, "a network name or .npz file with --emulated")
            cal = calibrate_emulated(args.geometry, args.z_um, args.out)
        else:
            if not args.image:
                raise ConfigError("--image", None, "a frame file (or --emulated)")
            if args.fiducials_um:
                fid = _fiducials(args.fiducials_um) * UM
            elif args.geometry:
                from abf_ros.camera import fiducials_um
                from abf_ros.geometry.catalog import get_world

                fid = fiducials_um(get_world(args.geometry)) * UM
            else:
                raise ConfigError("--fiducials-um", None, "the fiducials' positions (or --geometry)")
            frame = _frame(args.image)
            cal = fit_homography(match_fiducials(frame, fid, TrackerConfig()), fid, args.z_um * UM,
                                 (frame.shape[1], frame.shape[0]), background=frame)
            cal.save(args.out)
    except AbfError as e:
        print(f"abf-calibrate: error: {e}", file=sys.stderr)
        return 2
    print(f"abf-calibrate: {args.out}: {len(cal.fiducials_px)} fiducials, rms residual {cal.rms_residual_px:.3f} px, "
          f"{cal.metres_per_pixel(np.array([cal.image_size[0] / 2, cal.image_size[1] / 2])) / UM:.3f} um/px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
