"""``vhmpc experiments``: the comparative experiments of thesis Section 4.3 with our model.

Computes the Theorem 1-2 bounds of the Case B/C target (or reads ``--bounds``),
then runs Case A (fixed against variable horizon), Case B (a sweep of W around
W_max per variant: random, adversarial, open loop) and Case C (a sweep of gamma
around gamma_max) on two worker processes.
Writes ``report.md`` with its PNG figures, ``experiments.json`` and the
``bounds.json`` used to ``--out``. Exit status: 0 when the study ran, 2 on bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from vhmpc_ros.tools import experiments as exp
from vhmpc_ros.tools import theory
from vhmpc_ros.tools.cli_common import (
    CliError,
    ProgressDisplay,
    add_config_argument,
    add_out_argument,
    command_parser,
    int_in_range,
    load_config_arg,
    output_dir,
    run_command,
    write_json,
)
from vhmpc_ros.tools.commands.bounds import (
    add_sampling_arguments,
    argv_for_report,
    positive_float,
    settings_from_args,
)

COMMAND = "experiments"


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``vhmpc experiments``."""
    d = exp.ExperimentSettings()
    parser = command_parser(COMMAND, "The comparative experiments of thesis Section 4.3 (Cases A, B, C).")
    add_config_argument(parser)
    add_out_argument(parser, COMMAND)
    options = (  # flag, type, default, metavar, help
        ("--seeds", int_in_range(1, 1000), d.seeds, "K", "seeds per level"),
        ("--w-levels", str, d.w_levels, "LIST", "Case B disturbance bounds W; '2x' is 2 W_max"),
        ("--gamma-levels", str, d.gamma_levels, "LIST", "Case C gamma values; '2x' is 2 gamma_max"),
        ("--case-c-w", str, d.case_c_w, "LIST", "Case C disturbance bounds"),
        ("--profile", str, d.profile, "NAME", "disturbance profile of Case C"),
        (
            "--case-b-variants",
            str,
            d.case_b_variants,
            "LIST",
            "Case B variants: profiles, with -open-loop for no tracking feedback",
        ),  # fmt: skip
        ("--max-time", positive_float, d.max_time_s, "S", "flight limit of a Case B/C run [s]"),
        ("--case-a-max-time", positive_float, d.case_a_max_time_s, "S", "flight limit of Case A [s]"),
        ("--cases", str, d.cases, "LETTERS", "which cases to run, e.g. AB"),
        ("--workers", int_in_range(1, 64), d.workers, "N", "worker processes"),
    )
    for flag, kind, default, metavar, text in options:
        parser.add_argument(
            flag, type=kind, default=default, metavar=metavar, help=f"{text} (default {default})"
        )
    parser.add_argument("--components", default=d.components, choices=("all", "translational"))
    parser.add_argument(
        "--target",
        choices=exp.TARGETS,
        default=d.target,
        help="Cases B and C: through the first waypoint to the second (the thesis'), or rest at the first "
        f"(default {d.target})",
    )
    parser.add_argument(
        "--solver-profile",
        choices=exp.SOLVER_PROFILES,
        default=d.solver_profile,
        help="reference: every cycle solved to convergence; fast: the shipped controller (default reference)",
    )
    parser.add_argument(
        "--bounds", metavar="FILE", help="use this bounds.json instead of computing the bounds"
    )
    add_sampling_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``vhmpc experiments``; return the exit status."""
    return run_command(COMMAND, _run, argv)


def _run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    cfg = load_config_arg(args.config)
    mpc = cfg.mpc
    if args.rho is not None:
        mpc = dataclasses.replace(mpc, waypoint_tolerance_m=args.rho)
    if args.dt is not None:
        mpc = dataclasses.replace(mpc, cycle_period_s=args.dt)
    cfg = dataclasses.replace(cfg, mpc=mpc)
    settings = exp.ExperimentSettings(
        seeds=args.seeds,
        w_levels=args.w_levels,
        gamma_levels=args.gamma_levels,
        case_c_w=args.case_c_w,
        profile=args.profile,
        case_b_variants=args.case_b_variants,
        target=args.target,
        components=args.components,
        max_time_s=args.max_time,
        case_a_max_time_s=args.case_a_max_time,
        workers=args.workers,
        cases=args.cases,
        solver_profile=args.solver_profile,
    )
    from sim_plant.disturbances import PROFILES

    if args.profile not in PROFILES:
        raise CliError(f"unknown profile {args.profile!r}; expected one of {', '.join(PROFILES)}")
    bounds = _read_bounds(Path(args.bounds)) if args.bounds else None
    out = output_dir(args.out, COMMAND)
    if bounds is None:
        scenario = exp.case_scenario(cfg, args.target)
        with ProgressDisplay(f"vhmpc {COMMAND}", enabled=not args.quiet, every=25) as progress:
            bounds = theory.compute_bounds(
                cfg, scenario, settings=settings_from_args(args), progress=progress
            )
            bounds = bounds.to_json()
    write_json(out / "bounds.json", bounds)
    with ProgressDisplay(f"vhmpc {COMMAND}", enabled=not args.quiet, every=5) as progress:
        result = exp.run_experiments(cfg, settings, bounds, progress=progress)
        progress.stage("figures and report")
        command = " ".join(["vhmpc", COMMAND, *argv_for_report(argv)])
        report, doc = exp.write_report(result, out, command)
    path = write_json(out / "experiments.json", doc)
    print(f"vhmpc {COMMAND}: {report}, {path} ({doc['wall_time_s']:.0f} s)")
    for line in exp._report_comparison(doc)[4:]:
        print("  " + line)
    return 0


def _read_bounds(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise CliError(f"--bounds {path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or not all(isinstance(doc.get(k), dict) for k in ("w_max", "gamma_max")):
        raise CliError(f"--bounds {path}: needs w_max and gamma_max entries (a vhmpc bounds output)")
    return doc
