"""Benchmark the field driver: CPU time per control step (direction -> command) and per B(t) sample (-> currents).

Writes ``bench/results/field_driver.json`` with the machine's description. The baseline, timed in the same
process, is what a driver without coils or safety would do: ``RotatingField(p, ...)`` per step and
``RotatingField.sample(t)`` per sample; ratios are driver time over baseline time.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from abf_ros.benchmarking import describe_machine
from abf_ros.field import RotatingField
from abf_ros.progress import progress
from field_node.driver import FieldDriver, FieldDriverConfig
from field_node.safety import FieldState

DT = 1e-4  # the simulated loop's control step, seconds


def cpu_time_per_call(fn: Callable[[int], object], n: int, repeats: int, bar: tqdm) -> dict[str, float]:
    """Median and best process CPU time per call over ``repeats`` runs of n calls, microseconds."""
    runs = []
    for _ in range(repeats):
        start = time.process_time()
        for k in range(n):
            fn(k)
        runs.append((time.process_time() - start) / n * 1e6)
        bar.update(1)
    return {"median_us": float(np.median(runs)), "best_us": float(np.min(runs))}


def bench_model(model: str, n: int, repeats: int, bar: tqdm) -> dict[str, object]:
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    # A watchdog longer than the whole run, so every timed sample is of a live field (not of an idle one).
    driver = FieldDriver(FieldDriverConfig(coil_model=model, watchdog_timeout_s=1e3))
    clock = {"t": 0.0}

    def step(k: int) -> object:
        clock["t"] += DT
        return driver.on_direction(directions[k], clock["t"])

    def sample(k: int) -> object:
        clock["t"] += DT / 10
        return driver.sample(clock["t"])

    out: dict[str, object] = {"coils": driver.coils.n_coils}
    out["control_step"] = cpu_time_per_call(step, n, repeats, bar)
    driver.on_direction(directions[0], clock["t"])
    out["sample"] = cpu_time_per_call(sample, n, repeats, bar)
    last = driver.sample(clock["t"])
    if last.state is not FieldState.ACTIVE or not np.any(last.currents):
        raise RuntimeError(f"benchmark measured a dead field ({last.state}); the timings would be meaningless")
    return out


def bench_baseline(n: int, repeats: int, bar: tqdm) -> dict[str, object]:
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(n, 3))
    cmd = RotatingField((1.0, 0.0, 0.0))
    return {
        "control_step": cpu_time_per_call(lambda k: RotatingField(tuple(directions[k]), 1e3, 3e-3, k * DT), n,
                                          repeats, bar),
        "sample": cpu_time_per_call(lambda k: cmd.sample(k * DT / 10), n, repeats, bar),
    }


def figure(path: Path) -> None:
    """One scenario on the Helmholtz set: an axis change, a frequency the amplifiers cannot hold, the watchdog."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex="col")
    for col, (f, title) in enumerate([(1e3, "1 kHz: axis e_x -> e_y at 2 ms, controller silent from 4 ms"),
                                      (4e3, "4 kHz: slew limit lowers B")]):
        d = FieldDriver(FieldDriverConfig(frequency_hz=f, watchdog_timeout_s=1e-3, ramp_time_s=1e-3))
        t = np.arange(0.0, 7e-3, 1.0 / f / 50)
        rows = []
        for ti in t:
            if ti < 4e-3:
                d.on_direction([1.0, 0.0, 0.0] if ti < 2e-3 else [0.0, 1.0, 0.0], ti)
            s = d.sample(ti)
            rows.append((*s.b_actual, *s.currents))
        r = np.asarray(rows)
        for i, name in enumerate("xyz"):
            axes[0, col].plot(t * 1e3, r[:, i] * 1e3, label=f"B_{name}")
            axes[1, col].plot(t * 1e3, r[:, 3 + i], label=f"I {d.coils.coil_names[i]}")
        axes[0, col].set_title(title, fontsize=9)
        axes[0, col].set_ylabel("field produced, mT")
        axes[1, col].set_ylabel("current, A")
        axes[1, col].set_xlabel("time, ms")
        axes[0, col].legend(fontsize=7, loc="upper right")
        axes[1, col].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=20000, help="calls per timed run (default: 20000)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per measurement; the median is reported")
    parser.add_argument("--models", nargs="+", default=["helmholtz", "octomag-illustrative"],
                        help="coil models to time (built-in names or calibration files)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "field_driver.json",
                        help="where to write the JSON results")
    parser.add_argument("--figure", type=Path, default=None,
                        help="also draw currents and field over an axis change and a watchdog ramp (PNG)")
    args = parser.parse_args(argv)
    with progress(total=2 * args.repeats * (1 + len(args.models)), desc="field driver", unit="run",
                  leave=True) as bar:
        base = bench_baseline(args.calls, args.repeats, bar)
        models = {m: bench_model(m, args.calls, args.repeats, bar) for m in args.models}
    for m in models.values():
        for what in ("control_step", "sample"):
            m[what]["ratio_to_baseline"] = m[what]["median_us"] / base[what]["median_us"]
    result = {"benchmark": "field_driver", "machine": describe_machine(), "calls": args.calls, "repeats": args.repeats,
              "unit": "microseconds of process CPU time per call", "baseline": base, "models": models}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for name, m in models.items():
        print(f"{name:>22}: control step {m['control_step']['median_us']:.1f} us "
              f"({m['control_step']['ratio_to_baseline']:.1f}x baseline), sample {m['sample']['median_us']:.1f} us "
              f"({m['sample']['ratio_to_baseline']:.1f}x baseline)")
    if args.figure is not None:
        figure(args.figure)
        print(f"figure: {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
