"""A hardware host installs no simulator: the policy side (issue 21).

A lab machine runs ``abf-policy`` beside the coil hardware, without ``sim_node``. Each check runs in a fresh
interpreter where ``sim_node`` cannot be imported (``sys.modules["sim_node"] = None`` makes every import of it
fail), builds the policy node for one policy on the toy world (the node loads the world and the policy as it
does on the lab machine) and asks the policy for directions.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, sys
sys.modules["sim_node"] = None  # not installed on this host
import numpy as np
import rclpy
from rclpy.parameter import Parameter

from abf_ros.geometry.catalog import get_world
from abf_ros.geometry.routes import target_route
from policy_node.node import PolicyNode

rclpy.init()
node = PolicyNode([Parameter("policy", value=sys.argv[1]), Parameter("geometry", value="toy-bifurcation")])
route = target_route(get_world("toy-bifurcation"))[0]  # lumen points the target can be reached from
p = np.asarray(node.policy(route[[0, len(route) // 3, 2 * len(route) // 3]]), dtype=float)
node.destroy_node()
rclpy.shutdown()
print(json.dumps({"name": node.policy.name, "shape": list(p.shape), "finite": bool(np.isfinite(p).all()),
                  "swims": bool((np.linalg.norm(p, axis=1) > 0).all()),
                  "sim_modules": sorted(m for m, v in sys.modules.items() if m.startswith("sim_node") and v)}))
"""

CONFIG_IMPORTS_SIM = pytest.mark.xfail(
    strict=True, raises=ImportError,
    reason="policy_node/rl/config.py still imports SDEParams and StartConfig from sim_node; the configuration "
    "rework of issue 21 moves them to the core (then this passes and the mark must go)")


@pytest.mark.parametrize("spec", ["greedy", "geodesic", "optimal-control", "max-success",
                                  pytest.param("vracer", marks=CONFIG_IMPORTS_SIM)])
def test_the_policy_node_loads_and_runs_each_policy_without_the_simulator(spec):
    out = subprocess.run([sys.executable, "-c", SCRIPT, spec], capture_output=True, text=True, timeout=600)
    last = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else ""
    if out.returncode != 0 and last.startswith("ModuleNotFoundError") and "sim_node" in last:
        raise ImportError(last)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["shape"] == [3, 3] and result["finite"] and result["swims"], result
    assert result["sim_modules"] == []


def test_the_check_would_catch_a_policy_that_needs_the_simulator():
    """The blocked import is real: a module of the simulator fails to load in the same set-up."""
    out = subprocess.run([sys.executable, "-c", 'import sys; sys.modules["sim_node"] = None\n'
                          "import sim_node.worlds.sde"], capture_output=True, text=True, timeout=120)
    last = out.stderr.strip().splitlines()[-1]
    assert out.returncode != 0 and last.startswith("ModuleNotFoundError") and "sim_node" in last, out.stderr
