"""``vhmpc plan``: the offline optimal trajectory through the waypoints (thesis Chapter 3).

Solves the multi-phase LGL problem once from rest at the origin, verifies it,
prints a summary and writes ``plan.json``, ``report.md`` (the Hamiltonian checks
docs/theory.md quotes) and the figures of thesis Fig. 3.1-3.6 (with the costates)
to ``--out``. Exit status: 0 when the solve is optimal, 1 when the solver
returned anything else (plan.json says what), 2 on bad input.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.planning import (
    DEFAULT_INTERVAL_NODES,
    DEFAULT_PLAN_NODES,
    NODES_RANGE,
    TILT_ARC_TOL_RAD,
    PlanResult,
    plan_mission,
)
from vhmpc_ros.tools.cli_common import (
    ProgressDisplay,
    add_config_argument,
    add_mission_arguments,
    add_out_argument,
    command_parser,
    int_in_range,
    load_config_arg,
    mission_from_args,
    nonnegative_float,
    output_dir,
    run_command,
    write_json,
)
from vhmpc_ros.tools.commands.bounds import argv_for_report
from vhmpc_ros.tools.plotting import write_plan_figures

COMMAND = "plan"


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``vhmpc plan``."""
    parser = command_parser(COMMAND, "Offline optimal trajectory through the waypoints (thesis Chapter 3).")
    add_config_argument(parser)
    add_mission_arguments(parser)
    parser.add_argument(
        "--nodes",
        type=int_in_range(*NODES_RANGE),
        default=DEFAULT_PLAN_NODES,
        metavar="N",
        help=f"polynomial degree per phase, N+1 LGL nodes (default {DEFAULT_PLAN_NODES})",
    )
    parser.add_argument(
        "--gamma", type=nonnegative_float, metavar="G", help="weight of ||u|| in the cost (default: config)"
    )
    parser.add_argument(
        "--torque-regularization",
        type=nonnegative_float,
        metavar="R",
        help="weight of the convex torque term (default: config mpc.torque_regularization; 0 = thesis cost)",
    )
    parser.add_argument(
        "--switch-knots",
        action="store_true",
        help="refine the plan at its thrust switches: a knot at each switch, the thrust held at its bound "
        "between them, the switching times free (docs/theory.md)",
    )
    parser.add_argument(
        "--interval-nodes",
        type=int_in_range(*NODES_RANGE),
        default=DEFAULT_INTERVAL_NODES,
        metavar="M",
        help=f"with --switch-knots: polynomial degree of each interval (default {DEFAULT_INTERVAL_NODES})",
    )
    parser.add_argument(
        "--tilt-arc-tol",
        type=nonnegative_float,
        default=TILT_ARC_TOL_RAD,
        metavar="RAD",
        help="the costate fit re-estimates the tilt bound's multiplier at the nodes within this of the bound "
        f"(default {TILT_ARC_TOL_RAD:g} rad; docs/theory.md)",
    )
    add_out_argument(parser, COMMAND)
    parser.add_argument("--no-figures", action="store_true", help="write plan.json only")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``vhmpc plan``; return the exit status."""
    return run_command(COMMAND, _run, argv)


def _run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    cfg = load_config_arg(args.config)
    mission = mission_from_args(cfg.mission, args.waypoints, args.final)
    out = output_dir(args.out, COMMAND)
    with ProgressDisplay(f"vhmpc {COMMAND}", enabled=not args.quiet) as progress:
        result = plan_mission(
            cfg,
            mission,
            nodes=args.nodes,
            gamma=args.gamma,
            torque_regularization=args.torque_regularization,
            progress=progress,
            switch_knots=args.switch_knots,
            interval_nodes=args.interval_nodes,
            tilt_arc_tol_rad=args.tilt_arc_tol,
        )
        figures: dict[str, Path] = {}
        if result.trajectory is not None and not args.no_figures:
            progress.stage("figures")
            figures = write_plan_figures(
                result.trajectory,
                result.hamiltonian,
                mission.waypoints_m,
                mission.final_position_m,
                out,
                tolerance_m=cfg.mpc.waypoint_tolerance_m,
                input_bounds=cfg.limits.input_bounds(),
                tilt_max_rad=cfg.limits.tilt_max_rad,
                costates=result.costates,
            )
    summary = result.summary()
    summary["figures"] = sorted(p.name for p in figures.values())
    path = write_json(out / "plan.json", summary)
    command = " ".join(["vhmpc", COMMAND, *(a for a in argv_for_report(argv) if a != "--no-figures")])
    (out / "report.md").write_text(report_markdown(summary, command))
    print(format_summary(result, summary, path))
    return 0 if result.status is SolveStatus.OPTIMAL else 1


def format_summary(result: PlanResult, summary: dict[str, Any], path: Path) -> str:
    """Return the human-readable summary printed after a plan."""

    def nums(values: list[float | None], fmt: str) -> str:
        return " ".join("nan" if v is None else format(v, fmt) for v in values)

    k = len(summary["phase_open_loop_errors_m"])
    lines = [
        f"vhmpc {COMMAND}: {summary['status']} ({result.solver_status}), "
        f"{k} phases x N={summary['nodes_per_phase']}, gamma={summary['gamma']:g}, "
        f"torque regularization={summary['torque_regularization']:g}",
    ]
    if result.trajectory is not None:
        wp = [v for v in summary["waypoint_errors_m"] if v is not None]
        lines += [
            f"  total time {summary['total_time_s']:.4f} s; "
            f"phases [s]: {nums(summary['phase_durations_s'], '.4f')}",
            f"  solve {summary['solve_time_s']:.2f} s, {summary['iterations']} iterations, "
            f"cost {summary['cost']:.5f}",
            f"  waypoint error max {max(wp, default=0.0):.1e} m, final state error "
            f"{summary['final_state_error']:.1e}, collocation residual {summary['constraint_violation']:.1e}",
            f"  open-loop position error per phase [m]: {nums(summary['phase_open_loop_errors_m'], '.1e')}",
            f"    with u*(t) saturated to its bounds [m]: "
            f"{nums(summary['phase_open_loop_errors_saturated_m'], '.1e')} "
            f"(u*(t) overshoot between nodes: {nums(summary['input_bound_overshoot'], '.2g')})",
            f"  Hamiltonian per phase: sum w H / sum w {nums(summary['hamiltonian_weighted_mean'], '.1e')}; "
            f"spread over the interior nodes {nums(summary['hamiltonian_rel_spread'], '.2f')}, "
            f"max |H| there {nums(summary['hamiltonian_interior_max_abs'], '.3f')}",
        ]
    figures = f" and {len(summary['figures'])} figures" if summary["figures"] else ""
    lines.append(f"  wrote {path}{figures}")
    return "\n".join(lines)


ESTIMATORS = (
    ("raw", "raw -nu/w"),
    ("raw_smoothed", "raw, PSOPT's 1/4-1/2-1/4 average"),
    ("fitted", "fitted (reported)"),
    ("fitted_smoothed", "fitted, then averaged"),
    ("fitted_kkt_bounds", "fitted, the KKT's tilt-bound multipliers kept"),
    ("fitted_end_weight_0.1", "fitted, end equations weighted x0.1"),
    ("fitted_end_weight_10", "fitted, end equations weighted x10"),
)
WEIGHTED_MEAN_CHECK = 1e-8  # |sum w H / sum w| below this: the duration stationarity holds


def report_markdown(summary: dict[str, Any], command: str) -> str:
    """Return report.md: the Hamiltonian per phase for each costate estimator and its level per thrust arc."""

    def nums(values: list[float | None], fmt: str = ".3g") -> str:
        return " ".join("nan" if v is None else format(v, fmt) for v in values)

    lines = [
        "# vhmpc plan: the Hamiltonian of the offline plan",
        "",
        f"Command: `{command}`; {len(summary['phase_durations_s'])} phases x N = "
        f"{summary['nodes_per_phase']}, "
        f"gamma = {summary['gamma']:g}, torque regularization = {summary['torque_regularization']:g}; "
        f"status {summary['status']}.",
        "",
    ]
    means = summary["hamiltonian_weighted_mean"]
    if not means or any(v is None for v in means):
        return "\n".join([*lines, "No Hamiltonian: the solve returned no multipliers.", ""])
    knotted = bool(summary["switch_knots"])
    if knotted:
        means = summary["hamiltonian_weighted_mean_intervals"]
        lines += [*_mesh_lines(summary), ""]
    per = "interval" if knotted else "phase"
    at_bound = summary.get("interval_duration_at_bound") if knotted else None
    at_bound = at_bound if at_bound and len(at_bound) == len(means) else [0] * len(means)
    free = [abs(v) for v, b in zip(means, at_bound) if b == 0]
    worst = max(free, default=0.0)
    lines += [
        f"Primary check, sum w H / sum w per {per} (raw multipliers): |value| < {WEIGHTED_MEAN_CHECK:g} in "
        f"every {per}{' off its duration bounds' if any(at_bound) else ''}: {worst < WEIGHTED_MEAN_CHECK} "
        f"(largest {worst:.2g}).",
        "",
    ]
    bounded = [(k, v, b) for k, (v, b) in enumerate(zip(means, at_bound)) if b != 0]
    if bounded:
        rows = "; ".join(
            f"{per} {k + 1} at its {'lower' if b < 0 else 'upper'} bound, {v:+.3g}" for k, v, b in bounded
        )
        signs = all(v * -b >= 0 for _, v, b in bounded)
        lines += [
            "On a duration bound the stationarity has the bound's multiplier: sum w H >= 0 at the lower "
            f"bound (shorter would be cheaper), <= 0 at the upper: {rows}; of that sign: {signs}.",
            "",
        ]
    lines += [
        f"Spread = (max - min) / max(|mean|, 1); {summary['hamiltonian_spread_nodes']}.",
        "",
        "| estimator | spread, interior nodes | spread, all nodes | max abs H, interior |",
        "|---|---|---|---|",
    ]
    comparison = summary["hamiltonian_estimator_comparison"]
    for key, name in ESTIMATORS:
        row = comparison[key]
        lines.append(
            f"| {name} | {nums(row['interior_rel_spread'])} | {nums(row['all_nodes_rel_spread'])} | "
            f"{nums(row['interior_max_abs'])} |"
        )
    lines += [
        "",
        f"Each phase's polynomials integrated open loop from its first node, position error at its end [m]: "
        f"{nums(summary['phase_open_loop_errors_m'], '.2g')}; largest excess of u*(t) over its bounds "
        f"between the nodes (thrust, torques) [N, N m]: {nums(summary['input_bound_overshoot'], '.2g')}.",
        "",
    ]
    jumps = {key: comparison[key]["knot_jump_max"] for key in ("fitted", "fitted_kkt_bounds")}
    if any(v is not None for v in jumps["fitted"]):
        lines += [
            "Largest jump of a costate that is continuous at a knot (imposed by least squares), per phase, "
            f"over the knots that end its intervals: {nums(jumps['fitted'])} (reported); "
            f"{nums(jumps['fitted_kkt_bounds'])} (the KKT's tilt-bound multipliers kept).",
            "",
        ]
    tilt = summary.get("tilt_bound_multiplier") or {}
    if tilt.get("entries"):
        alt = [
            (k, a, b)
            for k, (a, b) in enumerate(zip(tilt["alternation"], tilt["kkt_alternation"]))
            if a is not None
        ]
        per = "; ".join(f"{k + 1}: {a:.3g} against {b:.3g}" for k, a, b in alt) or "none"
        lines += [
            f"Tilt bound's multiplier density, re-estimated by the fit at {tilt['entries']} (node, angle) "
            f"pairs within {tilt['tolerance_rad']:g} rad of the bound (of the bound's sign by construction), "
            f"largest |density| {tilt['largest']:.3g}. Its node-to-node alternation, max |d_i - (d_i-1 + "
            f"d_i+1)/2| over three interior nodes on the bound, re-estimated against the KKT's, per "
            f"{'interval' if knotted else 'phase'}: {per}.",
            "",
        ]
    lines += _switching_lines(summary) if knotted else _arc_lines(summary)
    return "\n".join([*lines, ""])


def _arc_lines(summary: dict[str, Any]) -> list[str]:
    """Return the report's table of H's level on each thrust arc, per phase."""
    lines = [
        "H of the fitted costates on each run of nodes with the thrust at a bound (nodes between the "
        "bounds are where the thrust switches):",
        "",
        "| phase | nodes | thrust | mean H | max abs deviation from the mean |",
        "|---|---|---|---|---|",
    ]
    arcs_by_phase: dict[int, list[dict[str, Any]]] = {}
    for arcs in summary["hamiltonian_thrust_arcs"]:
        for a in arcs:
            arcs_by_phase.setdefault(a["phase"], []).append(a)
    for k, arcs in sorted(arcs_by_phase.items()):
        for a in arcs:
            side = "max" if a["at_upper"] else "min"
            mean, dev = a["mean"], a["max_deviation"]
            lines.append(f"| {k + 1} | {a['first']}-{a['last']} | {side} | {mean:.3g} | {dev:.3g} |")
    levels = [[a["mean"] for a in arcs] for _, arcs in sorted(arcs_by_phase.items())]
    steps = " ".join(format(max(m) - min(m) if len(m) > 1 else 0.0, ".3g") for m in levels)
    return [*lines, "", f"Largest difference between two arcs' mean H, per phase: {steps}."]


def _switching_lines(summary: dict[str, Any]) -> list[str]:
    """Return the report's table of the held intervals: H and the minimum principle's sign check."""
    lines = [
        "Per interval with the thrust held at a bound (S = dH/dFz, the switching function of the fitted "
        "costates: <= 0 at max, >= 0 at min by the minimum principle; 'S, wrong sign' is by how much it "
        "is not):",
        "",
        "| phase | interval | thrust held | duration [s] | max abs H, interior | max abs S | S, wrong sign |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in summary["switching_function_check"]:
        lines.append(
            f"| {c['phase'] + 1} | {c['interval'] + 1} | {c['thrust']} | {c['duration_s']:.3g} | "
            f"{c['interior_max_abs_h']:.3g} | {c['max_abs']:.3g} | {c['max_violation']:.3g} |"
        )
    return lines


def _mesh_lines(summary: dict[str, Any]) -> list[str]:
    """Return the report's lines on the mesh refined at the thrust switches."""
    passes = summary["mesh_passes"]
    if not passes:
        return ["Knots at the thrust switches: not attempted (the first solve was not optimal)."]
    p = passes[0]
    if "iterations" not in p:
        return [f"Knots at the thrust switches: {p['status']}."]
    used = summary["intervals_per_phase"]
    text = (
        f"Knots at the thrust switches: {p['intervals']} intervals x N = {summary['nodes_per_phase']} "
        f"(per phase: {' '.join(str(v) for v in used)}), the thrust held at its arc's bound in each, "
        f"the switching times free; solve {p['status']} ({p['iterations']} iterations); total time "
        f"{summary['total_time_s']:.4g} s against {p['coarse_total_time_s']:.4g} s with one polynomial "
        "per phase."
    )
    if sum(used) != p["intervals"]:
        text += " The refined solve was not usable: the figures below are the first solve's."
    return [text]
