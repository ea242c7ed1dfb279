"""abf-figures: the figures of one real run are written with the numbers behind them, and missing ones say why."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from abf_app.figures import main
from abf_app.replay.figures import recording_figures
from abf_ros.recording.reader import read_recording
from msgs_schema import contract


@pytest.fixture(scope="module")
def world(toy_world):
    return toy_world


@pytest.fixture(scope="module")
def recording(toy_recording) -> Path:
    return toy_recording


def rows(path: str) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_run_figures_are_written_with_their_numbers(recording, world, tmp_path):
    rec = read_recording(recording)
    results = recording_figures(rec, world, tmp_path)
    assert [r.name for r in results] == ["trajectory", "distance_to_target", "z_vs_time", "speed_vs_time"]
    n = rec.counts[contract.POSE.name]
    for r in results:
        assert r.status == "written", r.reason
        assert Path(r.png).stat().st_size > 10_000
        assert "paper:" in r.comparison
        assert all(Path(f).is_file() for f in r.data)
    traj = rows(results[0].data[0])
    assert len(traj) == n
    np.testing.assert_allclose([float(traj[-1][k]) for k in ("x_um", "y_um", "z_um")], rec.position[-1] * 1e6,
                               rtol=1e-6)
    dist = json.loads(Path(results[1].data[1]).read_text())
    assert dist["final_um"] < dist["initial_um"]
    assert dist["outcome"]["outcome"] == "reached"
    speed = json.loads(Path(results[3].data[1]).read_text())
    assert speed["mean_speed_window_mm_s"] > 0 and speed["mean_drift_mm_s"] > 0


def test_cut_recording_still_gives_figures(recording, world, tmp_path):
    data = recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec = read_recording(cut)
    results = recording_figures(rec, world, tmp_path / "figs")
    assert all(r.status == "written" for r in results)
    assert "no episode ended (recording cut short)" in results[0].comparison


def test_abf_figures_writes_an_index_of_every_figure(recording, tmp_path):
    out = tmp_path / "figures"
    assert main(["--recording", str(recording), "--out", str(out), "--root", str(tmp_path)]) == 0
    index = json.loads((out / "index.json").read_text())
    names = {r["name"]: r for r in index}
    for name in ("trajectory", "distance_to_target", "z_vs_time", "speed_vs_time", "sdf_slice", "velocity_x"):
        assert names[name]["status"] == "written"
        assert (out / Path(names[name]["png"]).name).is_file()
    # parts whose results do not exist under this (empty) root are listed as missing, with the reason
    for name in ("training", "dpd", "calibration"):
        assert names[name]["status"] == "skipped" and names[name]["reason"]
    assert "missing" in (out / "index.md").read_text()


def test_without_a_recording_and_no_run_the_run_figures_are_missing(tmp_path):
    out = tmp_path / "figures"
    assert main(["--out", str(out), "--root", str(tmp_path), "--no-run", "--geometry", "toy-bifurcation",
                 "--only", "run", "world"]) == 0
    names = {r["name"]: r for r in json.loads((out / "index.json").read_text())}
    assert names["run"]["status"] == "skipped" and "no recording" in names["run"]["reason"]
    assert names["sdf_slice"]["status"] == "written"


def test_every_figure_from_the_current_results_is_free_of_nan(recording, tmp_path, monkeypatch):
    """All groups, from this repository's own result files: no title, label, legend or band says 'nan'."""
    import re

    from matplotlib.figure import Figure

    root = Path(__file__).resolve().parents[2]
    seen: list[str] = []
    save = Figure.savefig

    def checked(fig, *args, **kwargs):
        texts = [t.get_text() for t in fig.texts]
        for ax in fig.axes:
            texts += [ax.get_title(loc) for loc in ("left", "center", "right")]
            texts += [ax.get_xlabel(), ax.get_ylabel()]
            legend = ax.get_legend()
            texts += [t.get_text() for t in legend.get_texts()] if legend else []
        seen.extend(texts)
        bad = [t for t in texts if re.search(r"\bnan\b", t, re.IGNORECASE)]
        assert not bad, bad
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", checked)
    out = tmp_path / "all"
    assert main(["--recording", str(recording), "--geometry", "toy-bifurcation", "--out", str(out), "--root",
                 str(root), "--no-run"]) == 0
    index = json.loads((out / "index.json").read_text())
    written = {r["name"] for r in index if r["status"] == "written"}
    assert {"dpd_speed_vs_frequency", "calibration", "success_vs_noise", "seeds"} <= written, index
    assert not [r["comparison"] for r in index if re.search(r"\bnan\b", r["comparison"], re.IGNORECASE)]
    assert any("step-out 9.24 Hz" in t for t in seen)  # the README's Fig. 2 result
