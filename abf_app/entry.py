"""The loop's console scripts: signals are taken before the heavy imports (Warp, torch, rclpy: seconds), so a
Ctrl-C or SIGTERM while a command is still starting ends it at once with exit 130 / 143 and one line, not a
traceback; the command's own main() then takes them over (``abf_ros.interrupt.install``)."""

from __future__ import annotations

import importlib

from abf_ros import interrupt


def _run(prog: str, module: str) -> int:
    interrupt.exit_while_starting(prog)
    return importlib.import_module(module).main()


def abf_run() -> int:
    return _run("abf-run", "abf_app.launch")


def abf_sim() -> int:
    return _run("abf-sim", "sim_node.node")


def abf_policy() -> int:
    return _run("abf-policy", "policy_node.node")


def abf_field() -> int:
    return _run("abf-field", "field_node.node")


def abf_record() -> int:
    return _run("abf-record", "abf_ros.ros.recorder_node")
