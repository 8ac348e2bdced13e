"""``vhmpc plot``: the figures and summary of a flight from its MCAP record (``vhmpc demo --record``).

Reads the vehicle's odometry, setpoints, waypoints and the planner's
diagnostics from the record, judges the flight as ``vhmpc demo`` does live and
writes the same figures and a ``sim.json`` with the same fields to ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vhmpc_ros.tools import cli_common


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc plot``."""
    p = cli_common.command_parser("plot", __doc__.splitlines()[0])
    p.add_argument("record", metavar="FILE.mcap", help="a record of vhmpc demo --record or vhmpc record")
    p.add_argument(
        "--namespace",
        default="",
        metavar="NS",
        help="the vehicle's namespace, e.g. uav2 (default: the root namespace)",
    )
    cli_common.add_config_argument(p)
    cli_common.add_out_argument(p, "plot")
    return p


def run(args: argparse.Namespace) -> int:
    """Draw the figures of a recorded flight; return the exit status."""
    from vhmpc_ros.core.json_values import json_safe
    from vhmpc_ros.tools import sim_figures
    from vhmpc_ros.tools.demo import flight_result
    from vhmpc_ros.tools.record import recorded_flight

    cfg = cli_common.load_config_arg(args.config)
    path = Path(args.record)
    if not path.is_file():
        raise cli_common.CliError(f"{path}: no such file")
    flight = recorded_flight(path, args.namespace)
    mission = flight.mission if flight.mission is not None else cfg.mission
    result, fields = flight_result(flight.log, cfg, mission, flight.t0_s, wall_s=0.0)
    out = cli_common.output_dir(args.out, "plot")
    summary = result.summary()
    summary.update(fields)
    summary["record"] = str(path)
    summary["namespace"] = args.namespace
    summary["topic_counts"] = flight.counts
    figures = sim_figures.write_all(result, cfg.mpc.waypoint_tolerance_m, out)
    summary["figures"] = [f.name for f in figures]
    written = cli_common.write_json(out / "sim.json", json_safe(summary))
    status = "succeeded" if summary["success"] else "FAILED"
    print(f"{path}: {sum(flight.counts.values())} messages on {len(flight.counts)} topics; mission {status}")
    print(f"wrote {written} and {len(figures)} figures to {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc plot``."""
    return cli_common.run_command("plot", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
