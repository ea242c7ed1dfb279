"""The trainer end to end on a tiny world: it learns, it resumes bit for bit, and it ships a loadable policy."""

import numpy as np
import pytest
import torch

from abf_app.evaluation import run_episodes as evaluate_episodes
from abf_app.train import Trainer, build_parser, config_from_args, evaluate, main, ship_policy
from abf_ros.errors import ConfigError
from abf_ros.geometry.grid import Grid
from abf_ros.geometry.world import CapillaryFlow
from policy_node.policies import load_policy as load_any_policy
from policy_node.rl.config import VRacerConfig
from policy_node.rl.policy import SHIPPED_DIR, load_policy, read_policy_file, save_policy
from policy_node.rl.vracer import CONTINUES, TERMINAL, TRUNCATED
from sim_node.worlds.starts import StartConfig


def straight_tube() -> CapillaryFlow:
    """A closed tube along x without flow: the best policy swims straight from the inlet to the target."""
    grid = Grid((41, 11, 11), 1.0)
    x = grid.points()
    radial = np.hypot(x[..., 1] - 5.0, x[..., 2] - 5.0) - 4.0
    sdf = np.maximum(radial, np.maximum(1.0 - x[..., 0], x[..., 0] - 39.0))
    return CapillaryFlow(grid=grid, sdf=sdf, velocity=np.zeros((*grid.shape, 3)), inlet=np.array([5.0, 5.0, 5.0]),
                         target=np.array([25.0, 5.0, 5.0]), meta={"name": "test-tube"})


def tiny_config(**overrides) -> VRacerConfig:
    base = dict(world="test-tube", swim_speed=1.0, noise_D=0.01, dt=0.5, substeps=2, target_radius=2.0, t_max=40.0,
                num_walkers=16, replay_size=2048, batch_size=64, learning_rate=1e-3, updates_per_experience=0.5,
                retrace_interval=32, total_experiences=4096, eval_interval=0, eval_walkers=16,
                checkpoint_interval=10**6, log_interval=1024, initial_sigma=0.3)
    base.update(overrides)
    return VRacerConfig(**base)


def deterministic_return(trainer: Trainer) -> dict:
    net = trainer.agent.net

    def act(x):
        with torch.no_grad():
            return net(torch.as_tensor(x, dtype=torch.float32))[1].numpy()

    return evaluate(act, trainer.flow, trainer.params, 32, seed=7)


def test_training_improves_the_return_on_a_straight_tube(tmp_path):
    trainer = Trainer(tiny_config(total_experiences=12_000, learning_rate=3e-3), tmp_path, flow=straight_tube())
    before = deterministic_return(trainer)
    summary = trainer.run(progress=False)
    after = deterministic_return(trainer)
    # 20 units at speed 1: the best return is about -C*18 + 18 = 0, a policy that does not swim gets -40.
    assert after["return"] > before["return"] + 10.0, (before, after)
    assert after["success_rate"] >= 0.9, after
    assert summary["global_step"] >= 12_000
    assert (tmp_path / "training.png").is_file() and (tmp_path / "final.pt").is_file()
    shipped = ship_policy(tmp_path, tmp_path / "data")
    assert shipped.name == "test-tube-vracer.pt"
    assert (tmp_path / "data" / "test-tube-vracer.json").is_file()
    assert load_policy(shipped, trainer.flow)(trainer.flow.inlet[None]).shape == (1, 3)


@pytest.mark.parametrize(("time_limit", "stored"), [("bootstrap", TRUNCATED), ("terminal", TERMINAL)])
def test_time_limit_decides_whether_an_episode_cut_at_t_max_is_bootstrapped(tmp_path, time_limit, stored):
    # No swimming, no flow: nobody reaches the target, every episode is cut at T_max = 10 steps.
    trainer = Trainer(tiny_config(swim_speed=0.0, t_max=5.0, time_limit=time_limit), tmp_path, flow=straight_tube())
    for _ in range(10):
        trainer.step(learn=False)
    ending = trainer.agent.memory.ending[:10]
    assert (ending[:9] == CONTINUES).all() and (ending[9] == stored).all()
    with pytest.raises(ConfigError, match="time_limit"):
        tiny_config(time_limit="never")


