"""``vhmpc lifecycle``: read or change a managed node's lifecycle state (``ros2 lifecycle`` without ros2cli).

``vhmpc lifecycle get /planner`` prints the state as ``ros2 lifecycle get`` does
(``inactive [2]``); ``vhmpc lifecycle set /planner configure`` requests a
transition through ``lifecycle_msgs/srv/ChangeState`` and prints the state it
reached. Runs in this shell's ROS environment (``ROS_DOMAIN_ID`` and discovery
settings). Exit status 0 on success, 1 when the node refused the transition,
2 on bad arguments or when the node's services did not appear in time.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from vhmpc_ros.tools import cli_common

TRANSITIONS = ("configure", "activate", "deactivate", "cleanup", "shutdown")
SPIN_PERIOD_S = 0.05


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc lifecycle``."""
    p = cli_common.command_parser("lifecycle", __doc__.splitlines()[0])
    p.add_argument("verb", choices=("get", "set"), help="get: print the state; set: request a transition")
    p.add_argument("node", metavar="NODE", help="the node's full name, e.g. /planner or /uav1/planner")
    p.add_argument("transition", nargs="?", choices=TRANSITIONS, help="with set: the transition")
    p.add_argument(
        "--timeout-s",
        type=cli_common.positive_float,
        default=30.0,
        metavar="S",
        help="wall time to wait for the node's services and each answer (default 30)",
    )
    return p


def _wait(node_executor: Any, done: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() >= deadline:
            raise cli_common.CliError(f"no {what} within {timeout_s:g} s (is the node running, same domain?)")
        node_executor.spin_once(timeout_sec=SPIN_PERIOD_S)


def run(args: argparse.Namespace) -> int:
    """Print the node's state, or request a transition and print the state reached."""
    if (args.verb == "set") != (args.transition is not None):
        raise cli_common.CliError("set takes a transition (get takes none)")
    name = "/" + args.node.strip("/")
    import rclpy
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    context = rclpy.context.Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("vhmpc_lifecycle", context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        get = node.create_client(GetState, f"{name}/get_state")
        change = node.create_client(ChangeState, f"{name}/change_state")

        def call(client: Any, request: Any, what: str) -> Any:
            _wait(executor, client.service_is_ready, args.timeout_s, f"service {client.srv_name}")
            future = client.call_async(request)
            _wait(executor, future.done, args.timeout_s, f"answer from {what}")
            return future.result()

        success = True
        if args.verb == "set":
            request = ChangeState.Request()
            request.transition.label = args.transition
            success = call(change, request, f"{name}/change_state").success
            print("Transitioning successful" if success else f"Transition {args.transition} refused")
        if args.transition != "shutdown":  # a finalized planner exits: nothing left to ask
            state = call(get, GetState.Request(), f"{name}/get_state").current_state
            print(f"{state.label} [{state.id}]")
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    return 0 if success else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc lifecycle``."""
    return cli_common.run_command("lifecycle", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
