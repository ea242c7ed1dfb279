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
    for attr in ("pose_t", "position", "orientation", "direction_t", "direction", "target"):
        a, b = getattr(golden, attr), getattr(fresh, attr)
        assert a.shape == b.shape, f"{attr}: {a.shape} before the move, {b.shape} now"
        np.testing.assert_array_equal(a, b, err_msg=attr)
    # One answer per pose in lockstep; the field node's stop command after the last one (stamped like it) may
    # or may not reach the recorder before it closes, in either run.
    n = len(golden.pose_t)
    for stamps, arrays in (("command_t", {f"command.{k}": v for k, v in golden.command.items()}),
                           ("field_t", {"field_b": golden.field_b}), ("coils_t", {"currents": golden.currents})):
        assert len(getattr(golden, stamps)) >= n and len(getattr(fresh, stamps)) >= n, stamps
        np.testing.assert_array_equal(getattr(golden, stamps)[:n], getattr(fresh, stamps)[:n], err_msg=stamps)
        for name, a in arrays.items():
            b = fresh.command[name[8:]] if name.startswith("command.") else getattr(fresh, name)
            np.testing.assert_array_equal(a[:n], b[:n], err_msg=name)
    assert golden.events == fresh.events
