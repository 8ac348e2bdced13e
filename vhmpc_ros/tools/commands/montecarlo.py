"""``vhmpc montecarlo``: a seeded campaign of closed-loop flights with random missions and mismatch.

Writes ``montecarlo.json`` (every run: draws, outcome, failure cause, replay command) and
``report.md`` with its figures to ``--out``. Exit status: 0 when every run completed, 1 when
some failed (the report says why), 2 on bad input.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import time
from typing import IO, Any

from vhmpc_ros.core.params import validate
from vhmpc_ros.tools.cli_common import (
    CliError,
    add_config_argument,
    add_out_argument,
    command_parser,
    int_in_range,
    load_config_arg,
    nonnegative_float,
    output_dir,
    parse_values,
    positive_float,
    run_command,
    write_json,
)

COMMAND = "montecarlo"


def build_parser() -> argparse.ArgumentParser:
    """Return the parser of ``vhmpc montecarlo``."""
    from vhmpc_ros.tools.montecarlo import Ranges

    d = Ranges()
    p = command_parser(COMMAND, "Monte-Carlo campaign of in-process closed-loop flights (no ROS).")
    add_config_argument(p)
    p.add_argument("--runs", type=int_in_range(1, 100_000), default=100, help="number of runs (default 100)")
    p.add_argument("--seed", type=int_in_range(0, 2**31 - 1), default=0, help="campaign seed (default 0)")
    p.add_argument("--jobs", type=int_in_range(1, 64), default=2, help="worker processes (default 2)")
    p.add_argument(
        "--box-m", metavar="LX,LY,H", default=",".join(f"{v:g}" for v in d.box_m),
        help="waypoint box: x in [-LX/2, LX/2], y in [-LY/2, LY/2], z in [0, H] [m]",
    )  # fmt: skip
    p.add_argument("--waypoints-min", type=int_in_range(1, 40), default=d.waypoints_min)
    p.add_argument("--waypoints-max", type=int_in_range(1, 40), default=d.waypoints_max)
    p.add_argument("--min-spacing-m", type=positive_float, help="consecutive points (default 2 rho)")
    p.add_argument("--position-offset-m", type=nonnegative_float, default=d.position_offset_m,
                   help="start position offset per axis, |dx| <= this [m]")  # fmt: skip
    p.add_argument("--velocity-mps", type=nonnegative_float, default=d.velocity_mps,
                   help="initial velocity per axis [m/s]")  # fmt: skip
    p.add_argument("--attitude-rad", type=nonnegative_float, default=d.attitude_rad,
                   help="initial roll, pitch, yaw per axis [rad]")  # fmt: skip
    p.add_argument("--rate-radps", type=nonnegative_float, default=d.rate_radps,
                   help="initial body rates per axis [rad/s]")  # fmt: skip
    p.add_argument("--mass-error", type=nonnegative_float, default=d.mass_error,
                   help="plant mass within (1 +- this) x planner's (default 0.10)")  # fmt: skip
    p.add_argument("--inertia-error", type=nonnegative_float, default=d.inertia_error,
                   help="plant inertias within (1 +- this) x planner's (default 0.15)")  # fmt: skip
    p.add_argument("--drag-max", type=nonnegative_float, default=d.linear_drag_max_n_per_mps,
                   help="unmodelled linear drag c in [0, this] [N s/m]")  # fmt: skip
    p.add_argument("--bounds", default=",".join(f"{w:g}" for w in d.bounds), help="set of W (default 0,1,2)")
    p.add_argument("--profiles", default=",".join(d.profiles), help="set of disturbance profiles")
    p.add_argument("--components", default=",".join(d.components), help="set of components")
    p.add_argument("--budget-s", type=nonnegative_float, default=0.0,
                   help="wall-time budget of one solve (default 0 = none: deterministic)")  # fmt: skip
    p.add_argument("--plan-nodes", type=int_in_range(2, 60), default=20, help="N of the offline optimum")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    add_out_argument(p, COMMAND)
    return p


def _ranges(args: argparse.Namespace) -> Any:
    from vhmpc_ros.tools.montecarlo import Ranges

    def items(text: str) -> list[str]:
        return [t.strip() for t in text.split(",") if t.strip()]

    box = parse_values(args.box_m, 3, "--box-m")
    try:
        bounds = tuple(float(v) for v in items(args.bounds))
    except ValueError:
        raise CliError(f"--bounds must be numbers separated by ',', got {args.bounds!r}") from None
    try:
        return Ranges(
            box_m=tuple(float(v) for v in box),
            waypoints_min=args.waypoints_min,
            waypoints_max=args.waypoints_max,
            min_spacing_m=args.min_spacing_m,
            position_offset_m=args.position_offset_m,
            velocity_mps=args.velocity_mps,
            attitude_rad=args.attitude_rad,
            rate_radps=args.rate_radps,
            mass_error=args.mass_error,
            inertia_error=args.inertia_error,
            linear_drag_max_n_per_mps=args.drag_max,
            bounds=bounds,
            profiles=tuple(items(args.profiles)),
            components=tuple(items(args.components)),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


class CampaignProgress:
    """Runs finished out of the total, failures so far, elapsed time and ETA on stderr."""

    def __init__(self, total: int, stream: IO[str] | None = None, enabled: bool = True) -> None:
        self.total = total
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.failed = 0
        self.start = time.monotonic()
        self._bar: Any = None
        if enabled and _isatty(self.stream):
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(total=total, desc=f"vhmpc {COMMAND}", file=self.stream, unit="run")

    def done(self, record: dict[str, Any], finished: int) -> None:
        """Report one finished run."""
        self.failed += 0 if record["success"] else 1
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix_str(f"failed {self.failed}")
            return
        elapsed = time.monotonic() - self.start
        eta = elapsed / finished * (self.total - finished)
        outcome = "ok" if record["success"] else f"FAILED: {record['cause']}"
        print(
            f"vhmpc {COMMAND}: run {finished}/{self.total} (#{record['index']}) {outcome}; failed "
            f"{self.failed}; elapsed {elapsed:.0f} s, ETA {eta:.0f} s",
            file=self.stream,
            flush=True,
        )

    def close(self) -> None:
        """End the display."""
        if self._bar is not None:
            self._bar.close()


def _isatty(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _run(argv: list[str]) -> int:
    from vhmpc_ros.tools import montecarlo

    args = build_parser().parse_args(argv)
    cfg = load_config_arg(args.config)
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=args.budget_s))
    validate(cfg)
    ranges = _ranges(args)
    out = output_dir(args.out, COMMAND)
    loadavg = [round(v, 2) for v in os.getloadavg()]
    progress = CampaignProgress(args.runs, enabled=not args.quiet)
    partial = out / "runs.jsonl"  # each run as it finishes: a campaign cut short keeps what it flew
    partial.write_text("")

    def done(record: dict[str, Any], finished: int) -> None:
        with partial.open("a") as f:
            f.write(json.dumps(record, allow_nan=False) + "\n")
        progress.done(record, finished)

    start = time.monotonic()
    try:
        records = montecarlo.run_campaign(
            cfg, ranges, args.runs, args.seed, args.jobs, args.plan_nodes, on_done=done
        )
    finally:
        progress.close()
    extra = []
    if args.config is not None:
        extra.append(f"--config={args.config}")
    if args.budget_s:
        extra.append(f"--budget-s={args.budget_s}")
    for r in records:
        if extra:
            r["replay"] += " " + " ".join(extra)  # a later --budget-s wins over the draw's
    campaign = {
        "command": "vhmpc montecarlo " + " ".join(shlex.quote(a) for a in argv),
        "seed": args.seed,
        "budget_s": args.budget_s,
        "loadavg_start": loadavg,
        "loadavg_end": [round(v, 2) for v in os.getloadavg()],
        "wall_time_s": time.monotonic() - start,
        "ranges": {**dataclasses.asdict(ranges), "min_spacing_m": ranges.spacing_m(cfg)},
        "summary": montecarlo.campaign_summary(records, ranges),
        "runs": records,
    }
    figures = montecarlo.write_figures(records, ranges, out)
    campaign["figures"] = [p.name for p in figures]
    write_json(out / "montecarlo.json", campaign)
    report = montecarlo.write_report(campaign, figures, out)
    s = campaign["summary"]
    print(
        f"vhmpc {COMMAND}: {s['completed']}/{s['runs']} completed ({100 * s['completion_rate']:.1f} %); "
        f"wrote {out / 'montecarlo.json'}, {report} and {len(figures)} figures"
    )
    return 0 if s["completed"] == s["runs"] else 1


def main(argv: list[str] | None = None) -> int:
    """Run ``vhmpc montecarlo``; return the exit status."""
    return run_command(COMMAND, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
