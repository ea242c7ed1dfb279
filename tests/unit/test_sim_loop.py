"""The simulator's loop logic without ROS: exact clock, episode ends, time limits."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from abf_ros.geometry.toy import bifurcation
from abf_ros.sde_params import SDEParams
from abf_ros.units import UnitSystem
from sim_node.loop import SimLoop
from sim_node.worlds.sde_loop import SDELoopWorld


def _loop(**kw):
    flow = bifurcation()
    params = SDEParams(noise_D=0.0123, t_max=kw.pop("t_max", 500.0))
    world = SDELoopWorld(flow, params, seed=1, units=UnitSystem())
    return SimLoop(world=world, flow=flow, dt=params.dt, t_max=params.t_max, target_radius=params.target_radius,
                   **kw)


def test_clock_is_exact_integer_nanoseconds():
    loop = _loop()
    loop.start_next()
    assert loop.dt_ns == 100_000  # 0.1 time units of 1 ms
    for _ in range(10):
        loop.advance(RotatingField(axis=(1, 0, 0)))
    assert loop.t_ns == 1_000_000


def test_the_clock_origin_shifts_the_stamps_not_the_world():
    loops = {origin: _loop(clock_origin_ns=origin) for origin in (0, 654_321 * 10**9)}
    runs = {}
    for origin, loop in loops.items():
        starts = [loop.start_next().t_ns]
        poses = []
        for k in range(50):
            loop.advance(RotatingField(axis=(1.0, 0.1 * np.sin(k), 0.0), reference_time_s=k * 1e-4))
            poses.append(loop.world.position.copy())
        runs[origin] = (starts[0], loop.t_ns, np.array(poses))
    (s0, t0, p0), (s1, t1, p1) = runs.values()
    assert (s0, t0) == (0, 5_000_000) and (s1, t1) == (654_321 * 10**9, 654_321 * 10**9 + 5_000_000)
    np.testing.assert_array_equal(p0, p1)


def test_field_off_means_no_swimming_and_a_timeout():
    loop = _loop(t_max=20.0)
    loop.start_next()
    events = []
    while not loop.finished:
        events += loop.advance(None)  # passive tracer: carried by the flow only
    assert [e.outcome for e in events] == ["timed_out"]
    assert events[0].steps == 200


def test_swimming_towards_the_target_reaches_it_and_starts_the_next_episode():
    loop = _loop(episodes=2)
    loop.start_next()
    events = []
    while not loop.finished:
        p = loop.flow.target - loop.world.position
        events += loop.advance(RotatingField(axis=tuple(p)))
    assert [e.outcome for e in events] == ["reached", "started", "reached"]
    assert all(e.distance <= 5.0 for e in events if e.outcome == "reached")
    assert loop.summary()["success_rate"] == 1.0
    assert np.isclose(loop.summary()["time_to_target_s"][0], events[0].steps * 1e-4)


def test_episodes_must_be_positive():
    with pytest.raises(ConfigError):
        _loop(episodes=0)


def test_a_checkpoint_needs_a_world_that_can_save_itself(tmp_path):
    from sim_node.loop import LoopCheckpoint

    with pytest.raises(ConfigError, match="SDELoopWorld"):
        _loop(checkpoint=LoopCheckpoint(str(tmp_path / "run.npz")))
    with pytest.raises(ConfigError, match="every"):
        LoopCheckpoint(str(tmp_path / "run.npz"), every=0)
