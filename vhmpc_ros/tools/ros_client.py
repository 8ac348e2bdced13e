"""A short-lived ROS client in this process: call a node's service from the command line.

What ``vhmpc lifecycle`` and ``vhmpc trigger`` share: a node in a context of its own
(this shell's ``ROS_DOMAIN_ID`` and discovery settings, no signal handlers), and a
call that waits, within a deadline, for the service to appear and for its answer.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any

SPIN_PERIOD_S = 0.05


class NoAnswer(ValueError):
    """The service did not appear, or did not answer, within the deadline."""


class ServiceClient:
    """A node that calls services, spinning only while it waits."""

    def __init__(self, node: Any, executor: Any, timeout_s: float) -> None:
        self.node, self.executor, self.timeout_s = node, executor, timeout_s

    def _wait(self, done: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + self.timeout_s
        while not done():
            if time.monotonic() >= deadline:
                raise NoAnswer(f"no {what} within {self.timeout_s:g} s (is the node running, same domain?)")
            self.executor.spin_once(timeout_sec=SPIN_PERIOD_S)

    def call(self, srv_type: Any, name: str, request: Any) -> Any:
        """Call service ``name`` of type ``srv_type`` with ``request``; return the response."""
        client = self.node.create_client(srv_type, name)
        try:
            self._wait(client.service_is_ready, f"service {client.srv_name}")
            future = client.call_async(request)
            self._wait(future.done, f"answer from {client.srv_name}")
            return future.result()
        finally:
            self.node.destroy_client(client)


@contextlib.contextmanager
def service_client(name: str, timeout_s: float) -> Iterator[ServiceClient]:
    """Yield a :class:`ServiceClient` on a node named ``name``; shut its context down after."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.context.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node(name, context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            yield ServiceClient(node, executor, timeout_s)
        finally:
            executor.shutdown()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
