"""Blood in the loop (reduced size, CPU): the DPD loop world with red cells runs control steps, writes the cells'
meshes for the replay, resumes from a checkpoint exactly (membranes included), and abf-run takes --blood."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from abf_ros.geometry.toy import bifurcation
from abf_ros.units import UnitSystem
from sim_node.loop import SimLoop
from sim_node.worlds.dpd.config import DPDWorldConfig
from sim_node.worlds.dpd.membrane import Membranes
from sim_node.worlds.dpd.membrane_frames import read_frames
from sim_node.worlds.dpd.units import RBCParameters
from sim_node.worlds.dpd_loop import DPDLoopWorld
from tests.unit.test_dpd_engine import TINY_ABF

#: Cells of 4 um (the published shape scaled by 0.51), 42 vertices, in a 10 x 9 x 9 um box.
S = 4.0 / 7.82
RBC = RBCParameters(diameter_um=4.0, area_um2=135.0 * S**2, volume_um3=94.0 * S**3)
CMD = RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=50.0)


def _world(blood: float = 0.12, membranes_dir: str = "") -> DPDLoopWorld:
    config = DPDWorldConfig(box="10,9,9", density=5.0, reynolds=1.0, blood=blood, blood_vertices=42,
                            membranes_dir=membranes_dir)
    return DPDLoopWorld(bifurcation(), config, 1.0, 2, UnitSystem(), shape=TINY_ABF, moment_n_m_per_t=1.57e-14,
                        rbc=RBC)


def test_the_loop_runs_control_steps_with_blood(tmp_path):
    world = _world(membranes_dir=str(tmp_path / "cells"))
    control = 10 * world.units.to_si_time(world.params.dt)  # 10 DPD steps a control step
    units = UnitSystem()
    loop = SimLoop(world=world, flow=world.flow, dt=control / units.time_s, t_max=1.0, target_radius=1.0,
                   episodes=1, units=units)
    assert "red cells at hematocrit 0.12" in world.describe(control)  # said before the first reset builds them
    loop.start_next()
    cells = next(p for p in world.sim.sets if isinstance(p, Membranes))
    assert {"solvent", "cytosol", "rbc"} <= {p.name for p in world.sim.sets}
    assert f"{cells.ncells} red cells of 42 vertices, hematocrit 0.1" in world.describe(control)
    x0 = world.sim.positions(cells)
    for _ in range(3):
        loop.advance(CMD)
    assert np.isfinite(world.position).all()
    d = world.sim.positions(cells) - x0
    box = np.asarray(world.sim.domain.box)
    moved = np.linalg.norm(d - box * np.round(d / box), axis=1)
    assert 0 < moved.mean() < 0.5
    frames = read_frames(tmp_path / "cells")
    assert len(frames) == 3
    t = [float(f["t_s"][0]) for f in frames]
    assert t == pytest.approx([control, 2 * control, 3 * control], rel=1e-3)  # the loop's clock is in ns
    assert world.sim.state.step == 30
    v = frames[-1]["vertices_m"]
    assert v.shape == (cells.ncells, 42, 3) and frames[-1]["triangles"].shape == (80, 3)
    # the cells are drawn around the ABF, in metres of the policy's frame
    spread = np.linalg.norm(v.reshape(-1, 3) - world.position * UnitSystem().length_m, axis=1)
    assert spread.max() < 10e-6


def test_a_blood_world_resumes_from_its_checkpoint_exactly(tmp_path):
    world = _world()
    world.reset(0, world.flow.inlet)
    dt_s = world.units.to_si_time(world.params.dt)
    world.advance(CMD, 0.0, 10 * dt_s)
    path = world.save_state(tmp_path / "ckpt.npz", {"k": 1})
    world.advance(CMD, 10 * dt_s, 10 * dt_s)
    cells = world.cells
    a = world.position, world.sim.positions(cells)
    assert world.load_state(path) == {"k": 1}
    world.advance(CMD, 10 * dt_s, 10 * dt_s)
    np.testing.assert_array_equal(a[0], world.position)
    np.testing.assert_array_equal(a[1], world.sim.positions(world.cells))
    with pytest.raises(ConfigError, match="checkpoint"):
        _world(blood=0.0).load_state(path)


def test_abf_run_takes_blood():
    from abf_app.launch import ALL_PARAMS, build_parser
    from abf_ros.params import overrides_from_args

    args = build_parser().parse_args(["--world", "dpd", "--blood", "0.25"])
    assert overrides_from_args(args, ALL_PARAMS) == {"world": "dpd", "dpd.blood": 0.25}
    with pytest.raises(ConfigError, match="dpd.blood"):
        overrides_from_args(build_parser().parse_args(["--blood", "0.9"]), ALL_PARAMS)
