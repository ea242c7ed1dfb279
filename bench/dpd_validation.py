"""Full-length DPD validations (meant for one H100): viscosity, tube Poiseuille, and the Fig. 2 ABF sweep.

    python bench/dpd_validation.py --part flow --out bench/results            # viscosity + tube profile
    python bench/dpd_validation.py --part abf --frequencies 3 5 7 --out ...   # swimming speed per frequency
    python bench/dpd_validation.py --part figure --out bench/results          # merge abf_*.json, fit, plot

Each part writes JSON (and the figure part a PNG) under --out; the ABF part can be split over processes by
frequency lists, and the figure part merges them and compares with Mhanna et al. 2014 (the paper's Fig. 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from abf_ros.benchmarking import describe_machine  # noqa: E402
from sim_node.worlds.dpd.experiments import (  # noqa: E402
    FIG2_MOMENT_N_M_PER_T as FIG2_MOMENT,
)
from sim_node.worlds.dpd.experiments import (  # noqa: E402
    abf_swimming,
    fit_step_out,
    reverse_poiseuille,
    step_out_speed,
    tube_poiseuille,
)
from sim_node.worlds.dpd.units import DPDParams, DPDUnitSystem  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "sim_node/worlds/dpd/data/mhanna2014_speed_vs_frequency.csv"


def part_flow(args: argparse.Namespace, params: DPDParams) -> dict:
    t = time.time()
    vis = reverse_poiseuille(params, box=(16.0, 16.0, 32.0), g=0.03, steps=args.flow_steps, equilibrate=1000,
                             device=args.device)
    t_vis = time.time() - t
    print(f"viscosity: measured {vis.viscosity:.3f}, kinetic theory x correction {vis.predicted:.3f} "
          f"(ratio {vis.ratio:.3f}), {t_vis:.0f} s", flush=True)
    t = time.time()
    res = {}
    for name, eta in (("measured_viscosity", vis.viscosity), ("unit_conversion_viscosity", params.viscosity)):
        if name == "unit_conversion_viscosity" and res:
            tube = res["measured_viscosity"]["_tube"]
        else:
            tube = tube_poiseuille(params, radius=6.0, length=16.0, g=0.1, steps=args.flow_steps, equilibrate=1000,
                                   device=args.device, viscosity=eta)
        analytic = params.mass_density * 0.1 * (6.0**2 - tube.r**2) / (4.0 * eta)
        ok = np.isfinite(tube.u)
        res[name] = {"_tube": tube, "viscosity": eta,
                     "max_relative_error": float(np.max(np.abs(tube.u[ok] - analytic[ok])) / analytic[0])}
    tube = res["measured_viscosity"]["_tube"]
    print(f"tube: slip radius {tube.slip_radius:.3f} (wall 6), max rel. error {tube.max_relative_error:.3%} "
          f"(measured eta), {res['unit_conversion_viscosity']['max_relative_error']:.3%} (unit conversion eta), "
          f"inside wall {tube.inside_wall}, solvent {tube.solvent_count}, {time.time() - t:.0f} s", flush=True)
    out = {"machine": describe_machine(args.device), "params": params.__dict__,
           "viscosity": {"measured": vis.viscosity, "kinetic_theory": params.kinetic_viscosity,
                         "unit_conversion": params.viscosity, "ratio_measured_to_unit_conversion": vis.ratio,
                         "z": vis.z.tolist(), "u": vis.u.tolist(), "fit": vis.fit.tolist(), "seconds": t_vis},
           "tube": {"radius": 6.0, "slip_radius": tube.slip_radius, "inside_wall": tube.inside_wall,
                    "solvent_count_start_end": tube.solvent_count, "wall_bounces": tube.bounces,
                    "r": tube.r.tolist(), "u": tube.u.tolist(),
                    "max_relative_error_measured_viscosity": res["measured_viscosity"]["max_relative_error"],
                    "max_relative_error_unit_conversion_viscosity":
                        res["unit_conversion_viscosity"]["max_relative_error"]}}
    return out


def _plot_flow(out: dict, path: Path, params: DPDParams) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    v = out["viscosity"]
    ax[0].plot(v["z"], v["u"], "o", ms=3, label="DPD")
    ax[0].plot(v["z"], v["fit"], "-", label=f"fit: eta = {v['measured']:.2f} (theory {v['kinetic_theory']:.2f})")
    ax[0].set(xlabel="z (r_c)", ylabel="u_x", title="reverse Poiseuille")
    ax[0].legend()
    tb = out["tube"]
    r = np.asarray(tb["r"])
    ax[1].plot(r, tb["u"], "o", ms=3, label="DPD")
    rr = np.linspace(0, tb["radius"], 100)
    ax[1].plot(rr, params.mass_density * 0.1 * (tb["radius"]**2 - rr**2) / (4 * v["measured"]), "-",
               label="Poiseuille (measured eta)")
    ax[1].axvline(tb["radius"], color="k", lw=0.5)
    ax[1].set(xlabel="r (r_c)", ylabel="u_x", title="tube, frozen walls + bounce-back")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def part_abf(args: argparse.Namespace, params: DPDParams, units: DPDUnitSystem) -> dict:
    rows = []
    for f in args.frequencies:
        t = time.time()
        measure = max(args.periods / f, args.min_window_s if f < 9.5 else 1.5 * args.min_window_s)
        r = abf_swimming(f, params, units, device=args.device, measure_s=measure, warmup_s=args.warmup_s,
                         seed=int(f * 100))
        rows.append({"frequency_hz": f, "speed_um_s": r.speed_um_s, "rotation_hz": r.rotation_hz,
                     "seconds": time.time() - t, "t_s": r.time_s.tolist(), "com_x_um": r.com_um[:, 0].tolist()})
        print(f"abf {f:5.2f} Hz: speed {r.speed_um_s:7.3f} um/s, rotation {r.rotation_hz:6.3f} Hz, "
              f"{time.time() - t:.0f} s", flush=True)
        Path(args.out, f"abf_{args.tag}.json").write_text(json.dumps({"rows": rows, "units": _units(units)}))
    return {"rows": rows}


def _units(u: DPDUnitSystem) -> dict:
    return {"length_m": u.length_m, "time_s": u.time_s, "viscosity_pa_s": u.viscosity_pa_s, "mass_kg": u.mass_kg,
            "torque_n_m": u.torque_n_m, "dpd_viscosity": u.params.viscosity}


def fit_rotation(frequency_hz: np.ndarray, rotation_hz: np.ndarray) -> float:
    """Step-out frequency f_c (Hz) from mean rotation rates: Omega = w below w_c, w - sqrt(w^2 - w_c^2) above."""
    from scipy.optimize import least_squares

    f = np.asarray(frequency_hz, dtype=float)
    rot = np.asarray(rotation_hz, dtype=float)
    res = least_squares(lambda p: step_out_speed(f, 1.0, p[0]) - rot, [float(np.max(rot))], bounds=([0], [np.inf]))
    return float(res.x[0])


def part_figure(args: argparse.Namespace) -> dict:
    """Merge the runs; the DPD model is V = a Omega with a from a regression of the speed on the body's own
    rotation rate (geometry only) and f_c from the rotation rates (drag and magnetic torque)."""
    flow = Path(args.out, "dpd_flow_validation.json")
    if flow.is_file():
        _plot_flow(json.loads(flow.read_text()), Path(args.out) / "dpd_flow_validation.png", DPDParams())
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    for p in sorted(Path(args.out).glob("abf_*.json")):
        rows += json.loads(p.read_text())["rows"]
    rows.sort(key=lambda r: r["frequency_hz"])
    f_dpd = np.array([r["frequency_hz"] for r in rows])
    v_dpd = np.array([r["speed_um_s"] for r in rows])
    rot = np.array([r["rotation_hz"] for r in rows])
    exp = np.loadtxt(DATA, delimiter=",", skiprows=1)
    a_exp, wc_exp = fit_step_out(exp[:, 0], exp[:, 1])
    w_rot = 2 * math.pi * rot
    a_dpd = float(np.sum(v_dpd * w_rot) / np.sum(w_rot**2))
    fc_dpd = fit_rotation(f_dpd, rot)
    m_match = FIG2_MOMENT * wc_exp / (2 * math.pi * fc_dpd)
    v_exp_at = np.interp(f_dpd, exp[:, 0], exp[:, 1])
    below = f_dpd <= fc_dpd
    rel = np.abs(v_dpd[below] - v_exp_at[below]) / v_exp_at[below]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ff = np.linspace(0.1, 14, 300)
    ax[0].plot(ff, step_out_speed(2 * math.pi * ff, a_exp, wc_exp), "k-", label="ODE model fit to experiments")
    ax[0].plot(exp[:, 0], exp[:, 1], "kx", label="experiments (Mhanna et al. 2014)")
    ax[0].plot(f_dpd, v_dpd, "C0^", label="DPD, m = 1e-14 N m/T")
    ax[0].plot(ff, a_dpd * step_out_speed(ff, 2 * math.pi, fc_dpd), "C0--", lw=1,
               label=f"DPD model: a = {a_dpd:.3f} um/rad, f_c = {fc_dpd:.2f} Hz")
    ax[0].plot(ff, a_dpd * step_out_speed(ff, 2 * math.pi, wc_exp / (2 * math.pi)), "C1:",
               label=f"DPD a and drag, m = {m_match:.2g} N m/T")
    ax[0].set(xlabel="field frequency (Hz)", ylabel="swimming speed (um/s)", title="ABF of Fig. 2, B = 3 mT")
    ax[0].legend(fontsize=7)
    ax[1].plot(rot, v_dpd, "C0^", label="DPD runs")
    rr = np.linspace(0, max(rot.max(), 9.5), 50)
    ax[1].plot(rr, 2 * math.pi * a_dpd * rr, "C0--", label=f"DPD: a = {a_dpd:.3f} um/rad")
    ax[1].plot(rr, 2 * math.pi * a_exp * rr, "k-", label=f"experiments: a = {a_exp:.3f} um/rad")
    ax[1].set(xlabel="body rotation rate (Hz)", ylabel="swimming speed (um/s)", title="propulsion per turn")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(Path(args.out) / "dpd_abf_speed_vs_frequency.png", dpi=130)
    out = {"frequency_hz": f_dpd.tolist(), "speed_um_s": v_dpd.tolist(), "rotation_hz": rot.tolist(),
           "dpd": {"a_um_per_rad": a_dpd, "step_out_hz": fc_dpd, "moment_n_m_per_t": FIG2_MOMENT,
                   "moment_matching_experimental_step_out": m_match},
           "fit_experiment": {"a_um_per_rad": a_exp, "omega_c": wc_exp, "step_out_hz": wc_exp / (2 * math.pi)},
           "max_relative_error_below_step_out": float(rel.max()) if rel.size else None,
           "runs": rows}
    print(json.dumps({k: v for k, v in out.items() if k != "runs"}, indent=1))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["flow", "abf", "figure"], required=True,
                    help="flow: viscosity and tube runs; abf: swimming runs; figure: merge, fit and plot (no GPU)")
    ap.add_argument("--device", default=None, help="warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--out", default="bench/results", help="folder for JSON and figures")
    ap.add_argument("--frequencies", type=float, nargs="*", default=[3, 5, 7, 8, 9, 10, 11, 13],
                    help="field frequencies (Hz) for --part abf")
    ap.add_argument("--periods", type=float, default=2.0, help="field periods in the measurement window")
    ap.add_argument("--min-window-s", type=float, default=0.2,
                    help="shortest measurement window, s (x1.5 above 9.5 Hz, where the speed oscillates)")
    ap.add_argument("--warmup-s", type=float, default=0.05, help="time before measuring, s")
    ap.add_argument("--tag", default="0", help="suffix of the abf JSON file (one per process)")
    ap.add_argument("--flow-steps", type=int, default=6000, help="sampling steps of the flow validations")
    ap.add_argument("--time-s", type=float, default=5e-3, help="seconds per DPD time unit for the ABF runs")
    args = ap.parse_args(argv)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    params = DPDParams()
    units = DPDUnitSystem(params=params, time_s=args.time_s)
    if args.part == "flow":
        out = part_flow(args, params)
        Path(args.out, "dpd_flow_validation.json").write_text(json.dumps(out, indent=1, default=float))
    elif args.part == "abf":
        part_abf(args, params, units)
    else:
        out = part_figure(args)
        Path(args.out, "dpd_abf_validation.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
