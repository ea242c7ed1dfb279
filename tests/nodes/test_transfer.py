"""The transfer run at CPU size (issue 26): the shipped policy steers the ABF through the ROS loop in a DPD crop of
the toy network with a few coarse red cells, from the crop's inlet; the fluid starts in the crop's Stokes flow and
the ABF is carried and swims toward the target, the cells stay in the lumen, and bench/transfer.py's report gives
the travel-time ratio against the reduced model from the same start."""

from __future__ import annotations

import json

import numpy as np
import pytest

from abf_app.launch import ALL_PARAMS, run_in_process
from abf_ros.geometry.crop import CropConfig, crop_world
from abf_ros.geometry.routes import route_progress, target_route
from abf_ros.params import resolve
from sim_node.worlds.dpd.membrane_frames import read_frames

#: A short crop: the toy's inlet vessel and the start of its two branches (22 x 28 x 24 um).
LOWER, UPPER = (44.0, 26.0, 0.0), (66.0, 54.0, 24.0)


@pytest.fixture(scope="module")
def crop(toy_world, tmp_path_factory):
    route, _ = target_route(toy_world)
    world = crop_world(toy_world, LOWER, UPPER, start=(52.0, 40.0, 12.0), route=route, config=CropConfig(rounds=1))
    return world, world.save(tmp_path_factory.mktemp("crop") / "crop.npz")


def test_the_policy_steers_the_abf_through_blood_in_the_dpd_crop(crop, tmp_path):
    from bench import transfer

    world, path = crop
    out = tmp_path / "run"
    out.mkdir()
    values = resolve(ALL_PARAMS, {"world": "dpd", "geometry": str(path), "policy": "vracer", "dpd.box": "",
                                  "dpd.density": 3.0, "dpd.reynolds": 40.0, "dpd.blood": 0.05,
                                  "dpd.blood_vertices": 42, "dpd.blood_cell_scale": 0.6, "sde.t_max": 0.4,
                                  "dpd.membranes_dir": str(tmp_path / "cells")})
    summary = run_in_process(values, out / "dpd-000.mcap", flow=world)
    assert summary["error"] is None
    assert [o["outcome"] for o in summary["outcomes"]] == ["timed_out"] and summary["outcomes"][0]["steps"] == 4
    t, x = transfer.dpd_trajectory(out)
    assert len(t) == 4
    route = np.asarray(world.meta["target_path"])
    progress = route_progress(route, x)
    assert progress[-1] > progress[0] + 0.2  # carried and steered along the route: the flow is there from t = 0
    frames = read_frames(tmp_path / "cells")
    assert len(frames) == 4 and len(frames[-1]["vertices_m"]) >= 2
    v = frames[-1]["vertices_m"].reshape(-1, 3) / 1e-6
    assert np.all(world.sdf_at(v) < 0)  # every membrane vertex in the lumen

    args = transfer.parser().parse_args(["--out", str(out), "--sde-trials", "4", "--t-max", "60", "--density", "3",
                                         "--reynolds", "40", "--blood", "0.05"])
    res = transfer.report(args, world, transfer.reduced_model(args, world, out), out, [summary])
    assert res["reduced_model"]["crop"]["reached"] == 4 and res["reduced_model"]["crop"]["median_travel_time_s"] > 0
    assert not res["dpd"]["reached"] and res["ratio"]["travel_time_ratio"] is None  # 0.4 ms is too short for that
    assert res["ratio"]["partial_ratio"] > 0 and res["dpd"]["furthest_progress"] == pytest.approx(progress.max())
    json.dumps(res)  # the record is JSON


def test_a_dpd_sitting_that_fails_ends_the_transfer_command_non_zero(crop, tmp_path, capsys, monkeypatch):
    """A sitting whose abf-run stops on an error (here a cell mesh of 43 vertices, not 10 n^2 + 2) is reported and
    the command exits 3, with the report of what ran written all the same: never a failure with exit 0."""
    from bench import transfer

    world, path = crop
    out = tmp_path / "run"
    out.mkdir()
    (out / "crop.npz").write_bytes(path.read_bytes())
    monkeypatch.setattr("abf_ros.benchmarking.RESULTS", tmp_path / "results")  # not the repository's records
    rc = transfer.main(["--out", str(out), "--sde-trials", "2", "--t-max", "60", "--density", "3", "--reynolds", "40",
                        "--blood", "0.05", "--blood-vertices", "43", "--budget-s", "120"])
    assert rc == 3
    assert "transfer: error: the DPD sitting stopped" in capsys.readouterr().err
    assert not json.loads((out / "transfer.json").read_text())["dpd"]["reached"]
    assert len(list((tmp_path / "results").glob("transfer_*.json"))) == 1
