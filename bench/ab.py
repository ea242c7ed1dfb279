"""Benchmarks at two revisions, run alternately on the same machine: did a change leave the speeds alone?

Each revision is exported (``git archive``) to a folder of its own, so a benchmark that writes into its tree's
``bench/results`` writes there and not into this checkout. The cases run base, new, base, new, ... so that a
change of the machine's load falls on both sides alike; every number the benchmark writes (outside its
"machine" block) is compared as the median over rounds, new / base. A ratio reads by what the number is: above 1
is faster for a rate (steps/s), slower for a time (us, ms, s).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from abf_ros.benchmarking import write_result
from abf_ros.cli import Parser
from abf_ros.progress import progress

ROOT = Path(__file__).resolve().parents[1]

#: name -> (command line in the exported tree, the JSON it writes there, the numbers worth a line of the table).
CASES: dict[str, tuple[list[str], str, tuple[str, ...]]] = {
    "sde": (["bench/sde_throughput.py", "--world", "toy-bifurcation", "--seconds", "2", "--out",
             "bench/results/sde_throughput.json"], "sde_throughput.json", ("best_env_steps_per_s",)),
    "field": (["bench/field_driver.py", "--calls", "5000", "--repeats", "3", "--out",
               "bench/results/field_driver.json"], "field_driver.json",
              ("models.helmholtz.control_step.median_us", "models.helmholtz.sample.median_us")),
    "dpd": (["bench/dpd_throughput.py", "--small", "--device", "cpu", "--compare-box", "0", "--out",
             "bench/results/dpd_throughput.json"], "dpd_throughput.json", ("particle_steps_per_s",)),
    "loop": (["bench/loop_rate.py", "--episodes", "2", "--round-trips", "500"], "loop_rate.json",
             ("steps_per_s", "cross_process.median_ms", "cross_process.p99_ms")),
    "train": (["bench/train_throughput.py", "--world", "toy-bifurcation", "--seconds", "3"], "train_throughput.json",
              ("updates_per_s", "experiences_per_s")),
}


def numbers(data: object, prefix: str = "") -> dict[str, float]:
    """Every number of a benchmark's JSON by its dotted path, the machine's description left out."""
    out: dict[str, float] = {}
    if isinstance(data, dict):
        for key, value in data.items():
            if key != "machine":
                out.update(numbers(value, f"{prefix}{key}."))
    elif isinstance(data, list):
        for i, value in enumerate(data):
            out.update(numbers(value, f"{prefix}{i}."))
    elif isinstance(data, (int, float)) and not isinstance(data, bool):
        out[prefix.rstrip(".")] = float(data)
    return out


def export(rev: str, into: Path) -> Path:
    """The tree of ``rev`` in ``into``, without its results (a benchmark that merges into its JSON would otherwise
    carry the committed numbers of other machines into the comparison)."""
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into), "--exclude=bench/results/*"], input=archive, check=True)
    (into / "bench/results").mkdir(parents=True, exist_ok=True)
    return into


def run_case(tree: Path, argv: list[str], result: str) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, *argv], cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise SystemExit(f"bench/ab.py: {argv[0]} failed in {tree} (exit {out.returncode}):\n{out.stderr[-2000:]}")
    return numbers(json.loads((tree / "bench/results" / result).read_text()))


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="bench/ab.py", description=__doc__.split("\n\n")[0],
                    epilog="Example: bench/ab.py --base 46da04e --rounds 3 sde field dpd loop train")
    parser.add_argument("cases", nargs="+", choices=sorted(CASES), help="benchmarks to compare")
    parser.add_argument("--base", required=True, help="the revision before the change (a commit, tag or branch)")
    parser.add_argument("--new", default="HEAD", help="the revision after it (default: HEAD)")
    parser.add_argument("--rounds", type=int, default=3, help="runs per revision and case, alternating (default: 3)")
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default: bench/results/ab.json)")
    args = parser.parse_args(argv)
    revs = {side: subprocess.run(["git", "rev-parse", "--short", rev], cwd=ROOT, check=True, capture_output=True,
                                 text=True).stdout.strip() for side, rev in (("base", args.base), ("new", args.new))}
    runs: dict[str, dict[str, list[dict[str, float]]]] = {c: {"base": [], "new": []} for c in args.cases}
    report: dict[str, dict] = {}
    t0 = time.perf_counter()
    path = None
    with tempfile.TemporaryDirectory(prefix="abf-ab-") as tmp:
        trees = {side: export(rev, Path(tmp) / side) for side, rev in revs.items()}
        with progress(total=len(args.cases) * args.rounds * 2, desc="benchmarks") as bar:
            for case in args.cases:
                command, result, shown = CASES[case]
                for _ in range(args.rounds):
                    for side in ("base", "new"):
                        runs[case][side].append(run_case(trees[side], command, result))
                        bar.update(1)
                report[case] = compare(runs[case]["base"], runs[case]["new"])
                for key, r in report[case].items():
                    if key.endswith(shown) and r["ratio"] is not None:
                        print(f"{case:6s} {key:60s} base {r['base']:12.4g}  new {r['new']:12.4g}  "
                              f"new/base {r['ratio']:.3f}", flush=True)
                path = write_result("ab", {"revisions": revs, "rounds": args.rounds,  # after each case: a cut
                                           "wall_time_s": time.perf_counter() - t0, "cases": report}, args.out)
    print(f"wrote {path}")
    return 0


def compare(base: list[dict[str, float]], new: list[dict[str, float]]) -> dict[str, dict]:
    """Per number both sides wrote every round: the medians and new / base."""
    out = {}
    for key in sorted(set.intersection(*(set(r) for r in base + new))):
        b, n = statistics.median(r[key] for r in base), statistics.median(r[key] for r in new)
        out[key] = {"base": b, "new": n, "ratio": n / b if b else None}
    return out


if __name__ == "__main__":
    sys.exit(main())
