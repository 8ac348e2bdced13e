"""``vhmpc demo``: the two-process ROS 2 flight of the thesis mission (what ``make demo`` runs).

Starts the ``plant`` and ``planner`` nodes as two processes in a ROS domain of
their own, publishes the mission on ``waypoints``, shows progress, stops both
nodes, prints a summary table and writes ``sim.json`` (the ``vhmpc sim``
fields plus the demo's own) and figures to ``--out``. Exit status 0 only when
every waypoint was passed and the final state captured.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim_plant.disturbances import PROFILES
from vhmpc_ros.core.json_values import json_safe
from vhmpc_ros.tools import cli_common


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc demo``."""
    p = cli_common.command_parser("demo", __doc__.splitlines()[0])
    clock = p.add_mutually_exclusive_group()
    clock.add_argument(
        "--realtime", dest="lockstep", action="store_false", help="integrate against the wall clock (default)"
    )
    clock.add_argument(
        "--lockstep",
        dest="lockstep",
        action="store_true",
        help="the plant steps only when the planner has answered (/clock, use_sim_time): reproducible",
    )
    p.set_defaults(lockstep=False)
    p.add_argument(
        "--disturbance",
        type=cli_common.nonnegative_float,
        metavar="W",
        help="bound W of ||w(t)|| (default: config)",
    )
    p.add_argument(
        "--profile",
        choices=PROFILES,
        help="disturbance profile (default: config; random when only W is given)",
    )
    p.add_argument(
        "--seed", type=cli_common.int_in_range(0, 2**31 - 1), help="disturbance seed (default: config)"
    )
    p.add_argument(
        "--timeout-s",
        type=cli_common.nonnegative_float,
        default=120.0,
        metavar="T",
        help="wall time allowed for the flight [s] (default 120)",
    )
    add_two_host_arguments(p)
    p.add_argument(
        "--vehicles",
        type=cli_common.int_in_range(1, 9),
        default=1,
        metavar="N",
        help="fly N plant/planner pairs in one domain, in namespaces /uav1../uavN, each the mission "
        "shifted 8 m in x from the last (default 1: one pair in the root namespace)",
    )
    p.add_argument(
        "--record",
        nargs="?",
        const="",
        metavar="FILE.mcap",
        help="record every topic of the flight to an MCAP file (default --out/flight.mcap); "
        "vhmpc plot draws the figures from it",
    )
    cli_common.add_config_argument(p)
    cli_common.add_mission_arguments(p)
    cli_common.add_out_argument(p, "demo")
    return p


def add_two_host_arguments(p: argparse.ArgumentParser) -> None:
    """Add ``--two-hosts`` and the emulated link's delay, loss and seed."""
    p.add_argument(
        "--two-hosts",
        action="store_true",
        help="plant and planner in two network namespaces joined by an emulated link (root)",
    )
    p.add_argument(
        "--link-delay-ms", type=cli_common.nonnegative_float, default=0.0, metavar="D",
        help="one-way delay of the link, each direction [ms] (default 0)",
    )  # fmt: skip
    p.add_argument(
        "--link-loss", type=cli_common.nonnegative_float, default=0.0, metavar="P",
        help="fraction of frames the link drops, each direction, in [0, 1) (default 0)",
    )  # fmt: skip
    p.add_argument(
        "--link-seed", type=cli_common.int_in_range(0, 2**31 - 1), default=0, help="seed of the link's losses"
    )


def fly(options: Any, cfg: Any, out: Path, args: argparse.Namespace) -> tuple[Any, dict[str, Any] | None]:
    """Fly the demo, on two hosts when asked (the link is torn down whatever happens); return the record
    and the link's counts (None on one host)."""
    from vhmpc_ros.tools.demo import run_demo

    if not args.two_hosts:
        return run_demo(options, cfg, out), None
    from vhmpc_ros.tools.netlink import LinkSpec, TwoHosts

    spec = LinkSpec(args.link_delay_ms * 1e-3, args.link_loss, args.link_seed)
    print(
        f"vhmpc demo: two hosts, link one-way delay {args.link_delay_ms:g} ms, loss "
        f"{100 * args.link_loss:g} % each way (seed {args.link_seed})"
    )
    with TwoHosts(spec) as hosts:
        try:
            record = run_demo(dataclasses.replace(options, hosts=hosts), cfg, out)
        finally:
            hosts.close()  # the link's final counts
            link = hosts.stats()
            print(link_text(link))
    return record, link


def link_text(link: dict[str, Any]) -> str:
    """Return one line of the link's frame counts."""
    dirs = "; ".join(
        f"{name} {c['forwarded']} forwarded, {c['dropped']} dropped"
        for name, c in link.get("directions", {}).items()
    )
    return f"link: {link.get('forwarded', 0)} frames forwarded, {link.get('dropped', 0)} dropped ({dirs})"


