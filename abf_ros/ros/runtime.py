"""Shared entry-point plumbing: network first, then rclpy, then a clean shutdown whatever happens.

Follows ros2/examples (jazzy): main() catches KeyboardInterrupt and ExternalShutdownException, then
destroy_node() and rclpy.try_shutdown(). Signals are ours, not rclpy's (``abf_ros.interrupt``): Ctrl-C or SIGTERM
at any moment ends the node within a spin period, with exit code 130 or 143. Sim time is a launch choice: no node
is forced onto ``use_sim_time`` (the field node takes its clock from its ``time_source`` parameter).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence

from abf_ros import interrupt
from abf_ros.cli import Parser, fail
from abf_ros.errors import AbfError
from abf_ros.params import Param, add_arguments, overrides_from_args, ros_arg_overrides
from abf_ros.ros.network import configure_network, parse_domain
from abf_ros.ros.params import own_args

#: A node's last messages must reach their readers before its writers go: at exit, reliable publishers wait up
#: to this long in all (wall clock) for every reader's acknowledgement. Without it a recorder on a loaded machine
#: lost a run's last 13 poses and its final episode event (the simulator had exited first); with 1 s, 122.
FLUSH_S = 10.0
#: The same wait when a signal stops the node: a stop must stay within about a second.
FLUSH_INTERRUPTED_S = 0.5
#: A draining node (the recorder) takes what is still in its queues until this long passes with nothing new...
DRAIN_QUIET_S = 0.2
#: ... or this long in all.
DRAIN_MAX_S = 2.0


def flush_publishers(node, timeout_s: float = FLUSH_S) -> bool:
    """Wait, at most ``timeout_s`` in all, until every reader acknowledged what ``node`` published (reliable
    publishers; best-effort ones return at once); False if some did not."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    acked = True
    for pub in list(node.publishers):
        left_ns = max(0, int((deadline - time.monotonic()) * 1e9))
        acked = pub.wait_for_all_acked(Duration(nanoseconds=left_ns)) and acked
    return acked


def drain(executor, progress: Callable[[], int], quiet_s: float = DRAIN_QUIET_S,
          max_s: float = DRAIN_MAX_S) -> None:
    """Spin until ``progress()`` (a count of messages handled) stays put for ``quiet_s``, at most ``max_s``."""
    start = quiet_since = time.monotonic()
    seen = progress()
    while (now := time.monotonic()) - quiet_since < quiet_s and now - start < max_s:
        executor.spin_once(timeout_sec=0.02)
        if (n := progress()) != seen:
            seen, quiet_since = n, time.monotonic()


def node_parser(prog: str, description: str, params: Sequence[Param]) -> argparse.ArgumentParser:
    parser = Parser(
        prog=prog, description=description,
        epilog="Every flag is also a ROS parameter (--sde.swim-speed 0.3 is --ros-args -p sde.swim_speed:=0.3, "
               "and sde: {swim_speed: 0.3} under ros__parameters in a --params-file). Discovery stays on "
               "localhost; ROS_DOMAIN_ID or --domain-id picks the domain.")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS domain id (default: $ROS_DOMAIN_ID or 42)")
    add_arguments(parser, params)
    return parser


def parameter_overrides(values: dict[str, object]) -> list:
    from rclpy.parameter import Parameter

    return [Parameter(k, value=v) for k, v in values.items()]


def init_context(context=None, **kwargs) -> None:
    """rclpy.init without rclpy's own signal handlers: ours (``abf_ros.interrupt``) decide what a signal does."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO, **kwargs)


def run_node(prog: str, node_name: str, description: str, params: Sequence[Param],
             make_node: Callable[[list], object], argv: Sequence[str] | None = None,
             until: Callable[[object], bool] | None = None, on_exit: Callable[[object], int] | None = None,
             progress: Callable[[object], int] | None = None) -> int:
    """Parse flags, init rclpy on loopback, spin the node (until ``until(node)`` if given), shut down cleanly.

    Flags win over ``--ros-args`` values, which are checked against ``params`` before rclpy reads them. At the
    end, a node with ``progress`` (its count of messages handled) first takes what is left in its queues
    (``drain``); every node then waits for its readers to acknowledge its last messages (``flush_publishers``)."""
    interrupt.install()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = node_parser(prog, description, params)
    try:
        from_ros, ros_args = ros_arg_overrides(argv, {node_name: params})  # first: one line for a bad file
        ours = own_args(argv)
    except AbfError as e:
        fail(prog, e)
    args = parser.parse_args(ours)
    try:
        overrides = {**from_ros, **overrides_from_args(args, params)}
        configure_network(None if args.domain_id is None else parse_domain(args.domain_id, "--domain-id"))
    except AbfError as e:
        fail(prog, e)
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    node = None
    code = 0
    try:
        init_context(args=["prog", *ros_args])
        node = make_node(parameter_overrides(overrides))
        executor = EventsExecutor()  # single-threaded use only, which this loop is; ~2x lower latency
        executor.add_node(node)
        with interrupt.deferred() as stop:  # SIGTERM shuts down like Ctrl-C: recordings closed, nodes destroyed
            while rclpy.ok() and not stop.is_set() and not (until is not None and until(node)):
                executor.spin_once(timeout_sec=0.1)
            if progress is not None and rclpy.ok():
                drain(executor, lambda: progress(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except AbfError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            if on_exit is not None:
                code = on_exit(node) or code
            if rclpy.ok() and not flush_publishers(node, FLUSH_INTERRUPTED_S if interrupt.requested() else FLUSH_S):
                print(f"{prog}: warning: a reader had not acknowledged this node's last messages when it left "
                      "(it may lack them)", file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    return interrupt.exit_code() if interrupt.requested() else code
