"""``vhmpc trigger``: call a ``std_srvs/Trigger`` service, e.g. the planner's hold, resume, cancel.

``vhmpc trigger /planner/hold`` does what ``ros2 service call /planner/hold
std_srvs/srv/Trigger`` does, without ros2cli: it prints the answer's ``success``
and ``message``. Runs in this shell's ROS environment. Exit status 0 when the
service answered success, 1 when it answered failure (the message says why), 2 on
bad arguments or when the service did not appear in time.
"""

from __future__ import annotations

import argparse
import sys

from vhmpc_ros.tools import cli_common


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc trigger``."""
    p = cli_common.command_parser("trigger", __doc__.splitlines()[0])
    p.add_argument("service", metavar="SERVICE", help="the service's full name, e.g. /planner/hold")
    p.add_argument(
        "--timeout-s",
        type=cli_common.positive_float,
        default=30.0,
        metavar="S",
        help="wall time to wait for the service and its answer (default 30)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    """Call the service; print its answer."""
    from std_srvs.srv import Trigger

    from vhmpc_ros.tools.ros_client import service_client

    name = "/" + args.service.strip("/")
    with service_client("vhmpc_trigger", args.timeout_s) as client:
        answer = client.call(Trigger, name, Trigger.Request())
    print(f"success: {str(answer.success).lower()}, message: {answer.message!r}")
    return 0 if answer.success else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc trigger``."""
    return cli_common.run_command("trigger", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