def format_summary(summary: dict[str, Any]) -> str:
    """Return the summary table: per target pass time and closest approach, then the totals."""
    targets = [*summary["waypoints"], summary["final"]]
    lines = [f"{'target':>8} {'position [m]':>22} {'passed':>7} {'time [s]':>9} {'closest [m]':>12}"]
    for k, rec in enumerate(targets):
        name = "final" if k == len(targets) - 1 else str(k + 1)
        pos = "(" + ", ".join(f"{v:g}" for v in rec["position_m"]) + ")"
        when = "-" if rec["time_s"] is None else f"{rec['time_s']:.2f}"
        closest = "-" if rec["min_distance_m"] is None else f"{rec['min_distance_m']:.3f}"
        lines.append(f"{name:>8} {pos:>22} {'yes' if rec['passed'] else 'NO':>7} {when:>9} {closest:>12}")
    flight = summary["flight_time_s"]
    lines += [
        f"mission {'succeeded' if summary['success'] else 'FAILED'} ({summary['clock_mode']} clock): "
        f"flight time {'-' if flight is None else f'{flight:.2f}'} s, "
        f"final error {summary['final_error_m']:.3f} m, final speed {summary['final_speed_mps']:.3f} m/s",
        f"{cli_common.solve_text(summary)}; deadline misses {summary['deadline_misses']}, "
        f"fallbacks {summary['fallbacks']}, solver failures {summary['solver_failures']}",
        f"max ||w|| {summary['max_disturbance_norm']:.3f}, setpoint losses at the plant "
        f"{summary['plant_setpoint_losses']}, node exit codes {summary['exit_codes']}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Fly the demo described by parsed arguments; return the exit status."""
    from vhmpc_ros.tools import sim_figures
    from vhmpc_ros.tools.demo import DemoError, DemoOptions
    from vhmpc_ros.tools.netlink import LinkError

    cfg = cli_common.load_config_arg(args.config)
    start_m = np.asarray(cfg.plant.initial_position_m)
    mission = cli_common.mission_from_args(cfg.mission, args.waypoints, args.final, start_m=start_m)
    cfg = dataclasses.replace(cfg, mission=mission)  # the mission the demo publishes
    out = cli_common.output_dir(args.out, "demo")
    record_path = None
    if args.record is not None:
        record_path = (Path(args.record) if args.record else out / "flight.mcap").resolve()
        if record_path.suffix != ".mcap":
            raise cli_common.CliError(f"--record {args.record}: the record's file name must end in .mcap")
    options = DemoOptions(
        lockstep=args.lockstep,
        disturbance_bound=args.disturbance,
        profile=args.profile,
        seed=args.seed,
        config_path=Path(args.config).resolve() if args.config else None,
        timeout_s=args.timeout_s,
        record_path=record_path,
    )
    if not 0 <= args.link_loss < 1:
        raise cli_common.CliError(f"--link-loss must be in [0, 1), got {args.link_loss:g}")
    if (args.link_delay_ms or args.link_loss) and not args.two_hosts:
        raise cli_common.CliError("--link-delay-ms and --link-loss need --two-hosts")
    if args.vehicles > 1:
        if args.two_hosts:
            raise cli_common.CliError("--vehicles and --two-hosts do not go together")
        return run_vehicles(options, cfg, out, args.vehicles, record_path)
    try:
        record, link = fly(options, cfg, out, args)
    except (DemoError, LinkError) as exc:
        print(f"vhmpc demo: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vhmpc demo: interrupted; both nodes stopped", file=sys.stderr)
        return 130
    summary = record.result.summary()
    summary.update(record.extra)
    summary["success"] = record.success
    if link is not None:
        summary["link"] = link
    figures = sim_figures.write_all(record.result, cfg.mpc.waypoint_tolerance_m, out)  # as vhmpc sim's
    summary["figures"] = [f.name for f in figures]
    summary = json_safe(summary)
    path = cli_common.write_json(out / "sim.json", summary)
    print(format_summary(summary))
    print(f"wrote {path}, {len(figures)} figures and the nodes' logs (planner.log, plant.log) to {out}")
    if record_path is not None:
        print(f"recorded the flight to {record_path} (vhmpc plot {record_path} draws these figures from it)")
    return 0 if record.success else 1


def run_vehicles(options: Any, cfg: Any, out: Path, n: int, record_path: Path | None) -> int:
    """Fly n vehicles; write each one's sim.json and figures to out/uav<i>/, and fleet.json."""
    from vhmpc_ros.tools import sim_figures
    from vhmpc_ros.tools.demo import DemoError
    from vhmpc_ros.tools.fleet import run_fleet

    try:
        fleet = run_fleet(options, cfg, n, out)
    except DemoError as exc:
        print(f"vhmpc demo: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("vhmpc demo: interrupted; every node stopped", file=sys.stderr)
        return 130
    rows = []
    for ns, record in fleet.records.items():
        summary = record.result.summary()
        summary.update(record.extra)
        summary["success"] = record.success
        figures = sim_figures.write_all(record.result, cfg.mpc.waypoint_tolerance_m, out / ns)
        summary["figures"] = [f.name for f in figures]
        summary = json_safe(summary)
        cli_common.write_json(out / ns / "sim.json", summary)
        print(f"---- /{ns} (mission shifted by {summary['offset_m']} m)")
        print(format_summary(summary))
        keys = ("namespace", "success", "flight_time_s", "final_error_m", "deadline_misses", "exit_codes")
        rows.append({k: summary[k] for k in keys})
    path = cli_common.write_json(out / "fleet.json", {"vehicles": rows, "success": fleet.success})
    ok = sum(r["success"] for r in rows)
    print(
        f"{ok} of {n} vehicles succeeded; wrote {path} and each vehicle's sim.json and figures to {out}/uav*/"
    )
    if record_path is not None:
        print(f"recorded every vehicle to {record_path} (vhmpc plot {record_path} --namespace uav1)")
    return 0 if fleet.success else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``vhmpc demo``."""
    return cli_common.run_command("demo", lambda rest: run(build_parser().parse_args(rest)), argv)


if __name__ == "__main__":
    sys.exit(main())
