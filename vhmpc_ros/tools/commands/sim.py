"""``vhmpc sim``: fly a mission closed loop with VH-MPC in one process (no ROS)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

from vhmpc_ros.core.params import Config, validate
from vhmpc_ros.tools.cli_common import (
    ProgressDisplay,
    add_config_argument,
    add_mission_arguments,
    add_out_argument,
    command_parser,
    finite_float,
    int_in_range,
    load_config_arg,
    mission_from_args,
    nonnegative_float,
    output_dir,
    parse_values,
    positive_float,
    run_command,
    solve_text,
    write_json,
)

COMMAND = "sim"


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``vhmpc sim``."""
    p = command_parser(COMMAND, "In-process closed-loop VH-MPC simulation, no ROS (thesis Chapter 4).")
    add_config_argument(p)
    add_mission_arguments(p)
    p.add_argument("--final-yaw-rad", type=finite_float, help="yaw of the final rest point [rad]")
    p.add_argument(
        "--initial-state",
        metavar="X,...",
        help="start state, 12 numbers x,y,z,vx,vy,vz,phi,theta,psi,p,q,r (default: rest at the origin)",
    )
    p.add_argument("--mass-scale", type=positive_float, help="plant mass / planner mass (default: config)")
    p.add_argument("--inertia-scale", type=positive_float, help="plant inertias / planner inertias")
    p.add_argument("--linear-drag", type=nonnegative_float, help="plant's unmodelled drag F = -c v [N s/m]")
    p.add_argument("--horizon", choices=("variable", "fixed"), help="MPC horizon (default: config)")
    p.add_argument("--fixed-horizon-s", type=nonnegative_float, help="T_p of the fixed-horizon MPC [s]")
    p.add_argument("--gamma", type=nonnegative_float, help="weight of ||u|| in the cost (default: config)")
    p.add_argument("--disturbance", type=nonnegative_float, help="bound W of ||w(t)|| (default: config)")
    p.add_argument("--profile", help="disturbance profile: none constant random sinusoid gust adversarial")
    p.add_argument("--components", choices=("all", "translational"), help="states w acts on")
    p.add_argument("--seed", type=int_in_range(0, 2**31 - 1), help="disturbance seed")
    p.add_argument(
        "--lookahead", type=int_in_range(0, 50), help="phases solved per cycle (0 = all remaining)"
    )
    p.add_argument("--max-time-s", type=nonnegative_float, default=40.0, help="simulated time limit [s]")
    p.add_argument("--no-feedback", action="store_true", help="apply u*(t) without the LQR tracking loop")
    p.add_argument("--budget-s", type=nonnegative_float, help="wall-time budget of one solve [s] (0 = none)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    add_out_argument(p, COMMAND)
    return p


def _configure(cfg: Config, args: argparse.Namespace) -> Config:
    mpc = cfg.mpc
    changes = {
        "horizon_mode": args.horizon,
        "fixed_horizon_s": args.fixed_horizon_s,
        "gamma": args.gamma,
        "lookahead_phases": args.lookahead,
        "solve_budget_s": args.budget_s,
    }
    changes = {k: v for k, v in changes.items() if v is not None}
    if args.no_feedback:
        changes["tracking_feedback"] = False
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(mpc, **changes))
    mismatch = {
        "mass_scale": args.mass_scale,
        "inertia_scale": args.inertia_scale,
        "linear_drag_n_per_mps": args.linear_drag,
    }
    mismatch = {k: v for k, v in mismatch.items() if v is not None}
    if mismatch:
        from sim_plant.plant import Mismatch
        from vhmpc_ros.tools.simulation import config_with_mismatch

        current = dataclasses.asdict(cfg.plant.mismatch)
        cfg = config_with_mismatch(cfg, Mismatch(**{**current, **mismatch}))
    validate(cfg)
    return cfg


def _run(argv: list[str]) -> int:
    from vhmpc_ros.tools import sim_figures
    from vhmpc_ros.tools.simulation import disturbance_from_args, run_closed_loop

    args = build_parser().parse_args(argv)
    cfg = load_config_arg(args.config)
    x0 = None if args.initial_state is None else parse_values(args.initial_state, 12, "--initial-state")
    start_m = np.zeros(3) if x0 is None else x0[0:3]
    mission = mission_from_args(cfg.mission, args.waypoints, args.final, start_m=start_m)
    if args.final_yaw_rad is not None:
        mission = dataclasses.replace(mission, final_yaw_rad=args.final_yaw_rad)
    cfg = _configure(cfg, args)
    if not 0 < args.max_time_s <= 3600:
        raise ValueError("--max-time-s must be in (0, 3600]")
    disturbance = disturbance_from_args(cfg, args.disturbance, args.profile, args.components, args.seed)
    out = output_dir(args.out, COMMAND)
    display = ProgressDisplay(f"vhmpc {COMMAND}", every=10, enabled=not args.quiet)
    display.stage(f"flying {mission.targets().shape[0]} targets (simulated time)")

    def progress(t: float, ctrl, report) -> None:
        target = ctrl.active + 1 if not ctrl.done else ctrl.n_targets
        display.step(len(ctrl_reports), t_s=t, target=target, horizon_s=report.horizon_s)
        ctrl_reports.append(report)

    ctrl_reports: list = []
    result = run_closed_loop(cfg, mission, disturbance, max_time_s=args.max_time_s, x0=x0, progress=progress)
    display.close()
    summary = result.summary()
    summary["config"] = {
        "horizon_mode": cfg.mpc.horizon_mode,
        "gamma": cfg.mpc.gamma,
        "nodes_per_phase": cfg.mpc.nodes_per_phase,
        "lookahead_phases": cfg.mpc.lookahead_phases,
        "tracking_feedback": cfg.mpc.tracking_feedback,
        "disturbance": {"bound": disturbance.bound, "name": type(disturbance).__name__},
    }
    figures = sim_figures.write_all(result, cfg.mpc.waypoint_tolerance_m, out)
    summary["figures"] = [f.name for f in figures]
    write_json(out / "sim.json", summary)
    print(format_summary(summary))
    print(f"wrote {out / 'sim.json'} and {len(figures)} figures")
    return 0 if summary["success"] else 1


def format_summary(s: dict) -> str:
    """Return the human-readable summary table of a run."""
    lines = [f"{'target':>8} {'passed':>7} {'time [s]':>9} {'closest [m]':>12}"]
    for k, w in enumerate(s["waypoints"] + [s["final"]]):
        name = str(k + 1) if k < len(s["waypoints"]) else "final"
        t = f"{w['time_s']:.2f}" if w["time_s"] is not None else "-"
        lines.append(f"{name:>8} {'yes' if w['passed'] else 'NO':>7} {t:>9} {w['min_distance_m']:12.3f}")
    lines += [
        f"success: {s['success']}   flight time: {s['flight_time_s']:.2f} s   "
        f"final error: {s['final_error_m']:.3f} m   final speed: {s['final_speed_mps']:.3f} m/s",
        f"{solve_text(s)}   deadline misses {s['deadline_misses']}   fallbacks {s['fallbacks']}   "
        f"solver failures {s['solver_failures']}   max ||w|| {s['max_disturbance_norm']:.3f}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run ``vhmpc sim``; return the exit status (0 success, 1 mission failed, 2 bad input)."""
    return run_command(COMMAND, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
