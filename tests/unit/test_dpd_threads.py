"""The threaded CPU step of the DPD engine computes exactly what the one-thread step does."""

from __future__ import annotations

import numpy as np
import pytest

from abf_ros.errors import ConfigError
from abf_ros.parallel import LaunchPool, resolve_threads, split_range
from field_node.field import RotatingField
from sim_node.worlds.dpd.abf import HelixShape
from sim_node.worlds.dpd.experiments import build_abf_simulation, tube_grid
from sim_node.worlds.dpd.simulation import ConstantForce, SDFWall, Simulation
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem

SMALL = DPDParams(number_density=5.0)
TINY_ABF = HelixShape(helix_diameter=2.0, length=4.0, turns=1.0, cross_section=(0.8, 1.2))


def _abf_in_tube(threads: int) -> Simulation:
    """Every kind of launch at once: solvent, frozen wall particles with bounce-back, a body force and a rigid ABF
    turned by a field."""
    grid, sdf = tube_grid(radius=3.0, length=8.0, thickness=1.5, spacing=0.5)
    sim, _, _ = build_abf_simulation(SMALL, DPDUnitSystem(params=SMALL), (0.0, 0.0, 0.0), TINY_ABF, device="cpu",
                                     seed=2, wall=SDFWall("tube", grid, sdf), forcing=ConstantForce((0.2, 0, 0)),
                                     threads=threads)
    sim.set_field(RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=2e4, magnitude_t=5e-3))
    return sim


@pytest.mark.parametrize("threads", [2, 3])
def test_threaded_step_is_bitwise_the_one_thread_step(threads):
    one, many = _abf_in_tube(1), _abf_in_tube(threads)
    one.run(40)
    many.run(40)
    assert (one.threads, many.threads) == (1, threads)
    a, b = one.state_dict(), many.state_dict()
    for key in Simulation._STATE:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert one.bounce_counts() == many.bounce_counts()
    assert one.bounce_counts()[0] > 0


def test_default_threads_follow_the_cpus_but_not_below_a_minimum_share():
    assert resolve_threads(None, 10, 100) == 1
    assert resolve_threads(None, 10**9, 1) >= 1
    assert resolve_threads(5, 1, 100) == 5
    with pytest.raises(ConfigError, match="threads"):
        resolve_threads(0, 10, 1)
    assert split_range(10, 3) == [(0, 3), (3, 6), (6, 10)]
    out = []
    LaunchPool(3).run([lambda k=k: out.append(k) for k in range(5)])
    assert sorted(out) == list(range(5))