def test_inlet_probability_decides_where_training_episodes_start(tmp_path):
    """In the tube the seeds sit at the target, 20 units downstream: all-inlet starts stay within the sampler's
    2 sigma of the inlet, all-seed starts centre on the target."""
    def starts(p):
        trainer = Trainer(tiny_config(inlet_probability=p), tmp_path / str(p), flow=straight_tube())
        return trainer.starts.sample(400)

    inlet, target = straight_tube().inlet, straight_tube().target
    all_inlet, all_seeds = starts(1.0), starts(0.0)
    reach = StartConfig().max_sigmas * StartConfig().sigma  # the sampler's largest offset from a start's mean
    assert np.all(np.linalg.norm(all_inlet - inlet, axis=1) <= reach + 1e-9)
    assert np.mean(np.linalg.norm(all_seeds - target, axis=1)) < np.mean(np.linalg.norm(all_seeds - inlet, axis=1))
    with pytest.raises(ConfigError, match="inlet_probability"):
        tiny_config(inlet_probability=1.5)


def test_quiet_probability_runs_that_share_of_training_episodes_without_noise(tmp_path):
    """Each episode draws its D: 0 with quiet_probability, else noise_D; evaluations then also try D = 0."""
    def amplitudes(p, walkers=400):
        trainer = Trainer(tiny_config(quiet_probability=p, num_walkers=walkers, eval_interval=512), tmp_path / str(p),
                          flow=straight_tube())
        return trainer, trainer.world.state()["noise_amp"]

    _, loud = amplitudes(0.0)
    assert np.all(loud > 0)
    trainer, mixed = amplitudes(0.3)
    assert set(np.unique(mixed)) == {0.0, loud[0]}
    assert np.mean(mixed == 0) == pytest.approx(0.3, abs=0.07)
    for _ in range(2):
        trainer.step(learn=False)
    assert trainer.evaluate()["quiet_success_rate"] in (0.0, 1.0)
    with pytest.raises(ConfigError, match="quiet_probability"):
        tiny_config(quiet_probability=-0.1)


def test_imitate_clones_a_controllers_directions_before_v_racer_starts(tmp_path):
    """In the tube the greedy controller swims along +x; the random network does not until it has cloned it."""
    trainer = Trainer(tiny_config(imitate="greedy", imitation_updates=300), tmp_path, flow=straight_tube())
    x = trainer.flow.inlet[None] + np.array([[0.0, 0.0, 0.0], [8.0, 1.0, 0.0], [14.0, -1.0, 1.0]])

    def along_x():
        with torch.no_grad():
            mu = trainer.agent.net(torch.as_tensor(x, dtype=torch.float32))[1].numpy()
        return mu[:, 0] / np.linalg.norm(mu, axis=1)

    assert along_x().min() < 0.9
    assert trainer.imitate() > 0.95
    assert along_x().min() > 0.95
    with pytest.raises(ConfigError, match="imitate"):
        tiny_config(imitate="oracle")


def test_the_cloned_max_success_network_arrives_without_noise():
    """Issue 24: the V-RACER policy, trained at 20 D_sim alone, presses into a wall at D = 0 and stays there; the
    success-optimal controller cloned into the same network arrives."""
    from abf_ros.geometry.catalog import get_world
    from abf_ros.sde_params import SDEParams
    from sim_node.worlds.sde import SDEWorld

    flow = get_world("retina")
    world = SDEWorld(flow, SDEParams(noise_D=0.0, dt=1.0, substeps=100), num_walkers=1)
    clone = load_any_policy(str(SHIPPED_DIR / "retina-max-success-net.pt"), flow)
    assert evaluate_episodes(world, clone).reached.all()
    config = VRacerConfig.from_dict(read_policy_file(SHIPPED_DIR / "retina-max-success-net.pt")["config"])
    assert config.imitate == "max-success" and config.quiet_probability > 0
    assert (SHIPPED_DIR.parents[1] / config.init_policy).resolve() == SHIPPED_DIR / "retina-vracer.pt"


