"""abf-eval end to end, on worlds small enough for CI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from abf_app.evaluation import EvalConfig, evaluate, main, wilson_interval
from abf_ros.errors import ConfigError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.toy import bifurcation
from abf_ros.geometry.world import CapillaryFlow


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("ABF_ROS_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture(scope="module")
def upstream_tube(tmp_path_factory):
    """Weak flow (0.1) along +x; episodes start downstream of the target: a passive tracer can never arrive."""
    g = Grid((101, 21, 21), 1.0)
    x = g.points()
    r = np.hypot(x[..., 1] - 10.0, x[..., 2] - 10.0)
    vel = np.zeros(x.shape)
    vel[..., 0] = 0.1
    vel[r >= 7.0] = 0.0
    flow = CapillaryFlow(g, r - 7.0, vel, inlet=[60.0, 10.0, 10.0], target=[20.0, 10.0, 10.0],
                         meta={"name": "upstream-tube"})
    return flow.save(tmp_path_factory.mktemp("world") / "tube.npz")


def test_passive_never_arrives_and_optimal_control_does(upstream_tube, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = main(["passive", "optimal-control", "greedy", "--geometry", str(upstream_tube), "--trials", "40",
               "--levels", "1", "20", "--start", "inlet", "--trajectories", "10", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())["results"]
    by = {r["policy"]: r for r in res}
    assert [e["success_rate"] for e in by["passive"]["levels"]] == [0.0, 0.0]
    optimal = [e["success_rate"] for e in by["optimal-control"]["levels"]]
    assert optimal[0] == 1.0 and optimal[1] > 0.5  # at 20 D_sim noise makes some of the 350-unit trips late
    # Straight upstream at U - u = 0.1: T* = 35 / 0.1; the optimal swimmer needs just that (within the grid's error).
    ratio = by["optimal-control"]["levels"][0]["optimality_ratio"]
    assert ratio["trials"] == 40 and ratio["mean"] == pytest.approx(1.0, abs=0.03)
    assert by["optimal-control"]["t_star_of_starts"]["mean"] == pytest.approx(35.0 / 0.1, rel=0.02)
    assert (out / "success_vs_noise.png").stat().st_size > 0
    assert (out / "trajectories_optimal-control.png").stat().st_size > 0
    assert "success" in capsys.readouterr().out


def test_evaluation_is_reproducible_and_seeded_apart_from_training():
    flow = bifurcation()
    cfg = EvalConfig(noise_levels=(5.0,), trials=30, trajectories=0, optimality=False)
    a, _ = evaluate(flow, "greedy", cfg, progress=False)
    b, _ = evaluate(flow, "greedy", cfg, progress=False)
    assert a["levels"][0]["successes"] == b["levels"][0]["successes"]
    assert a["levels"][0]["time_to_target"] == b["levels"][0]["time_to_target"]
    assert a["seeds"]["engine_seed"] >= 10**6
    c, _ = evaluate(flow, "greedy", EvalConfig(noise_levels=(5.0,), trials=30, trajectories=0, optimality=False,
                                               seed=1), progress=False)
    assert c["levels"][0]["time_to_target"] != a["levels"][0]["time_to_target"]


def test_wilson_interval():
    lo, hi = wilson_interval(0, 1000)
    assert lo == 0.0 and 0.003 < hi < 0.005
    lo, hi = wilson_interval(500, 1000)
    assert lo < 0.5 < hi and hi - lo == pytest.approx(2 * 1.96 * np.sqrt(0.25 / 1000), rel=0.01)


def test_bad_arguments_are_reported(upstream_tube, capsys):
    assert main(["passive", "--geometry", str(upstream_tube), "--trials", "0"]) == 2
    assert "trials=0" in capsys.readouterr().err
    assert main(["passive", "--geometry", str(upstream_tube), "--torch-threads", "0"]) == 2
    assert "torch_threads=0" in capsys.readouterr().err
    assert main(["passive", "--geometry", str(upstream_tube), "--seed", "-1"]) == 2
    assert "seed=-1 is not allowed: expected an integer in [0, inf)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--help"])


def test_each_setting_is_a_flag(capsys):
    """abf-eval's flags are EvalConfig's settings (noise_levels also as --levels, optimality also --no-optimality)."""
    with pytest.raises(SystemExit):
        main(["--help"])
    help_text = capsys.readouterr().out
    names = [f.name for f in dataclasses.fields(EvalConfig) if "description" in f.metadata]
    assert len(names) == 8 and all("--" + n.replace("_", "-") in help_text for n in names)
    assert "--levels" in help_text and "--no-optimality" in help_text
    with pytest.raises(ConfigError, match=r"^trials=0 is not allowed: expected an integer in \[1, inf\)$"):
        EvalConfig(trials=0)
    with pytest.raises(ConfigError, match=r"^noise_levels=-1.0 is not allowed"):
        EvalConfig(noise_levels=(1.0, -1.0))


def test_calibration_sets_speed_and_noise(upstream_tube, tmp_path, capsys):
    """--calibration FILE evaluates at the record's U and D (sde_from_calibration: U / U_in, noise_D = 6 D)."""
    record = tmp_path / "calibration.json"
    record.write_text(json.dumps({"config": {"hematocrit": 0.0},
                                  "result": {"U_m_s": 0.4e-3, "D_m2_s": 0.41e-12 * 12.3, "trials": 15}}))
    out = tmp_path / "eval"
    assert main(["optimal-control", "--geometry", str(upstream_tube), "--trials", "20", "--calibration", str(record),
                 "--no-optimality", "--no-figures", "--out", str(out)]) == 0
    (res,) = json.loads((out / "results.json").read_text())["results"]
    assert res["config"]["swim_speed"] == pytest.approx(0.4)
    assert res["calibration"]["noise_D"] == pytest.approx(6 * 0.41e-3 * 12.3)
    (level,) = res["levels"]
    assert level["noise_D"] == pytest.approx(res["calibration"]["noise_D"]) and level["success_rate"] == 1.0
    assert "calibration" in capsys.readouterr().out
    record.write_text(json.dumps({"result": {"U_m_s": 1e-3, "D_m2_s": -1e-12}}))  # D not resolved: said so
    assert main(["passive", "--geometry", str(upstream_tube), "--calibration", str(record)]) == 2
    assert "diffusivity_m2_s" in capsys.readouterr().err
