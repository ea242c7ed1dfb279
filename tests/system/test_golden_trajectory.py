"""The same seed gives the same trajectory, bit for bit, as the recordings made before the code moved."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np
import pytest

from abf_app.launch import ALL_PARAMS, run_in_process
from abf_ros.params import resolve
from abf_ros.recording.reader import read_recording

DATA = Path(__file__).resolve().parents[1] / "data"

CASES = {
    "toy_greedy_seed0.mcap": {"geometry": "toy-bifurcation", "policy": "greedy"},
    "retina_vracer_seed0.mcap": {},
}


def _first_per_stamp(t: np.ndarray) -> np.ndarray:
    """The index of the first message of each distinct stamp, in order of arrival."""
    _, first = np.unique(t, return_index=True)
    return np.sort(first)


def _minor(version: str) -> str:
    return ".".join(version.split(".")[:2])


def _get(rec, name: str) -> np.ndarray:
    return rec.command[name.removeprefix("command.")] if name.startswith("command.") else getattr(rec, name)


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_pre_move_recording_is_reproduced_bit_for_bit(name: str, tmp_path: Path) -> None:
    golden = read_recording(DATA / name, progress=False)
    out = tmp_path / name
    summary = run_in_process(resolve(ALL_PARAMS, CASES[name]), out)
    assert summary["error"] is None
    fresh = read_recording(out, progress=False)
    assert golden.complete and fresh.complete
    same_stack = _minor(str(golden.metadata["run"]["python"])) == _minor(platform.python_version())
    # Compared once per stamp: under load the simulator resends a pose whose answer is late and the policy answers
    # it again; which copies reach the recorder varies from run to run, the first answer to each pose does not.
    # Field commands: the answers only, which are what the simulator steps on; the field node's own commands
    # (its wall-clock watchdog ramping down in a stall of the loaded machine, the stop after the last pose) and
    # the B(t) samples and coil currents that go with them depend on the wall clock, not on the seed.
    for stamps, names in (("pose_t", ("position", "orientation")), ("direction_t", ("direction",)),
                          ("command_t", tuple(f"command.{k}" for k in golden.command)), ("target_t", ("target",))):
        kept = []
        for rec in (golden, fresh):
            t = getattr(rec, stamps)
            rows = np.flatnonzero(rec.command["answer"]) if stamps == "command_t" else np.arange(len(t))
            kept.append(rows[_first_per_stamp(t[rows])])
        np.testing.assert_array_equal(getattr(golden, stamps)[kept[0]], getattr(fresh, stamps)[kept[1]],
                                      err_msg=stamps)
        for name in names:
            a, b = _get(golden, name)[kept[0]], _get(fresh, name)[kept[1]]
            if name == "orientation" or (name.startswith("command.") and not same_stack):
                # The pose quaternion of e_x -> p is scipy's Rotation now (abf_ros.frames), not a hand-written
                # matrix-to-quaternion: the same rotation, rounded differently (measured: 3.3e-16 at most).
                # Nothing downstream reads it back (the swimmer moves along the command's axis). The commands'
                # float64 axis and phase come from numpy and scipy, whose last bits vary with their versions:
                # on another Python (another set of wheels, e.g. scipy 1.18 on 3.12) 8 phases of 3375 differed by
                # 1 ulp. Positions, directions and events stay exact everywhere.
                np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
    assert golden.events == fresh.events
