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

from vhmpc_ros.tools import cli_common

TRANSITIONS = ("configure", "activate", "deactivate", "cleanup", "shutdown")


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


def run(args: argparse.Namespace) -> int:
    """Print the node's state, or request a transition and print the state reached."""
    if (args.verb == "set") != (args.transition is not None):
        raise cli_common.CliError("set takes a transition (get takes none)")
    name = "/" + args.node.strip("/")
    from lifecycle_msgs.srv import ChangeState, GetState

    from vhmpc_ros.tools.ros_client import service_client

    with service_client("vhmpc_lifecycle", args.timeout_s) as client:
        success = True
        if args.verb == "set":
            request = ChangeState.Request()
            request.transition.label = args.transition
            success = client.call(ChangeState, f"{name}/change_state", request).success
            print("Transitioning successful" if success else f"Transition {args.transition} refused")
        if args.transition != "shutdown":  # a finalized planner exits: nothing left to ask
            state = client.call(GetState, f"{name}/get_state", GetState.Request()).current_state
            print(f"{state.label} [{state.id}]")
    return 0 if success else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc lifecycle``."""
    return cli_common.run_command("lifecycle", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
