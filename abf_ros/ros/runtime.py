"""Shared entry-point plumbing: network first, then rclpy, then a clean shutdown whatever happens.

Follows ros2/examples (jazzy): main() catches KeyboardInterrupt and ExternalShutdownException, then
destroy_node() and rclpy.try_shutdown(). ``use_sim_time`` is forced on every node, as the contract asks.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

from abf_ros.errors import AbfError
from abf_ros.params import Param, add_arguments, overrides_from_args
from abf_ros.ros.network import configure_network


def node_parser(prog: str, description: str, params: Sequence[Param]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog="Every flag is also a ROS parameter (e.g. --ros-args -p name:=value). Discovery stays on "
               "localhost; ROS_DOMAIN_ID or --domain-id picks the domain.")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain id (default: $ROS_DOMAIN_ID or 42)")
    add_arguments(parser, params)
    return parser


def parameter_overrides(values: dict[str, object]) -> list:
    from rclpy.parameter import Parameter

    return [Parameter("use_sim_time", value=True)] + [Parameter(k, value=v) for k, v in values.items()]


@contextmanager
def stop_requested() -> Iterator[threading.Event]:
    """An event that Ctrl-C or SIGTERM sets, for a spin loop to test between two spin_once calls.

    Why not KeyboardInterrupt: raised wherever the main thread happens to be, it can land in a finalizer or in a
    callback the EventsExecutor runs from C++, where it is dropped; abf-run then ignored Ctrl-C (seen twice in
    full test runs on a loaded machine). A flag the loop reads cannot be lost. A second signal still raises
    KeyboardInterrupt, for a loop stuck where it never reads the flag. Enter it after the executor exists (its
    constructor takes SIGINT and SIGTERM for itself); off the main thread it only hands out the event."""
    event = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return

    def handler(signum, frame) -> None:
        if event.is_set():
            raise KeyboardInterrupt
        event.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield event
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_node(prog: str, description: str, params: Sequence[Param], make_node: Callable[[list], object],
             argv: Sequence[str] | None = None, until: Callable[[object], bool] | None = None,
             on_exit: Callable[[object], int] | None = None) -> int:
    """Parse flags, init rclpy on loopback, spin the node (until ``until(node)`` if given), shut down cleanly."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    ours = argv[: len(argv) - len(ros_args)]
    parser = node_parser(prog, description, params)
    args = parser.parse_args(ours)
    try:
        overrides = overrides_from_args(args, params)
    except AbfError as e:
        parser.error(str(e))
    configure_network(args.domain_id)
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    rclpy.init(args=["prog", *ros_args])
    node = None
    code = 0
    try:
        node = make_node(parameter_overrides(overrides))
        executor = EventsExecutor()  # single-threaded use only, which this loop is; ~2x lower latency
        executor.add_node(node)
        with stop_requested() as stop:  # SIGTERM shuts down like Ctrl-C: recordings closed, nodes destroyed
            while rclpy.ok() and not stop.is_set() and not (until is not None and until(node)):
                executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except AbfError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            if on_exit is not None:
                code = on_exit(node) or code
            node.destroy_node()
        rclpy.try_shutdown()
    return code
