"""The policy figures (paper Fig. 'rl:policy' and 'rl:policy:value'): the sampled direction field and the
files abf-figures writes (the route and its bifurcations: test_routes)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from abf_app.figures import main
from abf_app.streamlines import policy_figures, sample_plane
from policy_node.policies import load_policy
from tests.unit.test_routes import straight_tube

SHIPPED_TOY = Path(__file__).resolve().parents[2] / "policy_node" / "data" / "toy-bifurcation-vracer.pt"


class ConstantPolicy:
    """p_hat = ``direction`` everywhere (not normalised: the figures must normalise it)."""

    name = "constant"

    def __init__(self, direction: tuple[float, float, float]) -> None:
        self.direction = np.asarray(direction, dtype=float)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.tile(self.direction, (len(x), 1))


@pytest.mark.parametrize("z", [None, 12.0], ids=["en-face", "plane"])
def test_a_policy_along_x_gives_streamlines_along_x(toy_world, z):
    field = sample_plane(toy_world, ConstantPolicy((3.0, 0.0, 4.0)), z=z)
    lumen = field.lumen
    assert 0.05 < lumen.mean() < 0.5
    p = field.direction[lumen]
    # p = p_hat / |p_hat| = (0.6, 0, 0.8): in-plane (0.6, 0), so the streamlines run along +x
    np.testing.assert_allclose(p, np.tile([0.6, 0.0], (len(p), 1)), atol=1e-12)
    assert np.isnan(field.direction[~lumen]).all()
    assert field.value is None
    speed = field.speed[lumen]
    assert 1.5 < speed.max() <= 2.0 + 1e-6  # Poiseuille: twice the unit mean inlet velocity on the axis


def test_time_optimal_figures_and_their_numbers(toy_world, tmp_path):
    policy = load_policy("optimal-control", toy_world)
    made = policy_figures(toy_world, policy, tmp_path)
    assert made.bifurcations_png.stat().st_size > 20_000 and made.value_png.stat().st_size > 20_000
    n = json.loads(made.json_path.read_text())
    assert n["policy"] == "optimal-control" and n["world"] == "toy-bifurcation"
    assert n["bifurcations_drawn"] == [0]
    for b in n["bifurcations"]:
        assert toy_world.sdf_at(np.array(b["centre"])) < 0
    value = n["value"]
    assert "T*" in value["label"]
    assert np.isfinite(value["min"]) and np.isfinite(value["max"]) and value["min"] < value["max"] <= 0.0
    # where the target is reachable, -T* is finite; the lower branch downstream of the split is not (U = 0.2
    # against ~1.5 U_in), so some of the lumen is
    assert 0.2 < value["fraction_finite"] < 1.0
    assert n["network"]["streamline_segments"] > 0 and n["target_radius"] == 5.0


def test_a_straight_tube_draws_the_network_figure_only(tmp_path):
    made = policy_figures(straight_tube(), ConstantPolicy((1.0, 0.0, 0.0)), tmp_path)
    assert made.bifurcations_png is None and made.value_png.is_file()
    assert made.numbers["value"] is None and made.numbers["network"]["streamline_segments"] > 0


@pytest.mark.skipif(not SHIPPED_TOY.is_file(), reason="no shipped toy-bifurcation policy")
def test_learned_policy_shows_its_state_value(toy_world, tmp_path):
    made = policy_figures(toy_world, load_policy(str(SHIPPED_TOY), toy_world), tmp_path)
    value = made.numbers["value"]
    assert value["label"].startswith("state value V(s)") and value["fraction_finite"] == 1.0
    assert value["min"] < value["max"]


def test_abf_figures_draws_them_for_its_policy(tmp_path):
    out = tmp_path / "figures"
    assert main(["--out", str(out), "--root", str(tmp_path), "--no-run", "--geometry", "toy-bifurcation", "--only",
                 "policy_streamlines", "--policy", "greedy"]) == 0
    entries = {e["name"]: e for e in json.loads((out / "index.json").read_text())}
    assert set(entries) == {"policy_streamlines_bifurcations", "policy_streamlines_value"}
    for e in entries.values():
        assert e["status"] == "written", e["reason"]
        assert Path(e["png"]).is_file() and e["comparison"].startswith("greedy streamlines")
    assert "no value" in entries["policy_streamlines_value"]["comparison"]
    numbers = json.loads(Path(entries["policy_streamlines_value"]["data"][0]).read_text())
    assert numbers["policy"] == "greedy"


def test_abf_figures_says_why_when_the_policy_cannot_load(tmp_path):
    out = tmp_path / "figures"
    assert main(["--out", str(out), "--root", str(tmp_path), "--no-run", "--geometry", "toy-bifurcation", "--only",
                 "policy_streamlines", "--policy", str(tmp_path / "missing.pt")]) == 0
    (entry,) = json.loads((out / "index.json").read_text())
    assert entry["status"] == "skipped" and "missing.pt" in entry["reason"]
