"""The simulator node's configuration (``SimConfig``: its ROS parameters, flags and params-file keys) and its
assembly into a loop."""

from __future__ import annotations

from dataclasses import dataclass

from abf_ros.acceptance import RunClock
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.params import Param, params_of, setting, setting_of
from abf_ros.sde_params import SDEParams
from abf_ros.units import D_SIM, UnitSystem, read_calibration, sde_from_calibration
from sim_node.loop import LoopCheckpoint, SimLoop
from sim_node.worlds.dpd.config import DPDWorldConfig
from sim_node.worlds.stepout import DEFAULT_STEP_OUT_FREQUENCY_HZ, StepOutModel, swim_speed

SIM_NODE = "sim_node"
"""The node's ROS name (params files address it)."""


@dataclass(frozen=True)
class SimConfig:
    """What ``abf-sim`` runs: the loop's settings, the SDE model's (``sde.*``; dt, target_radius and t_max hold in
    either world) and the DPD world's (``dpd.*``)."""

    world: str = setting("sde", "Which world to simulate: the reduced-order SDE or the fine-grained DPD",
                         choices=("sde", "dpd"))
    geometry: str = setting("retina", "Capillary world: a name (retina, retina-small, toy-bifurcation) or a .npz "
                            "file")
    seed: int = setting(0, "Random seed; episode e uses walker id e, so runs are reproducible", "", (0, 2**31 - 1))
    episodes: int = setting(1, "Number of episodes to run before stopping", "", (1, 1_000_000))
    start: str = setting("inlet", "Where episodes start: the network inlet, or positions sampled as in the paper's "
                         "supplementary", choices=("inlet", "sampled"))
    step_out_frequency: float = setting(DEFAULT_STEP_OUT_FREQUENCY_HZ, "Step-out frequency of the ABF at 3 mT: "
                                        "above it the swimmer slips and slows (sde.swim_speed holds at the "
                                        "paper's 1 kHz, 3 mT)", "Hz", (1.0, 1e7))
    checkpoint: str = setting("", "File the run is saved to every checkpoint_every control steps and resumed from "
                              "when it exists, for runs longer than one sitting (DPD world); empty: none")
    checkpoint_every: int = setting(1, "Control steps between checkpoints (one more when the run ends)", "",
                                    (1, 1_000_000))
    mode: str = setting("lockstep", "lockstep: advance only once the answer to the latest pose arrived "
                        "(deterministic); free: advance on a wall-clock timer at real_time_factor, hardware-like",
                        choices=("lockstep", "free"))
    real_time_factor: float = setting(1.0, "free mode only: simulated seconds per wall-clock second", "",
                                      (1e-6, 1e6))
    answer_timeout: float = setting(10.0, "lockstep only: wall-clock seconds to wait for a command before "
                                    "aborting", "s", (0.01, 3600.0))
    clock_origin: int = setting_of(RunClock, "clock_origin")
    min_subscribers: int = setting(1, "Start only once this many subscribers listen to the pose (policy, "
                                   "recorder)", "", (0, 100))
    calibration: str = setting("", "A DPD calibration record (bench/dpd_validation.py calibrate's JSON): the SDE "
                               "world swims at its U and noise (sde.swim_speed = U / U_in, sde.noise_D = 6 D; "
                               "abf_ros.units.sde_from_calibration), over sde.*; empty: sde.* as given")
    sde: SDEParams = SDEParams(noise_D=D_SIM)
    """The reduced-order model, at the blood noise level D_sim (training uses the paper's 0.1)."""
    dpd: DPDWorldConfig = DPDWorldConfig()
    """The DPD world (``world: dpd`` only)."""


SIM_PARAMS: tuple[Param, ...] = params_of(SimConfig)


def build_loop(config: SimConfig, flow: CapillaryFlow | None = None, units: UnitSystem | None = None) -> SimLoop:
    """The loop and its world from a ``SimConfig`` (``abf_ros.params.build`` of the node's values)."""
    units = units or UnitSystem()
    if flow is None:
        from abf_ros.geometry.catalog import get_world  # builds and caches the network's flow on first use

        flow = get_world(config.geometry)
    params = config.sde
    if config.calibration:
        params = sde_from_calibration(*read_calibration(config.calibration)[:2], params, units)
    if config.world == "dpd":
        from sim_node.worlds.dpd_loop import make_loop_world  # heavy; only when asked for

        world = make_loop_world(flow, config.dpd, params.target_radius, config.seed, units)
    else:
        from sim_node.worlds.sde_loop import SDELoopWorld

        model = StepOutModel(swim_speed=params.swim_speed, step_out_frequency_hz=config.step_out_frequency)
        world = SDELoopWorld(flow, params, seed=config.seed, units=units,
                             speed_model=lambda command: swim_speed(command, model))
    starts = None
    if config.start == "sampled":
        from sim_node.worlds.starts import StartSampler

        sampler = StartSampler(flow, params, seed=config.seed)
        starts = list(sampler.sample(config.episodes))
    checkpoint = LoopCheckpoint(config.checkpoint, config.checkpoint_every) if config.checkpoint else None
    return SimLoop(world=world, flow=flow, dt=params.dt, t_max=params.t_max, target_radius=params.target_radius,
                   episodes=config.episodes, units=units, starts=starts, checkpoint=checkpoint,
                   clock_origin_ns=config.clock_origin * 1_000_000_000)
