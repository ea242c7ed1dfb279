"""The reduced model's calibration (``bench/dpd/calibration.py``): the analysis on synthetic trajectories of known U
and D, a tiny tube trial on the CPU, the ``calibrate`` subcommand end to end, and its figure."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from abf_app.figures import (
    BLOOD_CALIBRATION_RESULTS,
    CALIBRATION_RESULTS,
    Context,
    _calibration,
    calibration_comparison,
)
from abf_ros.errors import ConfigError
from bench.dpd import calibration as cal
from bench.dpd_validation import main as validation_main
from bench.dpd_validation import parser
from sim_node.worlds.dpd.blood import STABLE_GAMMA_DT, BloodSpec, blood_dt
from sim_node.worlds.dpd.units import DPDParams

BLOOD = ("--rc-um", "2", "--density", "3", "--radius-um", "5", "--length-um", "30", "--rotation-rate", "6.0",
         "--samples-per-period", "8", "--periods", "1", "--warmup-periods", "0", "--device", "cpu",
         "--blood-vertices", "162", "--hematocrit", "0.05")
TINY = ("--rc-um", "2", "--density", "3", "--radius-um", "4", "--length-um", "22", "--rotation-rate", "2.0",
        "--samples-per-period", "8", "--periods", "1", "--warmup-periods", "0", "--device", "cpu")


def brownian(u: float, d: float, trials: int, t: np.ndarray, seed: int) -> np.ndarray:
    """Axial trajectories x = U t + W with <W^2> = 6 D t (the paper's definition of D: slope against 6t)."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0.0, 1.0, (trials, t.size - 1)) * np.sqrt(6.0 * d * np.diff(t))
    return u * t + np.concatenate([np.zeros((trials, 1)), np.cumsum(steps, axis=1)], axis=1)


@pytest.mark.parametrize("seed", range(4))
def test_analysis_recovers_known_speed_and_diffusion_within_its_error(seed):
    t = np.linspace(0.0, 0.05, 201)  # s
    u, d = 1000.0, 542.0  # um/s, um^2/s: the paper's values
    res = cal.analyse(t, brownian(u, d, 15, t, seed), bootstrap=300, seed=seed)
    assert abs(res.speed_um_s - u) < 3 * res.speed_sem_um_s
    assert abs(res.diffusivity_um2_s - d) < 3 * res.diffusivity_sem_um2_s
    assert res.diffusivity_sem_um2_s < 0.6 * d  # an error bar that says something
    assert 0.0 <= res.window_s[0] < res.window_s[1] == t[-1]


def test_analysis_tells_a_wrong_truth_apart():
    # with 15 trials D is known to about 40% (so is the paper's); with 300 the same check rejects a D 1.5 times the
    # truth and a U 10% off: the test above can fail
    t = np.linspace(0.0, 0.05, 201)
    res = cal.analyse(t, brownian(1000.0, 542.0, 300, t, 7), bootstrap=300)
    assert abs(res.diffusivity_um2_s - 542.0) < 3 * res.diffusivity_sem_um2_s
    assert abs(res.diffusivity_um2_s - 1.5 * 542.0) > 3 * res.diffusivity_sem_um2_s
    assert abs(res.speed_um_s - 1100.0) > 3 * res.speed_sem_um_s


def test_ballistic_start_is_left_out_of_the_fit():
    # each trial's speed differs by v_i until t1 = 0.1 (MSD ~ t^2, ballistic), then only diffusion adds (MSD ~ t)
    t = np.linspace(0.0, 1.0, 401)
    v = np.random.default_rng(3).normal(0.0, 30.0, (30, 1))
    x = brownian(10.0, 0.05, 30, t, 3) + v * np.minimum(t, 0.1)
    res = cal.analyse(t, x, bootstrap=300)
    assert 0.1 < res.window_s[0] < 0.3
    assert abs(res.diffusivity_um2_s - 0.05) < 3 * res.diffusivity_sem_um2_s


def test_paper_units_give_back_the_papers_si_values():
    u, d = cal.paper_units(1000.0, 542.0)
    assert u == pytest.approx(cal.PAPER_U_L_OMEGA, rel=0.04)  # "~1 mm/s"
    assert d == pytest.approx(cal.PAPER_D_L2_OMEGA, rel=0.01)  # "~542 um^2/s"


def test_tube_trial_swims_along_the_axis_in_step():
    setup = cal.tube_setup(DPDParams(number_density=5.0), 4.0, 22.0, rc_um=2.0, rotation_rate=1.0,
                           samples_per_period=4)
    trial = cal.tube_trial(setup, 1, seed=0, device="cpu")  # after a warm-up period
    assert trial.t_s[0] == 0.0 and trial.x_um[0] == 0.0 and trial.t_s[-1] == pytest.approx(1e-3)
    assert trial.x_um[-1] > 0.05  # it swims forward (about 0.3 um per period)
    assert trial.rotation_hz == pytest.approx(1000.0, rel=0.05)
    assert trial.r_um.max() < 1.0
    assert trial.cells == 0 and trial.hematocrit == 0.0  # plasma
    with pytest.raises(ConfigError):
        cal.tube_setup(DPDParams(), 1.5, 40.0)  # the 2 um head does not fit


def test_calibrate_resumes_and_its_figure_is_drawn(tmp_path):
    validation_main(["calibrate", "--out", str(tmp_path), "--trials", "2", *TINY])
    validation_main(["calibrate", "--out", str(tmp_path), "--trials", "3", *TINY])  # goes on with trial 2
    d = json.loads((tmp_path / "dpd_calibration.json").read_text())
    assert [t["seed"] for t in d["trials"]] == [0, 1, 2]
    # Three tiny trials of a few periods are noise: the sign of U is not theirs to show (the trial test above is).
    assert d["result"]["trials"] == 3 and math.isfinite(d["result"]["U_um_s"])
    assert (tmp_path / "dpd_calibration.png").stat().st_size > 0
    with pytest.raises(SystemExit):  # another set-up under the same name is refused
        validation_main(["calibrate", "--out", str(tmp_path), "--trials", "3", *TINY[:-6], "--periods", "2",
                         "--device", "cpu"])
    root = tmp_path / "root"
    (root / CALIBRATION_RESULTS).parent.mkdir(parents=True)
    (root / CALIBRATION_RESULTS).write_text(json.dumps(d))
    ctx = Context(out=tmp_path, recording=None, world=None, world_note="", root=root, compare=[], evaluate=[],
                  eval_trials=0, eval_results=None)
    (fig,) = _calibration(ctx)
    assert "paper:" in fig.comparison and f"{cal.PAPER_U_L_OMEGA:.3g}" in fig.comparison
    assert "plasma" in fig.comparison
    blood = {**d, "config": {**d["config"], "hematocrit": 0.25}}
    (root / BLOOD_CALIBRATION_RESULTS).write_text(json.dumps({k: v for k, v in d.items() if k != "result"}))
    assert "plasma" in _calibration(ctx)[0].comparison  # a blood record without a result yet is passed over
    (root / BLOOD_CALIBRATION_RESULTS).write_text(json.dumps(blood))
    assert "Ht 25%" in _calibration(ctx)[0].comparison  # then drawn in its place
    assert math.isfinite(d["result"]["D_um2_s"])


def test_a_trial_resumes_from_its_checkpoint_as_if_never_stopped(tmp_path):
    setup = cal.tube_setup(DPDParams(number_density=3.0), 4.0, 22.0, rc_um=2.0, rotation_rate=2.0,
                           samples_per_period=4)
    whole = cal.tube_trial(setup, 1, seed=3, device="cpu")
    saved = tmp_path / "trial.npz"
    assert cal.tube_trial(setup, 1, seed=3, device="cpu", checkpoint=saved, deadline=0.0) is None  # 1 of 2 periods
    assert saved.is_file()
    with pytest.raises(ConfigError, match="seed"):  # another trial's file is not taken for this one
        cal.tube_trial(setup, 1, seed=4, device="cpu", checkpoint=saved)
    resumed = cal.tube_trial(setup, 1, seed=3, device="cpu", checkpoint=saved)
    assert not saved.exists()
    np.testing.assert_array_equal(resumed.t_s, whole.t_s)
    np.testing.assert_allclose(resumed.x_um, whole.x_um, rtol=0, atol=1e-9)  # the CPU run continues bit for bit


def test_calibrate_stops_inside_a_trial_and_goes_on(tmp_path):
    args = ["calibrate", "--out", str(tmp_path), "--trials", "2", *TINY[:-6], "--periods", "1", "--warmup-periods",
            "1", "--device", "cpu"]
    validation_main([*args, "--budget-s", "0"])  # a call runs one period at least: trial 0's first, then stops
    d = json.loads((tmp_path / "dpd_calibration.json").read_text())
    assert d["trials"] == [] and [p["seed"] for p in d["pieces"]] == [0]
    assert (tmp_path / "dpd_calibration.trial.npz").is_file()
    validation_main(args)
    d = json.loads((tmp_path / "dpd_calibration.json").read_text())
    assert [t["seed"] for t in d["trials"]] == [0, 1] and not (tmp_path / "dpd_calibration.trial.npz").exists()
    assert d["trials"][0]["seconds"] > d["pieces"][0]["seconds"]  # both sittings counted


def test_calibrate_in_blood_keeps_the_cells_in_the_lumen(tmp_path):
    # one coarse cell beside the ABF in a 5 um tube (the paper's cells; 162 vertices keep one 1 um edge apart, so a
    # 42-vertex cell does not fit there), two trials of one period at a fast DPD rotation rate
    validation_main(["calibrate", "--out", str(tmp_path), "--trials", "2", *BLOOD])
    d = json.loads((tmp_path / "dpd_calibration.json").read_text())
    assert d["config"]["hematocrit"] == 0.05 and d["config"]["blood_vertices"] == 162
    cyto_gamma = DPDParams(number_density=3.0).with_viscosity_ratio(5.0).gamma
    assert d["dt"] == pytest.approx(blood_dt(DPDParams(number_density=3.0), BloodSpec(0.05)))
    assert d["dt"] * cyto_gamma <= STABLE_GAMMA_DT * (1 + 1e-9) and d["dt"] < DPDParams().dt
    for t in d["trials"]:
        assert t["cells"] == 1 and 0.02 < t["hematocrit"] < 0.06  # the suspension's measure in the tube
        assert t["cell_wall_um"] > 0.0 and t["cell_abf_um"] > 0.0  # no vertex in the wall or the ABF at the end
        assert np.isfinite(t["x_um"]).all() and np.isfinite(t["r_um"]).all()
        assert t["rotation_hz"] == pytest.approx(1000.0, rel=0.05)  # the ABF turns in step beside the cell
        assert max(t["r_um"]) < 2.0  # and stays near the axis
    r = d["result"]
    assert r["hematocrit_measured"] == pytest.approx(np.mean([t["hematocrit"] for t in d["trials"]]))
    assert r["cells"] == [1, 1] and r["cell_wall_um_min"] > 0.0 and math.isfinite(r["U_um_s"])
    assert "Ht 5%" in calibration_comparison(d)
    assert (tmp_path / "dpd_calibration.png").stat().st_size > 0


def test_calibrate_help_tells_the_blood_flags():
    ap = parser()
    assert ap.parse_args(["calibrate"]).hematocrit == 0.0
    text = ap._subparsers._group_actions[0].choices["calibrate"].format_help()
    assert "--blood-vertices" in text and "blood_dt" in text and "--budget-s" in text


def test_calibrate_refuses_a_hematocrit_out_of_range(tmp_path, capsys):
    with pytest.raises(SystemExit):
        validation_main(["calibrate", "--out", str(tmp_path), "--trials", "2", *BLOOD[:-1], "0.9"])
    assert "hematocrit=0.9" in capsys.readouterr().err
    assert not (tmp_path / "dpd_calibration.json").exists()
