"""Arrows point one way: msgs_schema <- abf_ros (core) <- the node packages <- abf_app (applications).

Read from the source (every import statement, lazy ones inside functions too), so an upward import fails here
even where no test happens to execute it. Node packages never import each other: what two of them share lives
in the core.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

LAYERS: dict[str, int] = {
    "msgs_schema": 0,
    "abf_ros": 1,
    "sim_node": 2, "policy_node": 2, "field_node": 2, "coil_node": 2, "tracker_node": 2,
    "abf_app": 3,
}


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def _arrows() -> list[tuple[str, int, str]]:
    """(file, line, imported module) for every import between two of the project's packages."""
    found = []
    for package in LAYERS:
        for path in sorted((ROOT / package).rglob("*.py")):
            for line, module in _imports(path):
                top = module.split(".")[0]
                if top in LAYERS and top != package:
                    found.append((str(path.relative_to(ROOT)), line, module))
    return found


def _wrong_way(file: str, module: str) -> str | None:
    mine, theirs = file.split("/")[0], module.split(".")[0]
    if LAYERS[theirs] > LAYERS[mine]:
        return f"{mine} (layer {LAYERS[mine]}) imports {theirs} (layer {LAYERS[theirs]})"
    if LAYERS[theirs] == LAYERS[mine]:
        return f"node package {mine} imports node package {theirs}"
    return None


def test_every_package_is_assigned_a_layer() -> None:
    tops = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file() and p.name not in ("tests", "bench")}
    assert tops == set(LAYERS), f"packages without a layer: {sorted(tops - set(LAYERS))}"


def test_no_import_points_up_or_sideways() -> None:
    arrows = _arrows()
    assert len(arrows) > 100  # the walk sees the project's real imports
    wrong = [f"{f}:{line}: {m}: {why}" for f, line, m in arrows if (why := _wrong_way(f, m))]
    assert wrong == [], "\n".join(wrong)


@pytest.mark.parametrize(("file", "module", "allowed"), [
    ("abf_ros/ros/convert.py", "abf_ros.field", False),
    ("sim_node/loop.py", "policy_node.rl", False),
    ("abf_app/launch.py", "sim_node.node", True),
    ("policy_node/node.py", "abf_ros.ros.qos", True),
])
def test_the_rule_itself(file: str, module: str, allowed: bool) -> None:
    assert (_wrong_way(file, module) is None) == allowed
