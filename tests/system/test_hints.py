"""Every command our messages and docstrings suggest (in backticks) exists and takes the flags they name.

A hint that does not work is worse than none: a newcomer types it as printed. The hints are found in the
source's string literals (f-string fields read as a placeholder), and each is run with ``--help`` in place of
its arguments: the command must exist, exit 0, and list every ``--flag`` the hint uses.
"""

from __future__ import annotations

import ast
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
HINT = re.compile(r"`((?:abf-[a-z]+|bench/\w+\.py|python -m [\w.]+|rerun)(?: [^`]*)?)`")
SUBCOMMANDS = {"abf-flow", "abf-geometry"}
DOCS = (ROOT / "docs" / "ros-users.md",)


def _strings(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.value
        elif isinstance(node, ast.JoinedStr):
            yield "".join(v.value if isinstance(v, ast.Constant) else "X" for v in node.values)


def _hints() -> list[str]:
    found = set()
    for folder in ("abf_ros", "abf_app", "sim_node", "policy_node", "field_node", "msgs_schema"):
        for path in (ROOT / folder).rglob("*.py"):
            for text in _strings(path):
                found.update(m.group(1).strip() for m in HINT.finditer(text))
    for doc in DOCS:  # the commands a ROS user reads in the docs, too
        found.update(m.group(1).strip() for m in HINT.finditer(doc.read_text()))
    return sorted(found)


def _help_command(hint: str) -> tuple[list[str], list[str]]:
    """(the hint's command with --help for its arguments, the flags it names)."""
    words = shlex.split(hint.replace("{", "").replace("}", ""))
    if words[0] == "python":
        cmd, rest = [sys.executable, "-m", words[2]], words[3:]
    elif words[0].startswith("bench/"):
        cmd, rest = [sys.executable, str(ROOT / words[0])], words[1:]
    else:
        cmd, rest = [str(BIN / words[0])], words[1:]
    if words[0] in SUBCOMMANDS and rest:
        cmd.append(rest[0])
    ours = rest[:rest.index("--ros-args")] if "--ros-args" in rest else rest  # the rest is rcl's, not argparse's
    return [*cmd, "--help"], [w.split("=")[0] for w in ours if w.startswith("--")]


def test_the_source_holds_hints_to_check():
    hints = _hints()
    assert {"abf-flow solve X", "rerun --bind 127.0.0.1 OUT.rrd", "abf-run --log-time wall"} <= set(hints), hints


@pytest.mark.parametrize("hint", _hints())
def test_every_hint_is_a_command_that_works(hint):
    cmd, flags = _help_command(hint)
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, f"`{hint}`: {' '.join(cmd)} -> {out.returncode}\n{out.stderr[-2000:]}"
    missing = [f for f in flags if f not in out.stdout]
    assert not missing, f"`{hint}` names {missing}, which {' '.join(cmd[:-1])} does not take"
