"""``vhmpc live``: serve every topic of the ROS graph on a Foxglove WebSocket while the flight goes on.

Runs a recorder node in this shell's ROS environment (``ROS_DOMAIN_ID`` and
discovery settings) and a ``foxglove-sdk`` WebSocket server; in the Foxglove app
choose "Open connection", "Foxglove WebSocket", ``ws://localhost:8765``. Stops at
Ctrl-C or after ``--duration``, printing the messages served per topic.
"""

from __future__ import annotations

import argparse
import sys

from vhmpc_ros.tools import cli_common


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc live``."""
    from vhmpc_ros.tools.live import DEFAULT_PORT

    p = cli_common.command_parser("live", __doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument(
        "--port",
        type=cli_common.int_in_range(0, 65535),
        default=DEFAULT_PORT,
        help=f"TCP port (default {DEFAULT_PORT}, Foxglove's; 0: a free one, printed)",
    )
    p.add_argument(
        "--duration",
        type=cli_common.nonnegative_float,
        metavar="S",
        help="stop after S seconds of wall time (default: at Ctrl-C or SIGTERM)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    """Serve until stopped; print the message count of each topic."""
    try:
        import foxglove  # noqa: F401 - a requirement of the pip path, perhaps not of a ROS install
    except ImportError:
        raise cli_common.CliError("needs the foxglove-sdk package: pip install foxglove-sdk") from None
    from vhmpc_ros.tools.live import serve_graph

    counts = serve_graph(args.host, args.port, args.duration, say=lambda line: print(line, flush=True))
    for topic, n in sorted(counts.items()):
        print(f"{n:8d}  {topic}")
    print(f"served {sum(counts.values())} messages on {len(counts)} topics")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc live``."""
    return cli_common.run_command("live", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
