"""The batch SDE engine: determinism per walker, the reward, the walls, and the SDE's statistics."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from abf_ros.errors import ConfigError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.toy import bifurcation
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.periodic import minimum_image
from abf_ros.sde_params import SDEParams
from sim_node.worlds.sde import SDEWorld

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


@pytest.fixture(scope="module")
def flow():
    return bifurcation()


def open_box(velocity=(0.0, 0.0, 0.0)) -> CapillaryFlow:
    """A periodic box of fluid with uniform flow: free diffusion and drift."""
    g = Grid((8, 8, 8), 4.0, periodic=(True, True, True))
    vel = np.broadcast_to(np.asarray(velocity, dtype=float), (*g.shape, 3))
    return CapillaryFlow(g, -np.ones(g.shape), vel, inlet=[1.0, 1.0, 1.0], target=[17.0, 17.0, 17.0])


def run(world: SDEWorld, steps: int, direction=(1.0, 0.0, 0.0)) -> np.ndarray:
    p = np.tile(direction, (world.n, 1))
    return np.array([world.step(p).position for _ in range(steps)])


@pytest.mark.parametrize("device", DEVICES)
def test_walker_k_of_a_batch_is_the_single_walker_k(flow, device):
    prm = SDEParams(noise_D=0.5)
    batch = SDEWorld(flow, prm, num_walkers=5, seed=7, device=device)
    batch.reset()
    traj = run(batch, 40)
    for k in (0, 3):
        one = SDEWorld(flow, prm, num_walkers=1, seed=7, device=device, walker_ids=np.array([k]))
        one.reset()
        np.testing.assert_array_equal(run(one, 40)[:, 0], traj[:, k])
    assert np.ptp(traj[-1], axis=0).max() > 1.0  # the walkers did follow different noise


def test_threads_do_not_change_trajectories(flow):
    prm = SDEParams(noise_D=0.5)
    worlds = [SDEWorld(flow, prm, num_walkers=1200, seed=2, threads=t) for t in (1, 3)]
    assert worlds[1].threads == 3
    trajs = []
    for w in worlds:
        w.reset()
        trajs.append(run(w, 20))
    np.testing.assert_array_equal(trajs[0], trajs[1])


def test_seed_reproduces_and_distinguishes(flow):
    def final(seed):
        w = SDEWorld(flow, SDEParams(noise_D=0.5), num_walkers=4, seed=seed)
        w.reset()
        return run(w, 30)[-1]

    np.testing.assert_array_equal(final(1), final(1))
    assert not np.array_equal(final(1), final(2))


@pytest.mark.parametrize("device", DEVICES)
def test_step_device_equals_step(flow, device):
    prm = SDEParams(noise_D=0.3)
    a = SDEWorld(flow, prm, num_walkers=6, seed=4, device=device)
    b = SDEWorld(flow, prm, num_walkers=6, seed=4, device=device)
    a.reset()
    b.reset()
    p = np.random.default_rng(0).normal(size=(6, 3))
    pw = wp.array(p.astype(np.float32), dtype=wp.float32, device=device)
    for _ in range(15):
        ra = a.step(p)
        rb = b.step_device(pw)
        np.testing.assert_array_equal(ra.position, rb.position.numpy())
        np.testing.assert_array_equal(ra.reward, rb.reward.numpy())


def test_reward_telescopes_and_done_walkers_freeze(flow):
    prm = SDEParams(noise_D=0.2, t_max=3.0, time_penalty=1.0)
    w = SDEWorld(flow, prm, num_walkers=3, seed=0)
    x0 = w.reset()
    total = np.zeros(3)
    steps = 0
    while not w.done.all():
        res = w.step(np.tile([1.0, 0.0, 0.0], (3, 1)))
        total += res.reward
        steps += 1
    assert steps == prm.max_steps == 30
    assert res.truncated.all() and not res.reached.any()
    d0, d1 = w.distance_to_target(x0), w.distance_to_target(w.position)
    np.testing.assert_allclose(total, -prm.time_penalty * prm.t_max + d0 - d1, atol=1e-3)
    frozen = w.position
    res = w.step(np.ones((3, 3)))
    np.testing.assert_array_equal(res.position, frozen)
    assert not res.reward.any() and not res.truncated.any()
    # Restarting one walker leaves the others done.
    w.reset(mask=np.array([False, True, False]))
    np.testing.assert_array_equal(w.done, [True, False, True])
    np.testing.assert_allclose(w.position[1], flow.inlet, atol=1e-5)


def test_shaping_potential_replaces_the_euclidean_distance(flow):
    from abf_ros.geometry.grid import trilinear

    prm = SDEParams(noise_D=0.2, t_max=3.0, time_penalty=1.0)
    potential = 3.0 * flow.grid.points()[..., 0] + 7.0  # a field with a known value everywhere
    w = SDEWorld(flow, prm, num_walkers=3, seed=0, potential=potential)
    x0 = w.reset()
    total = np.zeros(3)
    while not w.done.all():
        total += w.step(np.tile([1.0, 0.0, 0.0], (3, 1))).reward
    phi0, phi1 = trilinear(flow.grid, potential, x0), trilinear(flow.grid, potential, w.position)
    np.testing.assert_allclose(total, -prm.t_max + phi0 - phi1, rtol=1e-4, atol=1e-3)
    assert not np.allclose(phi0 - phi1, w.distance_to_target(x0) - w.distance_to_target(w.position), atol=1.0)
    with pytest.raises(ConfigError, match="potential"):
        SDEWorld(flow, prm, 3, potential=np.zeros((2, 2, 2)))


def test_reaching_the_target_ends_the_episode(flow):
    start = flow.target + np.array([-7.0, -3.0, 0.0])
    w = SDEWorld(flow, SDEParams(swim_speed=2.0, noise_D=0.0), num_walkers=1)
    w.reset(start[None])
    for _ in range(100):
        res = w.step(flow.target - w.position)
        if res.reached[0]:
            break
    assert res.reached[0] and w.done[0]
    assert w.distance_to_target(w.position)[0] < 5.0
    never = SDEWorld(flow, SDEParams(noise_D=0.1, target_radius=0.0, t_max=1.0), num_walkers=8)
    never.reset(np.broadcast_to(flow.target, (8, 3)))
    res = [never.step(np.zeros((8, 3))) for _ in range(10)][-1]
    assert res.truncated.all()


def test_walls_hold_the_walkers(flow):
    w = SDEWorld(flow, SDEParams(noise_D=5.0, t_max=20.0), num_walkers=500, seed=3)
    w.reset()
    traj = run(w, 200, direction=(0.0, 1.0, 0.0))
    assert np.all(flow.sdf_at(traj.reshape(-1, 3)) < 0)


def test_free_diffusion_and_drift():
    """<|x - x0 - (u + U p) t|^2> = 3 D t in open fluid: eq. sde:rl's sqrt(D) xi, D per axis and time."""
    u, U, D, t = np.array([0.3, 0.0, -0.1]), 0.2, 0.05, 10.0
    box = open_box(u)
    n = 4000
    w = SDEWorld(box, SDEParams(swim_speed=U, noise_D=D, target_radius=0.0, t_max=1e3), num_walkers=n, seed=11)
    x0 = w.reset(np.broadcast_to(box.inlet, (n, 3)))
    for _ in range(int(round(t / 0.1))):
        res = w.step(np.tile([0.0, 1.0, 0.0], (n, 1)))
    disp = minimum_image(res.position - x0, box.grid.lengths, box.grid.periodic)  # well under a period
    drift = (u + U * np.array([0.0, 1.0, 0.0])) * t
    np.testing.assert_allclose(disp.mean(axis=0), drift, atol=4 * np.sqrt(D * t / n))
    msd = np.mean(np.sum((disp - drift) ** 2, axis=1))
    assert msd == pytest.approx(3 * D * t, rel=0.06)