def test_resume_continues_exactly_as_an_uninterrupted_run(tmp_path):
    flow = straight_tube()
    whole = Trainer(tiny_config(total_experiences=2048), tmp_path / "whole", flow=flow)
    whole.run(progress=False)

    first = Trainer(tiny_config(total_experiences=1024), tmp_path / "split", flow=flow)
    first.run(progress=False)
    second = Trainer(tiny_config(total_experiences=2048), tmp_path / "split", flow=flow)
    second.resume()
    second.run(progress=False)

    for (k, a), (_, b) in zip(whole.agent.net.state_dict().items(), second.agent.net.state_dict().items(),
                              strict=True):
        assert torch.equal(a, b), k
    assert whole.agent.beta == second.agent.beta
    np.testing.assert_array_equal(whole.x, second.x)
    with pytest.raises(ValueError, match="resume"):
        Trainer(tiny_config(total_experiences=2048, seed=1), tmp_path / "split", flow=flow).resume()


def test_policy_file_is_small_and_loads_through_the_policy_registry(tmp_path):
    flow = straight_tube()
    trainer = Trainer(tiny_config(), tmp_path, flow=flow)
    path = save_policy(tmp_path / "p.pt", trainer.agent.net, trainer.config, flow, {"eval": {"success_rate": 1.0}})
    assert path.stat().st_size < 100_000
    policy = load_any_policy(str(path), flow)
    x = np.array([[5.0, 5.0, 5.0], [20.0, 6.0, 4.0]])
    with torch.no_grad():
        v, mu, _ = trainer.agent.net(torch.as_tensor(x, dtype=torch.float32))
    np.testing.assert_allclose(policy(x), mu.numpy(), rtol=1e-6)
    np.testing.assert_allclose(policy.value(x), v.numpy() * trainer.config.reward_scale, rtol=1e-6)
    assert policy.metrics["eval"]["success_rate"] == 1.0 and policy.name == "p"
    other = CapillaryFlow(grid=flow.grid, sdf=flow.sdf, velocity=flow.velocity, inlet=flow.inlet,
                          target=flow.target, meta={"name": "another-network"})
    with pytest.raises(ValueError, match="another-network"):
        load_policy(path, other)
    assert load_policy(path, other, check_world=False)(x).shape == (2, 3)
    moved = CapillaryFlow(grid=flow.grid, sdf=flow.sdf, velocity=flow.velocity, inlet=flow.inlet,
                          target=flow.target + [2.0, 0.0, 0.0], meta=flow.meta)
    with pytest.raises(ValueError, match="content hash"):
        load_policy(path, moved)
    # The same network solved on another CPU differs in the last bits: still the same world. A wider tube is not.
    rebuilt = CapillaryFlow(grid=flow.grid, sdf=flow.sdf * (1.0 + 1e-7), velocity=flow.velocity, inlet=flow.inlet,
                            target=flow.target, meta=flow.meta)
    assert load_policy(path, rebuilt)(x).shape == (2, 3)
    wider = CapillaryFlow(grid=flow.grid, sdf=flow.sdf - 0.5, velocity=flow.velocity, inlet=flow.inlet,
                          target=flow.target, meta=flow.meta)
    with pytest.raises(ValueError, match="content hash"):
        load_policy(path, wider)


def test_init_policy_starts_a_run_from_a_policy_files_weights_and_refuses_another_network(tmp_path):
    flow = straight_tube()
    trained = Trainer(tiny_config(total_experiences=6000, learning_rate=3e-3), tmp_path / "a", flow=flow)
    trained.run(progress=False)
    file = tmp_path / "a" / "final.pt"
    fresh = Trainer(tiny_config(seed=5), tmp_path / "fresh", flow=flow)
    tuned = Trainer(tiny_config(seed=5, init_policy=str(file), gamma=0.9), tmp_path / "b", flow=flow)
    x = torch.as_tensor(np.array([[5.0, 5.0, 5.0], [20.0, 6.0, 4.0]]), dtype=torch.float32)
    with torch.no_grad():
        mu_file, mu_tuned, mu_fresh = (t.agent.net(x)[1] for t in (trained, tuned, fresh))
    torch.testing.assert_close(mu_tuned, mu_file)
    assert not torch.allclose(mu_fresh, mu_file)
    # The flat parameter vector the update works on is the loaded one, not a stale copy of the random start.
    tuned.run(progress=False)
    assert deterministic_return(tuned)["success_rate"] >= 0.9
    with pytest.raises(ConfigError, match=r"init_policy.*hidden \(file \(64, 64\), run \(16,\)\)"):
        Trainer(tiny_config(init_policy=str(file), hidden=(16,)), tmp_path / "c", flow=flow)
    moved = CapillaryFlow(grid=flow.grid, sdf=flow.sdf, velocity=flow.velocity, inlet=flow.inlet,
                          target=flow.target + [4.0, 0.0, 0.0], meta=flow.meta)
    with pytest.raises(ConfigError, match="content hash"):
        Trainer(tiny_config(init_policy=str(file)), tmp_path / "d", flow=moved)
    with pytest.raises(ConfigError, match="init_policy.*missing.pt.*existing learned-policy file"):
        Trainer(tiny_config(init_policy=str(tmp_path / "missing.pt")), tmp_path / "e", flow=flow)


