"""abf-run --hil emulated reaches the target through camera, tracker, policy, field node and coil driver."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader


def test_hil_emulated_reaches_the_target_and_records(tmp_path: Path):
    out = tmp_path / "hil.mcap"
    r = subprocess.run([sys.executable, "-m", "abf_app.launch", "--hil", "emulated", "--geometry", "toy-bifurcation",
                        "--policy", "greedy", "--output", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=240, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert summary["reached"] == 1 and summary["error"] is None
    topics: dict[str, int] = {}
    with out.open("rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    for name in ("/camera/image", "/abf/pose", "/abf/direction", "/field/coils", "/coils/measured", "/abf/episode"):
        assert topics.get(name, 0) > 0, f"{name} not recorded: {topics}"
