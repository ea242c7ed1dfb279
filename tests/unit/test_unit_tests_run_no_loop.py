"""Unit tests read the golden recordings (tests/data) and never start the ROS loop: that is tests/nodes' and
tests/system's work."""

from __future__ import annotations

import ast
from pathlib import Path

UNIT = Path(__file__).resolve().parent
#: What starts nodes or the whole loop.
LOOP_MODULES = ("abf_app.launch", "abf_ros.ros.runtime", "tests.ros_helpers", "rclpy.node", "rclpy.executors")


def loop_imports(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
            [node.module or ""] if isinstance(node, ast.ImportFrom) else []
        found += [n for n in names if n.startswith(LOOP_MODULES) or n.endswith(".node")]
    return found


def test_no_unit_test_imports_what_starts_the_loop():
    offenders = {p.name: loop_imports(p) for p in sorted(UNIT.glob("test_*.py")) if loop_imports(p)}
    assert not offenders, f"these unit tests start nodes or the loop; move them to tests/nodes: {offenders}"


def test_the_check_sees_a_loop_import(tmp_path):
    probe = tmp_path / "test_probe.py"
    probe.write_text("def test_x():\n    from abf_app.launch import run_in_process\n"
                     "    from sim_node.node import SimNode\n")
    assert loop_imports(probe) == ["abf_app.launch", "sim_node.node"]
