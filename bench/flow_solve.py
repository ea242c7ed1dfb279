"""Benchmark: build the default retinal network and solve its Stokes flow; time, peak memory, accuracy, task.

Goal (issue 3): full default-network build + solve <= 120 s and <= 6 GB on a 2-core machine. Also recorded:
the solver's residuals; the Poiseuille errors; the speed-up of the block preconditioner with the least-squares
commutator over the textbook identity / mu Schur approximation (both run here, on "retina-small"); and whether
the default target is what the paper's task needs: rarely reached by a passive tracer, reachable by a steered
swimmer (U = 0.2, D = 0.1, T_max = 500), measured with the SDE engine and a simple path-following steering.

Run alone (it is heavy):  nice .venv/bin/python bench/flow_solve.py  -> bench/results/flow_solve.json
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from abf_ros.benchmarking import describe_machine

RESULTS = Path(__file__).parent / "results" / "flow_solve.json"


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2**30  # ru_maxrss is KiB on Linux


def full_build(name: str) -> tuple[dict, object]:
    from abf_ros.geometry.catalog import build_retina, retina_spec

    t0, cpu0 = time.perf_counter(), time.process_time()
    world = build_retina(retina_spec(name), progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    flow = world.meta["flow"]
    out = {"world": name, "grid": list(world.grid.shape), "wall_s": wall, "cpu_s": cpu, "peak_rss_gib": peak_rss_gib(),
           "geometry_s": world.meta["provenance"]["seconds"]["geometry"], "solver_s": flow["seconds"],
           **{k: flow[k] for k in ("fluid_cells", "velocity_unknowns", "minres_iterations", "minres_relative_residual",
                                   "momentum_relative_residual", "divergence_max_over_speed_max",
                                   "flux_spread_over_x_planes", "inlet_mean", "inlet_max", "max_speed")},
           "body_force": world.meta["body_force"][0], "goal": {"wall_s": 120.0, "peak_rss_gib": 6.0}}
    return out, world


def preconditioner_ratio() -> dict:
    """MINRES iterations and time, LSC vs identity Schur block, same matrices, on retina-small."""
    import pyamg
    import scipy.sparse as sp
    from scipy.sparse.linalg import LinearOperator, minres

    from abf_ros.flow.stokes import StokesConfig, assemble, connected_fluid
    from abf_ros.geometry.retina import RetinaSpec, retina_geometry

    world = retina_geometry(RetinaSpec.small())
    phi = world.sdf.astype(np.float64)
    fluid = connected_fluid(world.grid, phi < 0, world.inlet)
    A, D, unknown = assemble(world.grid, phi, fluid, StokesConfig())
    n_u, n_p = A.shape[0], D.shape[0]
    K = sp.bmat([[A, D.T], [D, None]], format="csr")
    rhs = np.zeros(n_u + n_p)
    rhs[: int(unknown[0].sum())] = 1.0
    amg = pyamg.ruge_stuben_solver(A, max_coarse=500).aspreconditioner()
    q_inv = 1.0 / A.diagonal()
    Ls = D @ sp.diags(q_inv) @ D.T
    Ls = (Ls + sp.identity(n_p) * (1e-10 * Ls.diagonal().mean())).tocsr()
    amg_l = pyamg.smoothed_aggregation_solver(Ls, symmetry="symmetric", max_coarse=500).aspreconditioner()
    schur = {"identity": lambda r: r,
             "lsc": lambda r: amg_l.matvec(D @ (q_inv * (A @ (q_inv * (D.T @ amg_l.matvec(r))))))}
    out = {}
    for name, s_inv in schur.items():
        M = LinearOperator(K.shape, matvec=lambda r, s=s_inv: np.concatenate([amg.matvec(r[:n_u]), s(r[n_u:])]))
        count = [0]
        t0 = time.perf_counter()
        x, code = minres(K, rhs, M=M, rtol=1e-8, maxiter=5000,
                         callback=lambda _x, c=count: c.__setitem__(0, c[0] + 1))
        out[name] = {"iterations": count[0], "seconds": time.perf_counter() - t0, "converged": code == 0,
                     "relative_residual": float(np.linalg.norm(K @ x - rhs) / np.linalg.norm(rhs))}
    out["speedup_lsc_over_identity"] = out["identity"]["seconds"] / out["lsc"]["seconds"]
    out["world"] = "retina-small"
    return out


def poiseuille() -> dict:
    from abf_ros.flow import solve_stokes
    from abf_ros.geometry.tubes import Tubes, periodic_grid, sdf_on_grid

    out = {}
    for radius in (3.0, 5.0, 10.0):
        n = int(2 * radius + 4)
        grid = periodic_grid((4.0, n, n), 1.0)
        c = n / 2
        sdf = sdf_on_grid(Tubes(np.array([[-10.0, c, c]]), np.array([[14.0, c, c]]), np.array([radius])), grid)
        sol = solve_stokes(grid, sdf, np.array([1.0, c, c]), normalise=False)
        x = grid.points()
        r2 = (x[..., 1] - c) ** 2 + (x[..., 2] - c) ** 2
        exact = np.where(r2 < radius**2, (radius**2 - r2) / 4.0, 0.0)
        u = sol.cell_velocity()[..., 0]
        out[f"radius_{radius:g}_cells_l2_error"] = float(np.sqrt(((u - exact) ** 2).sum() / (exact**2).sum()))
    return out


def task(world, walkers: int, seed: int = 1) -> dict:
    """Fraction of walkers reaching the default target: passive (U = 0) and steered along meta["target_path"]."""
    from abf_ros.sde_params import SDEParams
    from sim_node.worlds.sde import SDEWorld

    path = np.asarray(world.meta["target_path"])
    params = SDEParams()

    def run(steer: bool) -> dict:
        sde = SDEWorld(world, SDEParams(swim_speed=params.swim_speed if steer else 0.0), num_walkers=walkers,
                       seed=seed)
        sde.reset()
        reached = np.zeros(walkers, dtype=bool)
        t_hit = np.full(walkers, np.nan)
        for step in range(params.max_steps):
            x = sde.position
            d = np.zeros((walkers, 3))
            if steer:  # head for the route a few points ahead, pulled back towards the centreline
                near = np.argmin(((x[:, None, :] - path[None]) ** 2).sum(-1), axis=1)
                ahead = path[np.minimum(near + 3, len(path) - 1)] - x
                d = ahead / np.maximum(np.linalg.norm(ahead, axis=1, keepdims=True), 1e-9) + 0.5 * (path[near] - x)
            r = sde.step(d.astype(np.float32))
            t_hit[r.reached & ~reached] = (step + 1) * params.dt
            reached |= r.reached
            if np.all(sde.done):
                break
        return {"reached_fraction": float(reached.mean()),
                "mean_time_to_target": None if not reached.any() else float(np.nanmean(t_hit))}

    return {"walkers": walkers, "swim_speed": params.swim_speed, "noise_D": params.noise_D, "t_max": params.t_max,
            "target": world.target.tolist(), "passive": run(False), "steered_path_following": run(True)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="retina", choices=("retina", "retina-small"), help="network to build")
    ap.add_argument("--walkers", type=int, default=64, help="walkers per task run (0 skips the task check)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="JSON output")
    ap.add_argument("--save", type=Path, help="also save the built world here (.npz), e.g. to draw its figures")
    args = ap.parse_args()
    result = {"machine": describe_machine()}
    result["build"], world = full_build(args.world)  # first, so peak_rss_gib is the build's own
    print(json.dumps(result["build"], indent=1), flush=True)
    if args.save is not None:
        world.save(args.save)
    result["poiseuille"] = poiseuille()
    result["preconditioner"] = preconditioner_ratio()
    print(json.dumps(result["preconditioner"], indent=1), flush=True)
    if args.walkers > 0:
        result["task"] = task(world, args.walkers)
        print(json.dumps(result["task"], indent=1), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
