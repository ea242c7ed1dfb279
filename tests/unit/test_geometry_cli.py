"""The abf-geometry and abf-flow commands: help, generate -> info -> figures, solve, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from abf_app.flow_cli import main as flow_main
from abf_app.geometry_cli import main as geometry_main
from abf_ros.geometry.world import CapillaryFlow


@pytest.mark.parametrize("argv", [["--help"], ["generate", "--help"], ["import", "--help"], ["info", "--help"],
                                  ["figures", "--help"]])
def test_geometry_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        geometry_main(argv)
    assert e.value.code == 0
    assert "usage: abf-geometry" in capsys.readouterr().out


def test_flow_help(capsys):
    with pytest.raises(SystemExit):
        flow_main(["solve", "--help"])
    assert "unit maximum" in capsys.readouterr().out


def test_generate_solve_info_figures(tmp_path, capsys):
    out = tmp_path / "net.npz"
    assert geometry_main(["generate", "--preset", "retina-small", "--spacing", "4", "--no-flow", "--quiet",
                          "-o", str(out)]) == 0
    assert CapillaryFlow.load(out).meta["flow"] is None
    assert flow_main(["solve", str(out), "-o", str(tmp_path / "solved.npz"), "--unit-max", "--quiet"]) == 0
    solved = CapillaryFlow.load(tmp_path / "solved.npz")
    assert solved.meta["flow"]["inlet_max"] == pytest.approx(1.0)
    assert geometry_main(["info", str(tmp_path / "solved.npz")]) == 0
    text = capsys.readouterr().out
    assert "48 x 44 x 6" in text and "MINRES" in text
    assert geometry_main(["figures", str(tmp_path / "solved.npz"), "-o", str(tmp_path / "figs")]) == 0
    pngs = sorted(p.name for p in (tmp_path / "figs").glob("*.png"))
    assert pngs == ["sdf_z12.png", "velocity_x_z12.png", "velocity_y_z12.png"]
    from matplotlib.image import imread

    img = imread(tmp_path / "figs" / "velocity_x_z12.png")
    assert img.shape[0] > 200 and np.std(img[..., :3]) > 0.01  # a picture, not a blank page


def test_errors_are_one_clear_line(tmp_path, capsys):
    np.save(tmp_path / "empty.npy", np.zeros((8, 8)))
    assert geometry_main(["import", str(tmp_path / "empty.npy"), "--quiet"]) == 2
    assert "empty" in capsys.readouterr().err
    assert geometry_main(["import", str(tmp_path / "vessels.xyz")]) == 2
    assert "suffix" in capsys.readouterr().err
    assert flow_main(["solve", str(tmp_path / "missing.npz")]) == 2
    assert "no capillary-flow file" in capsys.readouterr().err