def test_every_hyper_parameter_has_a_command_line_flag_with_help():
    parser = build_parser()
    text = parser.format_help()
    assert "--c-max" in text and "ReF-ER cut-off" in text and "--updates-per-experience" in text
    args = parser.parse_args(["--hidden", "32", "32", "--c-max", "2"])
    assert args.hidden == [32, 32] and args.c_max == 2.0


def test_config_file_sets_hyper_parameters_and_command_line_flags_override_it(tmp_path, capsys):
    sidecar = tmp_path / "retina-vracer.json"
    sidecar.write_text('{"policy": "retina-vracer.pt", "config": {"gamma": 0.99, "dt": 1.0, "hidden": [32, 32], '
                       '"seed": 5}}')
    _, config = config_from_args(["--config", str(sidecar), "--seed", "7", "--substeps", "100"])
    assert (config.gamma, config.dt, config.hidden, config.seed, config.substeps) == (0.99, 1.0, (32, 32), 7, 100)
    assert config.batch_size == VRacerConfig().batch_size  # neither file nor flag: the paper's default
    (tmp_path / "bad.json").write_text('{"gamma": 0.99, "gamm": 1.0}')
    with pytest.raises(ConfigError, match="gamm"):
        config_from_args(["--config", str(tmp_path / "bad.json")])
    (tmp_path / "broken.json").write_text('{"gamma": ')
    with pytest.raises(ConfigError, match="broken.json"):
        config_from_args(["--config", str(tmp_path / "broken.json")])
    with pytest.raises(ConfigError, match="missing.json"):
        config_from_args(["--config", str(tmp_path / "missing.json")])
    assert main(["--config", str(tmp_path / "missing.json")]) == 2  # said on stderr, no traceback
    assert main(["--gamma", "2"]) == 2
    assert "gamma=2.0" in capsys.readouterr().err


def test_vracer_name_loads_the_policy_shipped_for_the_world(toy_world):
    policy = load_any_policy("vracer", toy_world)
    assert policy.name == "vracer" and policy(toy_world.inlet[None]).shape == (1, 3)
    with pytest.raises(ValueError, match="abf-train --geometry test-tube"):
        load_any_policy("vracer", straight_tube())


@pytest.mark.parametrize("stem", ["retina-vracer", "retina-vracer-stage1", "retina-max-success-net"])
def test_shipped_retina_policy_carries_the_recipe_that_reproduces_it(stem):
    d = read_policy_file(SHIPPED_DIR / f"{stem}.pt")
    assert d["world"]["name"] == "retina" and len(d["world"]["fingerprint"]) == 17
    _, config = config_from_args(["--config", str(SHIPPED_DIR / f"{stem}.json")])
    assert config == VRacerConfig.from_dict(d["config"]) and config.gamma < 1.0


def test_the_shipped_second_stage_starts_from_the_shipped_first():
    stage2 = VRacerConfig.from_dict(read_policy_file(SHIPPED_DIR / "retina-vracer.pt")["config"])
    stage1 = read_policy_file(SHIPPED_DIR / "retina-vracer-stage1.pt")
    # Paths in a config are relative to the repository root, where the README's commands run.
    assert (SHIPPED_DIR.parents[1] / stage2.init_policy).resolve() == (SHIPPED_DIR / "retina-vracer-stage1.pt")
    assert VRacerConfig.from_dict(stage1["config"]).init_policy == ""
    assert stage2.gamma > VRacerConfig.from_dict(stage1["config"]).gamma
