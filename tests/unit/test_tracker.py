"""The tracker on frames the emulated camera renders at known positions: error in um, lost and ambiguous
frames refused, and the calibration fitted from the fiducials."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.camera import Camera, CameraSpec, fiducials_um
from abf_ros.errors import MessageRejected
from tracker_node.tracking import Calibration, TrackerConfig, fit_homography, match_fiducials, track

UM = 1e-6


@pytest.fixture(scope="module")
def setup(toy_world):
    camera = Camera(toy_world, CameraSpec(), seed=3)
    config = TrackerConfig()
    frame = camera.render_calibration().astype(np.float32) / 255.0
    fid_m = fiducials_um(toy_world) * UM
    cal = fit_homography(match_fiducials(frame, fid_m, config), fid_m, 12 * UM,
                         (camera.spec.width, camera.spec.height), background=frame)
    return toy_world, camera, config, cal


def lumen_points(flow, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, size = np.asarray(flow.grid.lower), flow.grid.lengths
    pts = []
    while len(pts) < n:
        p = np.array([*(lo[:2] + rng.uniform(0.1, 0.9, 2) * size[:2]), 12.0])
        if flow.sdf_at(p) < -1.0:
            pts.append(p)
    return np.array(pts)


def test_calibration_from_fiducials_is_sub_pixel(setup, tmp_path):
    _, camera, _, cal = setup
    assert cal.rms_residual_px < 0.3
    loaded = Calibration.load(cal.save(tmp_path / "cal.json"))
    px = np.array([[100.0, 80.0]])
    truth = np.linalg.solve(camera.homography, np.array([100.0, 80.0, 1.0]))
    assert np.allclose(loaded.to_frame(px)[0] / UM, truth[:2] / truth[2], atol=0.3)


def test_error_on_rendered_frames_with_known_positions(setup):
    flow, camera, config, cal = setup
    pts = lumen_points(flow, 60, seed=1)
    errors = []
    for p in pts:
        t = track(camera.render(p[None]).astype(np.float32) / 255.0, cal, config)
        errors.append(np.linalg.norm(t.position_m[:2] / UM - p[:2]))
        assert t.variance_m2 > 0
    errors = np.array(errors)
    print(f"tracking error over {len(pts)} frames: median {np.median(errors):.3f} um, max {errors.max():.3f} um "
          f"(pixel {1 / camera.scale_px_per_um:.3f} um)")
    assert np.median(errors) < 0.25 and errors.max() < 0.6


def test_motion_blur_gives_the_path_centre(setup):
    flow, camera, config, cal = setup
    path = np.linspace([20.0, 40.0, 12.0], [23.0, 40.0, 12.0], 8)
    t = track(camera.render(path).astype(np.float32) / 255.0, cal, config)
    assert np.linalg.norm(t.position_m[:2] / UM - [21.5, 40.0]) < 0.5


def test_lost_and_ambiguous_frames_are_refused(setup):
    flow, camera, config, cal = setup
    with pytest.raises(MessageRejected) as e:
        track(camera.render_calibration().astype(np.float32) / 255.0, cal, config)
    assert e.value.reason == "lost"
    camera.second_blob_um = np.array([100.0, 60.0])
    try:
        with pytest.raises(MessageRejected) as e:
            track(camera.render(np.array([[30.0, 40.0, 12.0]])).astype(np.float32) / 255.0, cal, config)
        assert e.value.reason == "ambiguous"
    finally:
        camera.second_blob_um = None
