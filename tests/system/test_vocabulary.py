"""One vocabulary: --geometry is the capillary network in every command, --world the sde|dpd world of abf-run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from abf_ros.cli import Parser, add_geometry_argument

BIN = Path(sys.executable).parent


@pytest.mark.parametrize("name", ["abf-run", "abf-eval", "abf-train", "abf-figures", "abf-replay", "abf-sim",
                                  "abf-policy"])
def test_the_network_is_geometry_everywhere(name):
    out = subprocess.run([str(BIN / name), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--geometry" in out.stdout
    assert ("--world" in out.stdout) == (name in ("abf-run", "abf-sim")), out.stdout


def test_the_old_spelling_works_for_one_release_and_says_so(capsys):
    parser = Parser(prog="abf-x")
    add_geometry_argument(parser, default="retina")
    assert parser.parse_args([]).geometry == "retina"
    assert parser.parse_args(["--world", "toy-bifurcation"]).geometry == "toy-bifurcation"
    assert "abf-x: warning: --world for the network is deprecated" in capsys.readouterr().err
    assert parser.parse_args(["--geometry", "retina-small"]).geometry == "retina-small"
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(("name", "flags"), [("abf-run", ["--sde.swim-speed", "--sde.t-max", "--dpd.box", "--lab.fps",
                                                          "--lab.sde.dt"]),
                                             ("abf-sim", ["--sde.swim-speed", "--sde.noise-D", "--dpd.reynolds"]),
                                             ("abf-lab", ["--sde.noise-D", "--sde.dt", "--fps"])])
def test_a_nested_setting_has_one_dotted_spelling(name, flags):
    """sde.swim_speed is --sde.swim-speed on every command line (and -p sde.swim_speed:=... in --ros-args); the
    flat names of before (--swim-speed, --dpd-box, --lab-fps) are gone, not a second spelling."""
    out = subprocess.run([str(BIN / name), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and all(f in out.stdout for f in flags), out.stdout
    assert not any(f in out.stdout for f in ("--swim-speed", "--noise-D", "--dpd-box", "--lab-fps", "--t-max"))