def test_state_round_trip_resumes_bit_for_bit(flow):
    prm = SDEParams(noise_D=0.4)
    w = SDEWorld(flow, prm, num_walkers=4, seed=9)
    w.reset()
    run(w, 10)
    saved = w.state()
    after = run(w, 10)
    other = SDEWorld(flow, prm, num_walkers=4, seed=123)
    other.load_state(saved)
    np.testing.assert_array_equal(run(other, 10), after)
    # New ids mean new noise.
    w.load_state(saved)
    w.reseed(np.arange(4) + 100)
    assert not np.array_equal(run(w, 10), after)


def test_set_noise_gives_walkers_their_own_noise_level(flow):
    """Walker 0 set to D = 0 follows the noiseless trajectory, walker 1 keeps the world's D and its own noise."""
    noisy = SDEWorld(flow, SDEParams(noise_D=0.4), num_walkers=2, seed=5)
    noisy.reset()
    reference = run(noisy, 20)
    quiet = SDEWorld(flow, SDEParams(noise_D=0.0), num_walkers=2, seed=5)
    quiet.reset()
    still = run(quiet, 20)
    mixed = SDEWorld(flow, SDEParams(noise_D=0.4), num_walkers=2, seed=5)
    mixed.set_noise(np.array([0.0, 0.4]))
    mixed.reset()
    traj = run(mixed, 20)
    np.testing.assert_array_equal(traj[:, 0], still[:, 0])
    np.testing.assert_array_equal(traj[:, 1], reference[:, 1])
    assert not np.array_equal(still[:, 0], reference[:, 0])
    np.testing.assert_array_equal(mixed.state()["noise_amp"], np.float32([0.0, np.sqrt(0.4 * 0.1 / 10)]))
    with pytest.raises(ConfigError, match="noise_D"):
        mixed.set_noise(-1.0)


def test_bad_input_is_named(flow):
    w = SDEWorld(flow, num_walkers=2)
    with pytest.raises(ConfigError, match="x0"):
        w.reset(np.zeros((2, 3)))
    w.reset()
    with pytest.raises(ConfigError, match="direction"):
        w.step(np.array([[np.nan, 0, 0], [1, 0, 0]]))
    with pytest.raises(ConfigError, match="num_walkers"):
        SDEWorld(flow, num_walkers=0)
    with pytest.raises(ConfigError, match="target_radius"):
        SDEParams(target_radius=-1.0)
