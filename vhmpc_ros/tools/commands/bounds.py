"""``vhmpc bounds``: the constants of thesis Chapter 4 and the bounds of Theorems 1-2 for our model.

Estimates L_f and M over the admissible box, L_H and L_t along a nominal VH-MPC
flight of the scenario, sup||u|| and t*_max, then W_max (Theorem 1, eq. 4.9) and
gamma_max (Theorem 2), with certified upper bounds of L_f, M and L_H, the proof
that L_t and L_J are infinite near the final rest state (``L_t_certified``,
``L_J_certified``) and the cost-decrease condition of Theorem 2 restated on the
cost minimised (L_J). Writes
``bounds.json`` (each constant as {value, status, method, details}, status
``certified`` or ``estimate``), ``report.md`` (the figures quoted in docs/theory.md)
and ``bounds.png`` to ``--out``. Exit status: 0 on success, 1 when the
nominal flight gives nothing to sample, 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from vhmpc_ros.tools import theory
from vhmpc_ros.tools.cli_common import (
    ProgressDisplay,
    add_config_argument,
    add_out_argument,
    command_parser,
    int_in_range,
    load_config_arg,
    nonnegative_float,
    output_dir,
    run_command,
    write_json,
)
from vhmpc_ros.tools.plotting import new_figure, save_figure

COMMAND = "bounds"
CONTRACT = ("L_f", "M", "L_H", "L_t", "sup_u", "t_max_s", "w_max", "gamma_max")
CERTIFIED = ("L_f_certified", "M_certified", "L_H_certified", "t_max_certified_s", "w_max_certified")
THEOREM_2 = ("L_J", "w_max_decrease")
# Lemma 3 does not hold at the final rest state: certified +inf, and Theorem 2' bound 0 (docs/theory.md).
NOT_LIPSCHITZ = ("L_t_certified", "L_J_certified", "w_max_decrease_certified")
REPORTED = (
    CONTRACT[:4] + CERTIFIED[:3] + ("L_J",) + NOT_LIPSCHITZ[:2] + CONTRACT[4:6] + CERTIFIED[3:4]
    + CONTRACT[6:] + CERTIFIED[4:] + THEOREM_2[1:] + NOT_LIPSCHITZ[2:]
)  # fmt: skip


def positive_float(text: str) -> float:
    """Parse a finite number > 0 (an argparse type)."""
    value = nonnegative_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def add_sampling_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``theory.BoundsSettings`` (shared with ``vhmpc experiments``)."""
    d = theory.BoundsSettings()
    parser.add_argument("--rho", type=positive_float, metavar="M", help="tolerance rho [m] (default: config)")
    parser.add_argument(
        "--dt", type=positive_float, metavar="S", help="cycle period dt [s] (default: config)"
    )
    options = (
        (
            "--samples",
            int_in_range(0, 10_000_000),
            d.samples,
            "N",
            "uniform samples of the box for L_f and M",
        ),
        ("--refine", int_in_range(0, 100), d.refine, "K", "local maximisations from the best sampled points"),
        ("--flight-samples", int_in_range(1, 200), d.flight_samples, "K", "cycle states for L_H and L_t"),
        (
            "--min-remaining",
            nonnegative_float,
            d.min_remaining_s,
            "S",
            "sample cycles with this time-to-go [s]",
        ),
        ("--speed-max", positive_float, d.speed_max_mps, "V", "|v_i| bound of the admissible box [m/s]"),
        ("--rate-max", positive_float, d.rate_max_radps, "R", "|p|,|q|,|r| bound of the box [rad/s]"),
        ("--fd-step", positive_float, d.fd_step, "H", "finite-difference step of t_f*(x)"),
        ("--seed", int_in_range(0, 2**31 - 1), d.seed, "S", "seed of every random draw"),
    )
    for flag, kind, default, metavar, text in options:
        parser.add_argument(
            flag, type=kind, default=default, metavar=metavar, help=f"{text} (default {default:g})"
        )


