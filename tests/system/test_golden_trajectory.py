"""The same seed gives the same trajectory, bit for bit, as the recordings made before the code moved."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from abf_ros.launch import ALL_PARAMS, run_in_process
from abf_ros.params import resolve
from abf_ros.replay.recording import read_recording

DATA = Path(__file__).resolve().parents[1] / "data"

CASES = {
    "toy_greedy_seed0.mcap": {"geometry": "toy-bifurcation", "policy": "greedy"},
    "retina_vracer_seed0.mcap": {},
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_pre_move_recording_is_reproduced_bit_for_bit(name: str, tmp_path: Path) -> None:
    golden = read_recording(DATA / name, progress=False)
    out = tmp_path / name
    summary = run_in_process(resolve(ALL_PARAMS, CASES[name]), out)
    assert summary["error"] is None
    fresh = read_recording(out, progress=False)
    assert golden.complete and fresh.complete
    for attr in ("pose_t", "position", "orientation", "direction_t", "direction", "command_t", "target", "field_t",
                 "field_b", "coils_t", "currents"):
        a, b = getattr(golden, attr), getattr(fresh, attr)
        assert a.shape == b.shape, f"{attr}: {a.shape} before the move, {b.shape} now"
        if attr == "orientation":
            # The pose quaternion of e_x -> p is scipy's Rotation now (abf_ros.frames), not a hand-written
            # matrix-to-quaternion: the same rotation, rounded differently (measured: 3.3e-16 at most). Nothing
            # downstream reads it back (the swimmer moves along the command's axis), so the trajectory is exact.
            np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12, err_msg=attr)
        else:
            np.testing.assert_array_equal(a, b, err_msg=attr)
    for key, a in golden.command.items():
        np.testing.assert_array_equal(a, fresh.command[key], err_msg=f"command.{key}")
    assert golden.events == fresh.events
