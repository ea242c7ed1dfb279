"""The continuum Stokes reference: exact sphere drags, no swimming without chirality, and the DPD's sign convention."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from bench.dpd.stokeslets import (
    EPS_PER_SPACING,
    resistance_matrix,
    surface_points,
    swimmer,
    swimmer_reference,
)
from sim_node.worlds.dpd.abf import HelixShape, SphereShape


def test_sphere_drags_are_stokes_laws():
    pts = surface_points(SphereShape(1.5), 0.4)
    r = resistance_matrix(pts, EPS_PER_SPACING * 0.4)
    assert r[0, 0] == pytest.approx(6 * math.pi * 1.5, rel=0.03)
    assert r[4, 4] == pytest.approx(8 * math.pi * 1.5**3, rel=0.03)
    assert np.abs(r - r.T).max() < 1e-9 * np.abs(r).max()  # reciprocity
    # no coupling without chirality (but for the Fibonacci points' own slight twist)
    assert abs(r[0, 3]) < 0.01 * 1.5 * r[0, 0]
    assert abs(swimmer(SphereShape(1.5), 0.4).speed_per_radian) < 0.01 * 1.5


@pytest.mark.parametrize("right_handed", [True, False])
def test_helix_swims_the_way_the_dpd_convention_says(right_handed):
    """HelixShape: a right-handed helix turned about +e_x swims towards +e_x; its mirror image the other way."""
    s = swimmer(HelixShape(right_handed=right_handed), 0.6)
    assert math.copysign(1.0, s.speed_per_radian) == (1.0 if right_handed else -1.0)
    assert 0.02 < abs(s.speed_per_radian) < 0.5 and s.rotational_drag > 0


@pytest.mark.parametrize("right_handed", [True, False])
def test_helix_points_lie_on_the_gridded_surface(right_handed):
    shape = HelixShape(right_handed=right_handed)
    assert np.abs(shape.sdf(surface_points(shape, 0.4))).max() < 0.02


def test_head_points_lie_on_the_union_surface():
    shape = HelixShape(helix_diameter=2.8, length=14.37, cross_section=(0.8, 1.2), head_radius=2.0)
    pts = surface_points(shape, 0.3)
    assert np.all(shape.sdf(pts) > -0.1)
    assert np.any(np.linalg.norm(pts - [-0.5 * shape.length, 0, 0], axis=1) < 2.05)  # the head is there


def test_too_many_points_is_refused_with_the_count():
    with pytest.raises(ConfigError, match="points"):
        resistance_matrix(np.zeros((20000, 3)), 0.1)


def test_reference_extrapolates_linearly_to_zero_spacing():
    ref = swimmer_reference(SphereShape(1.0), (0.5, 0.4))
    a, b = ref.runs
    assert ref.rotational_drag == pytest.approx(b.rotational_drag + (b.rotational_drag - a.rotational_drag) * 4)
    with pytest.raises(ConfigError, match="spacings"):
        swimmer_reference(SphereShape(1.0), (0.4, 0.5))


def test_bench_reports_every_reading_of_the_fig2_geometry(tmp_path):
    # the stokes subcommand at coarse points (seconds): the four readings and what tells them apart
    bench = Path(__file__).resolve().parents[2] / "bench/dpd_validation.py"
    subprocess.run([sys.executable, str(bench), "stokes", "--stokes-spacings", "0.6", "0.5", "--out",
                    str(tmp_path)], check=True, capture_output=True)
    out = json.loads((tmp_path / "dpd_abf_stokes_readings.json").read_text())
    rows = {(r["dimensions"], r["cross_section"][0] > r["cross_section"][1]): r for r in out["readings"]}
    assert len(rows) == 4
    for (dimensions, _), r in rows.items():
        assert r[dimensions] == pytest.approx([5.294, 15.75]) and r["a_um_per_rad"] > 0
    # the long diameter radial swims faster; the outer-envelope body (thinner helix, shorter pitch) drags less
    for dimensions in ("centreline", "envelope"):
        assert rows[dimensions, True]["a_um_per_rad"] > 1.3 * rows[dimensions, False]["a_um_per_rad"]
    for radial in (False, True):
        assert rows["envelope", radial]["rotational_drag_water_n_m_s"] < \
            0.7 * rows["centreline", radial]["rotational_drag_water_n_m_s"]
    paper = out["drag_for_paper_moment_n_m_s"]
    assert all(r["drag_over_paper_moment_drag"] == pytest.approx(r["rotational_drag_water_n_m_s"] / paper)
               for r in rows.values())


def _runs_file(path: Path, rows: list[dict], box: list[float]) -> Path:
    from sim_node.worlds.dpd.abf import FIG2_ABF
    from sim_node.worlds.dpd.units import DPDParams

    path.write_text(json.dumps({
        "machine": {"gpu": None, "cpu": "test"}, "params": DPDParams().__dict__, "field_t": 3e-3,
        "rotation_rate": 0.2, "box": box, "rc_um": 1.0, "cross_section": list(FIG2_ABF.cross_section),
        "dimensions": "envelope", "surface_gamma": 17.4, "rows": rows}))
    return path


def test_bench_figure_combines_runs_of_one_setup(tmp_path):
    # figure --runs on runs made from the step-out model itself: the fit gives its a and f_c back, an
    # in-step calibration run at another moment counts as a speed point, and another setup is refused
    a, fc, m, trial = 0.14, 9.5, 1.6e-14, 3e-14

    def row(kind: str, f: float, moment: float) -> dict:
        fc_m = fc * moment / m
        rot = f if f <= fc_m else f - math.sqrt(f * f - fc_m * fc_m)
        return {"kind": kind, "frequency_hz": f, "moment_n_m_per_t": moment, "speed_um_s": a * 2 * math.pi * rot,
                "speed_sem_um_s": 0.1, "rotation_hz": rot, "lag_sine": min(1.0, f / fc_m), "step_out_hz": fc_m,
                "reynolds": 0.1}

    first = _runs_file(tmp_path / "a.json", [row("calibration", 4.0, trial)], [32.0, 16.0, 16.0])
    second = _runs_file(tmp_path / "b.json", [row("sweep", f, m) for f in (8.0, 10.7, 12.43)], [32.0, 16.0, 16.0])
    bench = Path(__file__).resolve().parents[2] / "bench/dpd_validation.py"
    cmd = [sys.executable, str(bench), "figure", "--stokes-spacings", "0.6", "0.5", "--out", str(tmp_path),
           "--runs"]
    subprocess.run([*cmd, str(first), str(second)], check=True, capture_output=True)
    out = json.loads((tmp_path / "dpd_abf_validation.json").read_text())
    assert out["dpd_fit"]["a_um_per_rad"] == pytest.approx(a, rel=1e-3)
    assert out["dpd_fit"]["step_out_hz"] == pytest.approx(fc, rel=1e-3)
    assert out["moment_n_m_per_t"]["sweep"] == [m]
    assert out["step_out_hz_at_paper_moment"]["dpd"] == pytest.approx(fc * 1e-14 / m)
    assert out["acceptance"]["dpd_step_out_between_9_and_10_hz"]
    assert (tmp_path / "dpd_abf_speed_vs_frequency.png").stat().st_size > 0
    other = _runs_file(tmp_path / "c.json", [row("sweep", 6.0, m)], [40.0, 24.0, 24.0])
    bad = subprocess.run([*cmd, str(first), str(other)], capture_output=True, text=True)
    assert bad.returncode == 2 and "box=[40.0, 24.0, 24.0] is not allowed" in bad.stderr and "32.0" in bad.stderr
    assert "Traceback" not in bad.stderr
