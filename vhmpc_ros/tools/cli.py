"""The ``vhmpc`` command line: plan, sim, demo, bench, bounds, experiments, montecarlo, record, plot, ...

Each sub-command lives in ``vhmpc_ros.tools.commands.<name>`` (``COMMANDS`` lists them).
"""

from __future__ import annotations

import argparse
import sys

from vhmpc_ros.ros.exit_guard import bound_exit

COMMANDS = {
    "plan": "offline optimal trajectory through the waypoints (thesis Chapter 3)",
    "sim": "in-process closed-loop VH-MPC simulation, no ROS (Chapter 4)",
    "demo": "the two-process ROS 2 flight of the thesis mission",
    "bench": "the solve-time benchmark against the baselines",
    "bounds": "Theorem 1-2 constants and bounds for our model",
    "experiments": "the comparative experiments of Section 4.3",
    "montecarlo": "a seeded campaign of closed-loop flights: random missions, mismatch, disturbances",
    "record": "record every topic of a ROS flight to an MCAP file",
    "plot": "the flight figures of an MCAP record",
    "lifecycle": "get or set a managed node's lifecycle state (ros2 lifecycle without ros2cli)",
    "trigger": "call a std_srvs/Trigger service, e.g. /planner/hold (ros2 service call without ros2cli)",
    "live": "serve every topic on a Foxglove WebSocket (a live view in the Foxglove app)",
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a sub-command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="vhmpc", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, text in COMMANDS.items():
        sub.add_parser(name, help=text, add_help=False)
    if not argv or argv[0] not in COMMANDS:
        parser.print_help(sys.stderr if argv else sys.stdout)
        return 2 if argv else 0
    name, rest = argv[0], argv[1:]
    import importlib

    try:
        module = importlib.import_module(f"vhmpc_ros.tools.commands.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"vhmpc_ros.tools.commands.{name}":
            print(f"vhmpc {name}: not built yet", file=sys.stderr)
            return 2
        raise
    return int(module.main(rest) or 0)


def entry() -> int:
    """Console-script entry: ``main()``, then an exit bounded by :func:`bound_exit` (finalization)."""
    return bound_exit(main())


if __name__ == "__main__":
    sys.exit(entry())
