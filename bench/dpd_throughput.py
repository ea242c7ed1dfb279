"""DPD engine throughput, particle-steps per second: solvent at number density 10, with walls, with an ABF, and
the whole network world as ``abf-sim --world dpd`` builds it (--network).

    python bench/dpd_throughput.py --device cuda:0 --network retina --out bench/results/dpd_throughput.json
    python bench/dpd_throughput.py --device cpu --small

Results for each device are merged into the JSON file (one entry per device name), with the machine's
description, and an estimate of the GPU-hours the paper's full-network blood run would take at the measured
solvent rate (assumptions listed in the output) against the paper's 64 P100 GPUs x 24 h.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import warp as wp  # noqa: E402

from abf_ros.benchmarking import describe_machine  # noqa: E402
from sim_node.worlds.dpd.abf import FIG2_ABF, HelixShape  # noqa: E402
from sim_node.worlds.dpd.experiments import build_abf_simulation, tube_grid  # noqa: E402
from sim_node.worlds.dpd.simulation import (  # noqa: E402
    DPD,
    ConstantForce,
    Domain,
    SDFWall,
    Simulation,
    Solvent,
    VelocityVerlet,
    uniform_positions,
)
from sim_node.worlds.dpd.units import PLASMA_VISCOSITY_PA_S, DPDParams, DPDUnitSystem, plasma_reynolds  # noqa: E402


def timed(sim: Simulation, steps: int, warm: int) -> float:
    """Particle-steps per second over ``steps`` after ``warm`` steps (graph capture, compilation)."""
    sim.run(warm)
    wp.synchronize_device(sim.device)
    t = time.perf_counter()
    sim.run(steps)
    wp.synchronize_device(sim.device)
    return sim.n * steps / (time.perf_counter() - t)


def solvent(params: DPDParams, box, device) -> Simulation:
    rng = np.random.default_rng(0)
    sim = Simulation(Domain(box), dt=params.dt, device=device, seed=1)
    s = sim.register(Solvent("solvent", uniform_positions(sim.domain, params.number_density, rng)))
    sim.set_interaction(DPD("dpd", params), s, s)
    sim.set_integrator(VelocityVerlet("vv"), s)
    return sim


def tube(params: DPDParams, radius: float, length: float, device) -> Simulation:
    rng = np.random.default_rng(0)
    grid, sdf = tube_grid(radius, length, 1.5)
    dom = Domain.of_grid(grid)
    wall = SDFWall("tube", grid, sdf)
    sim = Simulation(dom, dt=params.dt, device=device, seed=1)
    pts, frozen = wall.fill(params.number_density, 1.5, rng, dom)
    s = sim.register(Solvent("solvent", pts))
    frozen = sim.register(frozen)
    dpd = DPD("dpd", params)
    sim.set_interaction(dpd, s, s)
    sim.set_interaction(dpd, s, frozen)
    sim.register_wall(wall, bounce=[s])
    sim.set_integrator(VelocityVerlet("vv", ConstantForce((0.05, 0.0, 0.0))), s)
    return sim


def blood_run_estimate(rate: float, params: DPDParams) -> dict:
    """GPU-hours for the paper's network run at ``rate`` particle-steps/s, under stated assumptions, for the
    inlet Reynolds number of the real flow (plasma, 1 mm/s, 20 um) and for a 6x larger one (faster DPD time)."""
    domain_um = (576.0, 528.0, 24.0)  # the paper's network domain, 1 unit = 1 um (abf_ros.units)
    vessel_fraction = 0.3  # share of the box inside vessels plus wall layers (assumed)
    particles = params.number_density * float(np.prod(domain_um)) * vessel_fraction
    t_phys = 0.5  # s: T_max = 500 time units of 1 ms
    physical_re = plasma_reynolds(20e-6, 1e-3)
    out = {"assumptions": {"domain_um": domain_um, "r_c_um": 1.0, "vessel_and_wall_fraction": vessel_fraction,
                           "number_density": params.number_density, "inlet_velocity_m_s": 1e-3,
                           "inlet_diameter_um": 20.0, "physical_time_s": t_phys, "dt": params.dt,
                           "rbc_cost": "not included (membranes add bonded forces; Ht 25% adds no particles)"},
           "particles": particles, "paper_gpu_hours": 64 * 24, "by_reynolds": []}
    for re in (physical_re, 0.1):
        units = DPDUnitSystem.for_reynolds(params, reynolds=re, diameter_m=20e-6, velocity_m_s=1e-3,
                                           viscosity_pa_s=PLASMA_VISCOSITY_PA_S)
        steps = t_phys / (units.time_s * params.dt)
        hours = particles * steps / rate / 3600.0
        out["by_reynolds"].append({"inlet_reynolds": re, "steps": steps, "gpu_hours": hours,
                                   "ratio_to_paper": hours / (64 * 24)})
    return out


def network_loop(name: str, device, steps: int, warm: int, checkpoint_dir: str) -> dict:
    """The network world of ``abf-sim --world dpd`` (walls, Stokes body force, the navigating ABF at the inlet,
    the default inlet Reynolds number): build time, particle-steps/s under a rotating field, what one control
    step and one episode cost, and a checkpoint's size and save/load times."""
    from abf_ros.geometry.catalog import get_world
    from abf_ros.units import UnitSystem
    from field_node.field import RotatingField
    from sim_node.worlds.dpd_loop import DPDLoopAdapter

    flow, units = get_world(name), UnitSystem()
    t = time.perf_counter()
    world = DPDLoopAdapter(flow, 5.0, 0, str(device), "", DPDParams().number_density, units)
    world.reset(0, flow.inlet)
    wp.synchronize_device(device)
    build_s = time.perf_counter() - t
    sim = world.world.sim
    command = RotatingField(axis=(1.0, 0.0, 0.0), frequency_hz=1000.0)
    step_s = world.dpd_units.to_si_time(world.dpd_units.params.dt)
    world.advance(command, 0.0, warm * step_s)
    wp.synchronize_device(device)
    t = time.perf_counter()
    world.advance(command, warm * step_s, steps * step_s)
    wp.synchronize_device(device)
    seconds = (time.perf_counter() - t) / steps
    control_s = units.time_s * 0.1  # the paper's control step, dt = 0.1 time units
    per_control = world.world.steps_for(control_s) * seconds
    episode_steps = 3370  # the shipped policy's mean episode at D_sim: 337 time units (README main job)
    t = time.perf_counter()
    path = world.world.save(Path(checkpoint_dir, "network.ckpt.npz"))
    save_s = time.perf_counter() - t
    t = time.perf_counter()
    world.world.load(path)
    load_s = time.perf_counter() - t
    return {"network": name, "description": world.describe(control_s), "particles": sim.n,
            "particles_by_set": {p.name: p.count for p in sim.sets}, "build_s": build_s, "timed_steps": steps,
            "particle_steps_per_s": sim.n / seconds, "s_per_dpd_step": seconds,
            "dpd_steps_per_control_step": world.world.steps_for(control_s), "s_per_control_step": per_control,
            "hours_per_episode": episode_steps * per_control / 3600.0, "episode_control_steps": episode_steps,
            "checkpoint_mb": path.stat().st_size / 1e6, "checkpoint_save_s": save_s, "checkpoint_load_s": load_s}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--out", default="bench/results/dpd_throughput.json", help="JSON file to merge results into")
    ap.add_argument("--small", action="store_true", help="small boxes and few steps (CPU)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per case")
    ap.add_argument("--boxes", type=int, nargs="*", default=[32, 64, 96], help="edges of the cubic solvent boxes")
    ap.add_argument("--network", default=None, help="also time the whole network world of abf-sim --world dpd "
                    "on this geometry (retina: about 2e7 particles, GPU only)")
    args = ap.parse_args(argv)
    wp.init()
    dev = wp.get_device(args.device)
    params = DPDParams()
    steps = args.steps or (20 if args.small else 500)
    warm = 5 if args.small else 100
    cases = {}
    boxes = [(8, 8, 8)] if args.small else [tuple([b] * 3) for b in args.boxes]
    for box in boxes:
        sim = solvent(params, box, dev)
        rate = timed(sim, steps, warm)
        cases[f"solvent_rho10_{box[0]}x{box[1]}x{box[2]}"] = {"particles": sim.n, "particle_steps_per_s": rate}
        print(f"solvent {box}: {sim.n} particles, {rate:.3e} particle-steps/s", flush=True)
    r, length = (3.0, 8.0) if args.small else (12.0, 64.0)
    sim = tube(params, r, length, dev)
    rate = timed(sim, steps, warm)
    cases[f"tube_walls_R{r:g}_L{length:g}"] = {"particles": sim.n, "particle_steps_per_s": rate}
    print(f"tube walls: {sim.n} particles, {rate:.3e} particle-steps/s", flush=True)
    shape, box = (HelixShape(2.0, 4.0, 1.0, (0.8, 1.2)), (10.0, 8.0, 8.0)) if args.small else (FIG2_ABF,
                                                                                                (40.0, 24.0, 24.0))
    sim, _, _ = build_abf_simulation(params, DPDUnitSystem(params=params), box, shape, device=dev,
                                     trajectory_every=10**9)
    rate = timed(sim, steps, warm)
    cases[f"abf_box_{box[0]:g}x{box[1]:g}x{box[2]:g}"] = {"particles": sim.n, "particle_steps_per_s": rate}
    print(f"abf: {sim.n} particles, {rate:.3e} particle-steps/s", flush=True)
    if args.network:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            net = network_loop(args.network, dev, steps, warm, tmp)
        cases[f"network_{args.network}"] = net
        print(f"{net['description']}\nnetwork: {net['particles']} particles built in {net['build_s']:.0f} s, "
              f"{net['particle_steps_per_s']:.3e} particle-steps/s, {net['s_per_control_step']:.0f} s per control "
              f"step, {net['hours_per_episode']:.0f} h per episode; checkpoint {net['checkpoint_mb']:.0f} "
              f"MB", flush=True)
    best = max(v["particle_steps_per_s"] for k, v in cases.items() if k.startswith("solvent"))
    entry = {"machine": describe_machine(args.device), "device": dev.name, "steps": steps, "cases": cases,
             "best_solvent_particle_steps_per_s": best, "goal_h100": 5e8,
             "blood_run_estimate": blood_run_estimate(best, params)}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(out.read_text()) if out.is_file() else {}
    data[dev.name if dev.is_cuda else "cpu"] = entry
    out.write_text(json.dumps(data, indent=1, default=float))
    est = entry["blood_run_estimate"]
    hours = ", ".join(f"{r['gpu_hours']:.0f} GPU-h at Re = {r['inlet_reynolds']:.3g}" for r in est["by_reynolds"])
    print(f"best solvent {best:.3e} particle-steps/s; network blood run: {hours} (paper: {64 * 24} P100 GPU-h)")


if __name__ == "__main__":
    main()
