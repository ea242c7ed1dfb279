"""What every benchmark records beside its numbers: the machine it ran on, and where the JSON goes.

One description for all benchmarks (bench/*.py), so results from different scripts and machines compare: the
platform, CPU model and count (and how many this process may use), the load average at the start (the
development machines are shared), Python, numpy and Warp versions, and the GPU where one answers.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results"


def _gpu_name() -> str | None:
    if not shutil.which("nvidia-smi"):
        return None
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_machine(device: str | None = None) -> dict[str, object]:
    """The machine's description; ``device`` names the Warp device the benchmark ran on, if any."""
    import numpy as np

    info: dict[str, object] = {
        "platform": platform.platform(), "cpu": _cpu_model(), "cpu_count": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)), "load_average_at_start": list(os.getloadavg()),
        "python": platform.python_version(), "numpy": np.__version__, "gpu": _gpu_name(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    if "warp" in sys.modules or device is not None:
        import warp as wp

        from abf_ros import warp_init

        info["warp"] = wp.__version__
        if device is not None:
            warp_init.init(device)
            info["device"] = wp.get_device(device).name
    return info


def write_result(name: str, data: dict, path: Path | None = None, device: str | None = None) -> Path:
    """bench/results/<name>.json (or ``path``), with the machine's description under "machine"."""
    path = path or RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"benchmark": name, "machine": describe_machine(device), **data}, indent=2,
                               default=float) + "\n")
    return path
