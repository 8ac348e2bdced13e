"""``vhmpc record``: record every topic of the ROS graph to an MCAP file (nodes started by hand).

Runs a recorder node in this shell's ROS environment (``ROS_DOMAIN_ID`` and
discovery settings) until Ctrl-C or ``--duration``; topics that appear later are
picked up as they appear. Foxglove opens the file, ``ros2 bag info FILE`` and the
``rosbags`` library read it, ``vhmpc plot FILE`` draws the flight's figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vhmpc_ros.tools import cli_common


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc record``."""
    p = cli_common.command_parser("record", __doc__.splitlines()[0])
    p.add_argument("--out", metavar="FILE.mcap", required=True, help="MCAP file to write (overwritten)")
    p.add_argument(
        "--duration",
        type=cli_common.nonnegative_float,
        metavar="S",
        help="stop after S seconds of wall time (default: at Ctrl-C or SIGTERM)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    """Record until stopped; print the message count of each topic."""
    from vhmpc_ros.tools.record import record_graph

    out = Path(args.out)
    if out.suffix != ".mcap":
        raise cli_common.CliError(f"--out {out}: the record's file name must end in .mcap")
    counts = record_graph(out, args.duration)
    for topic, n in sorted(counts.items()):
        print(f"{n:8d}  {topic}")
    print(f"wrote {sum(counts.values())} messages on {len(counts)} topics to {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc record``."""
    return cli_common.run_command("record", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
