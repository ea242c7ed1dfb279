"""The simulator node's parameters (one table for ROS parameters and the command line) and its assembly."""

from __future__ import annotations

from abf_ros.geometry.world import CapillaryFlow
from abf_ros.params import Param
from abf_ros.units import D_SIM, UnitSystem
from sim_node.loop import LoopCheckpoint, SimLoop
from sim_node.worlds.sde import SDEParams
from sim_node.worlds.stepout import DEFAULT_STEP_OUT_FREQUENCY_HZ, StepOutModel, swim_speed

_SDE = SDEParams()

SIM_NODE = "sim_node"
"""The node's ROS name (params files address it)."""

SIM_PARAMS: tuple[Param, ...] = (
    Param("world", "sde", "Which world to simulate: the reduced-order SDE or the fine-grained DPD", None,
          ("sde", "dpd")),
    Param("geometry", "retina", "Capillary world: a name (retina, retina-small, toy-bifurcation) or a .npz file"),
    Param("seed", 0, "Random seed; episode e uses walker id e, so runs are reproducible", (0, 2**31 - 1)),
    Param("episodes", 1, "Number of episodes to run before stopping", (1, 1_000_000)),
    Param("start", "inlet", "Where episodes start: the network inlet, or positions sampled as in the paper's "
          "supplementary", None, ("inlet", "sampled")),
    Param("swim_speed", _SDE.swim_speed, "U, swimming speed at the operating field, in units of the mean inlet "
          "velocity", (0.0, 100.0)),
    Param("noise_D", D_SIM, "D of eq. sde:rl, noise variance per axis and time unit, simulation units (paper: D_sim = "
          "0.0123 in blood, 0.1 for training)", (0.0, 1000.0)),
    Param("step_out_frequency", DEFAULT_STEP_OUT_FREQUENCY_HZ, "Step-out frequency of the ABF at 3 mT, Hz: above "
          "it the swimmer slips and slows (swim_speed holds at the paper's 1 kHz, 3 mT)", (1.0, 1e7)),
    Param("dt", _SDE.dt, "Control step, simulation time units (1 unit = 1 ms by default)", (1e-6, 1000.0)),
    Param("substeps", _SDE.substeps, "Euler-Maruyama substeps per control step", (1, 10_000)),
    Param("target_radius", _SDE.target_radius, "delta: success distance to the target, simulation length units "
          "(1 unit = 1 um)", (1e-6, 1e6)),
    Param("t_max", _SDE.t_max, "T_max: episode time limit, simulation time units", (1e-6, 1e9)),
    Param("dpd_device", "cpu", "DPD world only: Warp device, cpu or cuda:0", None, ("cpu", "cuda:0")),
    Param("dpd_box", "24,16,16", "DPD world only: a periodic plasma box 'Lx,Ly,Lz' in um (CPU-sized), or empty for "
          "the capillary network itself with walls and flow (GPU-sized)"),
    Param("dpd_density", 10.0, "DPD world only: number density of DPD particles per um^3 (paper: 10)", (1.0, 30.0)),
    Param("dpd_reynolds", 0.0, "DPD world only: inlet Reynolds number rho U_in D_in / eta of the DPD flow, which sets "
          "the DPD time scale in both set-ups (0: the real plasma flow's, about 0.016 on the retina; larger runs "
          "proportionally fewer DPD steps per control step but is less Stokes-like)", (0.0, 100.0)),
    Param("checkpoint", "", "File the run is saved to every checkpoint_every control steps and resumed from when "
          "it exists, for runs longer than one sitting (DPD world); empty: none"),
    Param("checkpoint_every", 1, "Control steps between checkpoints (one more when the run ends)", (1, 1_000_000)),
    Param("mode", "lockstep", "lockstep: advance only once the answer to the latest pose arrived "
          "(deterministic); free: advance on a wall-clock timer at real_time_factor, hardware-like", None,
          ("lockstep", "free")),
    Param("real_time_factor", 1.0, "free mode only: simulated seconds per wall-clock second", (1e-6, 1e6)),
    Param("answer_timeout", 10.0, "lockstep only: wall-clock seconds to wait for a command before aborting",
          (0.01, 3600.0)),
    Param("min_subscribers", 1, "Start only once this many subscribers listen to the pose (policy, recorder)",
          (0, 100)),
)


def build_loop(values: dict, flow: CapillaryFlow | None = None, units: UnitSystem | None = None) -> SimLoop:
    """The loop and its world from validated parameter values (``abf_ros.params.resolve`` or the node)."""
    units = units or UnitSystem()
    if flow is None:
        from abf_ros.geometry.catalog import get_world  # builds and caches the network's flow on first use

        flow = get_world(str(values["geometry"]))
    params = SDEParams(swim_speed=values["swim_speed"], noise_D=values["noise_D"], dt=values["dt"],
                       substeps=int(values["substeps"]), target_radius=values["target_radius"],
                       t_max=values["t_max"])
    if values["world"] == "dpd":
        from sim_node.worlds.dpd.config import DPDWorldConfig
        from sim_node.worlds.dpd_loop import make_loop_world  # heavy; only when asked for

        config = DPDWorldConfig(device=values["dpd_device"], box=values["dpd_box"], density=values["dpd_density"],
                                reynolds=values["dpd_reynolds"])
        world = make_loop_world(flow, config, params.target_radius, int(values["seed"]), units)
    else:
        from sim_node.worlds.sde_loop import SDELoopWorld

        model = StepOutModel(swim_speed=params.swim_speed, step_out_frequency_hz=values["step_out_frequency"])
        world = SDELoopWorld(flow, params, seed=int(values["seed"]), units=units,
                             speed_model=lambda command: swim_speed(command, model))
    starts = None
    if values["start"] == "sampled":
        from sim_node.worlds.starts import StartSampler

        sampler = StartSampler(flow, params, seed=int(values["seed"]))
        starts = list(sampler.sample(int(values["episodes"])))
    checkpoint = LoopCheckpoint(str(values["checkpoint"]), int(values["checkpoint_every"])) if values[
        "checkpoint"] else None
    return SimLoop(world=world, flow=flow, dt=params.dt, t_max=params.t_max, target_radius=params.target_radius,
                   episodes=int(values["episodes"]), units=units, starts=starts, checkpoint=checkpoint)