def settings_from_args(args: argparse.Namespace) -> theory.BoundsSettings:
    """Return the sampling settings of the parsed options."""
    return theory.BoundsSettings(
        samples=args.samples,
        refine=args.refine,
        flight_samples=args.flight_samples,
        min_remaining_s=args.min_remaining,
        speed_max_mps=args.speed_max,
        rate_max_radps=args.rate_max,
        fd_step=args.fd_step,
        seed=args.seed,
    )


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``vhmpc bounds``."""
    parser = command_parser(COMMAND, "Constants and bounds of Theorems 1-2 (thesis Chapter 4) for our model.")
    add_config_argument(parser)
    parser.add_argument(
        "--scenario",
        choices=sorted(theory.SCENARIOS),
        default="mission",
        help="the config's whole mission, or its first segment as a 1-phase rest-to-rest problem "
        "(the one vhmpc experiments flies); default mission",
    )
    add_sampling_arguments(parser)
    add_out_argument(parser, COMMAND)
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``vhmpc bounds``; return the exit status."""
    return run_command(COMMAND, _run, argv)


def _run(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    cfg = load_config_arg(args.config)
    settings = settings_from_args(args)
    scenario = theory.SCENARIOS[args.scenario](cfg)
    out = output_dir(args.out, COMMAND)
    with ProgressDisplay(f"vhmpc {COMMAND}", enabled=not args.quiet, every=25) as progress:
        try:
            result = theory.compute_bounds(cfg, scenario, args.rho, args.dt, settings, progress)
        except RuntimeError as exc:
            print(f"vhmpc {COMMAND}: {exc}")
            return 1
    doc = result.to_json()
    doc["figures"] = [write_bounds_figure(doc, out / "bounds.png").name]
    path = write_json(out / "bounds.json", doc)
    (out / "report.md").write_text(report_markdown(doc, " ".join(["vhmpc", COMMAND, *argv_for_report(argv)])))
    print(format_summary(doc, path))
    return 0


def write_bounds_figure(doc: dict[str, Any], path: Path) -> Path:
    """Write L_H's per-sample sensitivity and L_t's per-state gradient against the time to go."""
    fig = new_figure(10.0, 4.0)
    ax_h, ax_t = fig.subplots(1, 2)
    per_h = doc["L_H"]["details"]["per_sample"]
    ax_h.plot([p["remaining_s"] for p in per_h], [p["sensitivity"] for p in per_h], "o-")
    ax_h.axhline(
        doc["L_H"]["value"], color="tab:red", linestyle="--", label=f"L_H = {doc['L_H']['value']:.3g}"
    )
    ax_h.set_xlabel("time to the active target [s]")
    ax_h.set_ylabel("||S Phi(t_k, t_j)||_2 [m per unit state]")
    ax_h.set_title("Lemma 1: open-loop terminal sensitivity")
    ax_h.legend()
    per_t = doc["L_t"]["details"]["per_point"]
    ax_t.semilogy([p["remaining_s"] for p in per_t], [max(p["gradient_norm"], 1e-6) for p in per_t], "o-")
    ax_t.axhline(
        doc["L_t"]["value"], color="tab:red", linestyle="--", label=f"L_t = {doc['L_t']['value']:.3g}"
    )
    ax_t.set_xlabel("optimal time to go t_f* [s]")
    ax_t.set_ylabel("||grad t_f*(x)||_2")
    ax_t.set_title("Lemma 3: gradient of the optimal final time")
    ax_t.legend()
    return save_figure(fig, path)


def _fmt(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "nan"
    return f"{value:.4g}"


def format_summary(doc: dict[str, Any], path: Path) -> str:
    """Return the table printed after the estimates."""
    ex = doc["extras"]
    head = f"vhmpc {COMMAND}: scenario {doc['scenario']['name']}"
    lines = [f"{head}, rho = {doc['rho_m']:g} m, dt = {doc['dt_s']:g} s"]
    for name in REPORTED:
        entry = doc[name]
        lines.append(f"  {name:17s} = {_value_text(entry):>10s}  {entry['status']:9s}  {entry['method']}")
    flight = ex["nominal_flight"]
    lines += [
        f"  nominal flight {flight['flight_time_s']:.2f} s; path extent "
        + ", ".join(f"{k} {v:.3g}" for k, v in flight["path_extent"].items()),
        f"  less conservative: L_f along the plans {_fmt(ex['L_f_along_plans'])} -> W_max "
        f"{_fmt(ex['w_max_with_L_f_along_plans'])}; L_H re-planned {_fmt(ex['L_H_replanned']['value'])} "
        f"-> W_max {_fmt(ex['w_max_with_L_H_replanned'])}; both -> {_fmt(ex['w_max_with_both'])}",
        f"  Theorem 2 on the cost minimised: J* change <= {_fmt(ex['cost_change_bound_at_w_0'])} at W = 0, "
        f"{_fmt(ex['cost_change_bound_at_w_max'])} at W_max (config gamma {ex['gamma_config']:g})",
        f"  visited states inside the admissible box: {ex['visited_states']['inside_admissible_set']}, "
        f"inside the certified box: {ex['visited_states']['inside_certified_box']}",
        f"  wrote {path}",
    ]
    return "\n".join(lines)


def _value_text(entry: dict[str, Any]) -> str:
    """Return the value, "inf" when proven infinite, or 10^x from details.log10_value on over/underflow."""
    details = entry.get("details") or {}
    if details.get("infinite") is True:
        return "inf"
    log10 = details.get("log10_value")
    value = entry["value"]
    if log10 is not None and (value is None or value == 0.0 or not math.isfinite(value)):
        return f"1e{log10:.1f}"
    return _fmt(value)


def argv_for_report(argv: list[str] | None) -> list[str]:
    """Return the command-line arguments as they reproduce the run (without --out and --quiet)."""
    out, skip = [], False
    for arg in list(argv or []):
        if skip:
            skip = False
            continue
        if arg == "--out":
            skip = True
            continue
        if arg.startswith("--out=") or arg == "--quiet":
            continue
        out.append(arg)
    return out


def report_markdown(doc: dict[str, Any], command: str) -> str:
    """Return report.md: every constant and bound with its status, and the box checks."""
    ex = doc["extras"]
    visited = ex["visited_states"]
    box, cert = ex["admissible_set"], ex["certified_box"]
    lines = [
        f"# vhmpc bounds: scenario {doc['scenario']['name']}",
        "",
        f"Command: `{command}`; rho = {doc['rho_m']:g} m, dt = {doc['dt_s']:g} s, "
        f"gamma = {ex['gamma_config']:g}.",
        "",
        "| quantity | value | status |",
        "|---|---|---|",
    ]
    lines += [f"| {name} | {_value_text(doc[name])} | {doc[name]['status']} |" for name in REPORTED]
    rows = (
        ("L_f certified, admissible box", ex["L_f_certified_on_admissible_set"], "certified"),
        ("M certified, admissible box", ex["M_certified_on_admissible_set"], "certified"),
        ("L_f along the flown plans", ex["L_f_along_plans"], "estimate"),
        ("L_H re-planned", ex["L_H_replanned"]["value"], "estimate"),
        ("W_max with L_f along the plans", ex["w_max_with_L_f_along_plans"], "estimate"),
        ("W_max with L_H re-planned", ex["w_max_with_L_H_replanned"], "estimate"),
        ("W_max with both", ex["w_max_with_both"], "estimate"),
        ("Theorem 2 W bound, L_f along the plans", ex["w_max_decrease_with_L_f_along_plans"], "estimate"),
        ("J* change bound at W = 0 (-dt)", ex["cost_change_bound_at_w_0"], "estimate"),
        ("J* change bound at W_max", ex["cost_change_bound_at_w_max"], "estimate"),
    )
    lines += [f"| {name} | {_fmt(value)} | {status} |" for name, value, status in rows]
    tilt = max(visited["abs_max"][6:8])
    lines += ["", per_cycle_text(doc), "", not_lipschitz_text(doc), "", feasible_text(doc)]
    lines += [
        "",
        f"Visited states ({visited['count']}: {visited['source']}): largest |tilt| {tilt:.4g} rad, "
        f"|v_i| {max(visited['abs_max'][3:6]):.4g} m/s, |rate| {max(visited['abs_max'][9:12]):.4g} rad/s; "
        f"inside the admissible box (tilt {box['state_upper'][6]:.4g} rad): "
        f"{visited['inside_admissible_set']}; inside the certified box "
        f"(tilt {cert['state_upper'][6]:.4g} rad, "
        f"|v_i| {cert['state_upper'][3]:.4g} m/s, |rate| {cert['state_upper'][9]:.4g} rad/s): "
        f"{visited['inside_certified_box']}.",
        "",
        f"The sampled plans' polynomials ({visited['plans_source']}; predictions, not flown) reach |phi| "
        f"{visited['plans_abs_max'][6]:.4g}, |theta| {visited['plans_abs_max'][7]:.4g} rad; inside the "
        f"certified box: {visited['plans_inside_certified_box']}.",
        "",
    ]
    return "\n".join(lines)


def per_cycle_text(doc: dict[str, Any]) -> str:
    """Return the report's line of L_t's and L_J's gradient norms at each sampled cycle state."""
    points = doc["L_t"]["details"]["per_point"]
    cells = [
        f"{p['remaining_s']:.3g} s: {_fmt(p['gradient_norm'])}, {_fmt(p['cost_gradient_norm'])}"
        for p in points
    ]
    failed = doc["L_t"]["details"]["failed_solves"]
    return (
        "Per sampled cycle (time to go: norm of the gradient of t_f*, of J*): " + "; ".join(cells)
        + f"; {failed} re-solve(s) failed."
    )  # fmt: skip


def not_lipschitz_text(doc: dict[str, Any]) -> str:
    """Return the report's paragraph on why L_t and L_J are certified infinite (Lemma 3 fails)."""
    details = doc["L_t_certified"]["details"]
    probes = ", ".join(f"d = {d} m: {_fmt(q)}" for d, q in details["quotient_lower_bounds"].items())
    finite_step = doc["L_t"]["method"].split("(step ")[-1].split()[0].rstrip(",;)")
    return (
        "Lemma 3 fails at the final rest state: from it displaced vertically by d, every trajectory lasts at "
        f"least c sqrt(d) with c = {_fmt(details['time_constant_s_per_sqrt_m'])} s/m^0.5 (vertical "
        f"acceleration in [-{_fmt(details['accel_down_mps2'])}, {_fmt(details['accel_up_mps2'])}] m/s^2; "
        f"exact for the minimum time: {details['lower_bound_exact_for_minimum_time']}), so |t_f*(x) - "
        f"t_f*(x_f)| / |x - x_f| >= c / sqrt(d) ({probes}) and J* likewise: L_t_certified = L_J_certified = "
        "inf" + _horizontal_text(details) + ". The minimum time (gamma = 0) has the same quotient bound on "
        "every vertical braking arc, whatever its time to go, also outside the capture set where the VH-MPC "
        "stops re-solving. Theorem 2' certifies a decrease of J* at W = "
        f"{_fmt(doc['w_max_decrease_certified']['value'])} only. The estimates L_t, L_J are slopes at the "
        f"step {finite_step} of the sampled states."
    )


def _horizontal_text(details: dict[str, Any]) -> str:
    c4 = details.get("horizontal_time_constant_s_per_m_quarter")
    if c4 is None:
        return ""
    return (
        f"; displaced horizontally by d, at least c4 d^(1/4) with c4 = {_fmt(c4)} s/m^0.25 (tilt through "
        "rate through torque), so a Hoelder bound C |x - x_f|^alpha needs alpha <= 1/4"
    )


def feasible_text(doc: dict[str, Any]) -> str:
    """Return the report's paragraph on the certified feasible trajectory behind t_max_certified_s."""
    entry = doc["t_max_certified_s"]
    details = entry.get("details") or {}
    segments = details.get("segments")
    if not segments:
        return f"t*_max is not certified here: {entry['method']}."
    durations = " ".join(f"{s['duration_s']:.3g}" for s in segments)
    t_max = doc["t_max_s"]["value"]
    below = t_max is not None and entry["value"] is not None and t_max <= entry["value"]
    return (
        f"Certified feasible trajectory (rest to rest at every target, {len(segments)} segment(s) of "
        f"{durations} s, {details['time_pieces_per_segment']} interval pieces each): J <= "
        f"{_fmt(entry['value'])}, so t*_max <= {_fmt(entry['value'])} s along the optimal undisturbed "
        "flight; "
        f"the sampled t*_max {_fmt(t_max)} s lies below it: {below}."
    )


def contract_values(doc: dict[str, Any]) -> dict[str, float]:
    """Return {name: value} of the bounds.json contract fields."""
    return {name: float(np.nan if doc[name]["value"] is None else doc[name]["value"]) for name in CONTRACT}
