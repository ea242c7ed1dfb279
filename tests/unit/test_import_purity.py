"""Libraries never import rclpy: only abf_ros.ros, the launchers and the node modules may."""

from __future__ import annotations

import json
import subprocess
import sys

ALLOWED = ("abf_ros.ros", "abf_app.launch", "abf_app.hil", "sim_node.node", "sim_node.lab.node", "policy_node.node",
           "field_node.node", "coil_node.node", "tracker_node.node")

SCRIPT = """
import importlib, json, pkgutil, sys
allowed = tuple(json.loads(sys.argv[1]))
checked, offenders = [], []
for top in ("msgs_schema", "abf_ros", "sim_node", "policy_node", "field_node", "coil_node", "tracker_node",
            "abf_app"):
    pkg = importlib.import_module(top)
    for info in pkgutil.walk_packages(pkg.__path__, top + "."):
        if info.name.startswith(allowed) or info.name.endswith("__main__"):
            continue
        importlib.import_module(info.name)
        checked.append(info.name)
        if "rclpy" in sys.modules:
            offenders.append(info.name)
            break
print(json.dumps({"checked": checked, "offenders": offenders}))
"""


def test_no_library_module_imports_rclpy():
    out = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(ALLOWED)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert {"sim_node.worlds.sde", "abf_ros.recording.mcap_ros2", "abf_ros.field", "msgs_schema.contract",
            "abf_ros.acceptance", "abf_ros.interrupt",
            "policy_node.policies.base", "abf_app.figures", "tracker_node.tracking",
            "coil_node.driver"} <= set(result["checked"])
    assert result["offenders"] == [], f"{result['offenders'][0]} imports rclpy"
