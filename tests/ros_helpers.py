"""Helpers for tests that run nodes in this process: one rclpy context and executor per test."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import rclpy
from rclpy.executors import SingleThreadedExecutor


class RosHarness:
    """A private context (own domain), an executor, and helpers to spin until something happens."""

    def __init__(self, domain_id: int | None = None) -> None:
        from rclpy.signals import SignalHandlerOptions

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id if domain_id is not None else int(
            os.environ["ROS_DOMAIN_ID"]), signal_handler_options=SignalHandlerOptions.NO)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, done: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if done():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return done()

    def close(self) -> None:
        self.executor.shutdown()
        for n in reversed(self.nodes):
            n.destroy_node()
        self.context.try_shutdown()
