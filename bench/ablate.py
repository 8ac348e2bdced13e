"""Fly the thesis mission with variants of the fast path and compare them.

Wall-time budgets make every flight depend on the machine's load, so a change
worth less than the noise cannot be judged from two timed runs. By default the
budget is off (``mpc.solve_budget_s = 0``) and an iteration cap stands in for it
(``--max-iter``, 14 by default: about what 26 ms buys early in the mission);
``--max-iter 0`` keeps the profile's own cap. ``--budget-s B`` flies with the
budget instead (timed, load-dependent: say so when quoting); with ``--cpu-budget``
that budget counts the process' CPU time instead of wall time (IPOPT's
``max_cpu_time`` and the controller's deadlines on ``time.process_time``), so that
other jobs on the machine delay a flight but do not decide its stopped cycles. Each variant is
``FAST_PROFILE`` with some fields replaced, or with solver options added
(``ipopt.NAME=value`` for IPOPT, ``nlp.NAME=value`` for CasADi's nlpsol), or with
MPC settings changed (``mpc.NAME=value``, a field of ``cfg.mpc``); every
variant flies W = 0 and W = 1, 2 (random, all components) at the given seeds.

    .venv/bin/python -m bench.ablate --out runs/ablate.json \\
        --variant shipped: --variant no-carry:carry_iterates=0 \\
        --variant mu:ipopt.mu_init=1e-5

writes per variant and flight: success, flight time, fallbacks, hover cycles,
stopped cycles, tilt re-solves, iterations, and the warm cycles' wall and thread
CPU time per cycle (median, p99), with the load average at the start and end.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

OPTION_PREFIXES = ("ipopt.", "nlp.")  # solver options a variant may add to extra_options
MPC_PREFIX = "mpc."  # a field of cfg.mpc a variant changes
MPC_KEY = "mpc"  # the overrides' entry holding those fields


def _value(text: str) -> bool | int | float | str:
    """Return an option value: true/false, an int, a float or the text itself."""
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """Return (name, profile overrides) of 'name:field=value,ipopt.option=value,...'.

    Solver options (``ipopt.NAME``, ``nlp.NAME``: an nlpsol option such as ``jit``) go
    to the profile's ``extra_options``, after those it has; ``mpc.NAME`` fields to
    ``overrides["mpc"]`` (applied to ``cfg.mpc``).
    """
    from vhmpc_ros.core.controller import FAST_PROFILE
    from vhmpc_ros.core.params import MpcParams

    name, _, body = text.partition(":")
    overrides: dict[str, Any] = {}
    options: list[tuple[str, Any]] = []
    mpc: dict[str, Any] = {}
    for item in filter(None, body.split(",")):
        field, _, value = item.partition("=")
        if field.startswith(OPTION_PREFIXES):
            options.append((field.removeprefix("nlp."), _value(value)))
            continue
        if field.startswith(MPC_PREFIX):
            key = field.removeprefix(MPC_PREFIX)
            if key not in {f.name for f in dataclasses.fields(MpcParams)}:
                raise ValueError(f"{key!r} is not a field of cfg.mpc")
            mpc[key] = _value(value)
            continue
        if not hasattr(FAST_PROFILE, field):
            raise ValueError(f"{field!r} is not a SolverProfile field (nor ipopt.* / nlp.*)")
        default = getattr(FAST_PROFILE, field)
        if isinstance(default, bool):
            overrides[field] = value in ("1", "true")
        else:
            overrides[field] = type(default)(float(value))
    if options:
        overrides["extra_options"] = FAST_PROFILE.extra_options + tuple(options)
    if mpc:
        overrides[MPC_KEY] = mpc
    return name, overrides


def _cpu_budget_backend() -> Any:
    """Return an IPOPT backend whose wall-time limits are CPU-time limits (``--cpu-budget``)."""
    from vhmpc_ros.core.backends import IpoptBackend

    class CpuBudgetBackend(IpoptBackend):
        def build(self, cfg: Any, settings: Any) -> Any:
            if settings.max_wall_time_s is not None:
                extra = (("ipopt.max_cpu_time", settings.max_wall_time_s),) + tuple(settings.extra_options)
                settings = dataclasses.replace(settings, max_wall_time_s=None, extra_options=extra)
            return super().build(cfg, settings)

    return CpuBudgetBackend()


def fly_variant(
    overrides: dict[str, Any],
    max_iter: int,
    seeds: list[int],
    budget_s: float = 0.0,
    bounds: tuple[float, ...] = (0.0, 1.0, 2.0),
    repeats: int = 1,
    cpu_budget: bool = False,
) -> list[dict[str, Any]]:
    """Fly every flight of one variant; return one record per flight.

    W = 0 flies once per repeat (no seed); each W > 0 once per seed and repeat.
    ``cpu_budget``: the budget counts CPU time (this replaces ``time.perf_counter``
    in this process by ``time.process_time``: the wall times recorded are CPU times).
    """
    from bench.run_bench import _percentiles, _release, _stopped, _time_cpu
    from vhmpc_ros.core.controller import FAST_PROFILE, VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import disturbance_from_args, run_closed_loop

    overrides = dict(overrides)
    mpc = {**overrides.pop(MPC_KEY, {}), "solve_budget_s": budget_s}
    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, **mpc))
    cap = {"max_iter": max_iter} if max_iter > 0 else {}
    profile = dataclasses.replace(FAST_PROFILE, **{**cap, **overrides})
    flights = [(w, s) for w in bounds for s in ([0] if w == 0 else seeds)] * repeats
    out = []
    if cpu_budget:
        time.perf_counter = time.process_time
    for bound, seed in flights:
        ctrl = VhMpc(cfg, profile=profile, backend=_cpu_budget_backend() if cpu_budget else None)
        cpu_ms = _time_cpu(ctrl)
        dist = disturbance_from_args(cfg, bound, "random" if bound > 0 else "none", "all", seed)
        result = run_closed_loop(cfg, cfg.mission, disturbance=dist, max_time_s=30.0, controller=ctrl)
        _release(ctrl)
        summary = result.summary()
        warm = [r for r in result.reports if r.status is not None and not r.cold]
        out.append(
            {
                "disturbance_bound": bound,
                "seed": seed,
                "success": summary["success"],
                "flight_time_s": summary["flight_time_s"],
                "fallbacks": summary["fallbacks"],
                "hover_cycles": sum(r.source.value == "hover" for r in result.reports),
                "cold_solves": len(summary["cold_solve_ms"]),
                "warm_cycles": len(warm),
                "stopped_cycles": sum(map(_stopped, warm)),
                "tilt_resolves": ctrl.tilt_resolves,
                "iterations_median": float(np.median([r.iterations for r in warm])) if warm else 0.0,
                "iterations_total": int(sum(r.iterations for r in warm)),  # of the solve each cycle reports
                "warm_solve_ms": summary["warm_solve_ms"],
                "deadline_misses": summary["deadline_misses"],  # solves longer than a cycle period
                "warm_cpu_ms": _percentiles(np.asarray([c for c, cold in cpu_ms if not cold])),
            }
        )
    return out


def variant_rows(flights: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Return per disturbance bound: flights, successes, mean and max flight time, the cycle
    statistics pooled as medians over flights (wall and CPU median / p99, iterations) and
    stopped cycles in percent of all warm cycles."""
    rows = {}
    for bound in sorted({f["disturbance_bound"] for f in flights}):
        fl = [f for f in flights if f["disturbance_bound"] == bound]
        times = [f["flight_time_s"] for f in fl]
        warm = sum(f["warm_cycles"] for f in fl)
        rows[f"{bound:g}"] = {
            "flights": len(fl),
            "succeeded": sum(f["success"] for f in fl),
            "flight_time_s_mean": float(np.mean(times)),
            "flight_time_s_max": float(np.max(times)),
            "wall_median_ms": float(np.median([f["warm_solve_ms"]["median"] for f in fl])),
            "wall_p99_ms": float(np.median([f["warm_solve_ms"]["p99"] for f in fl])),
            "cpu_median_ms": float(np.median([f["warm_cpu_ms"]["median"] for f in fl])),
            "cpu_p99_ms": float(np.median([f["warm_cpu_ms"]["p99"] for f in fl])),
            "iterations_median": float(np.median([f["iterations_median"] for f in fl])),
            "iterations_total_mean": float(np.mean([f["iterations_total"] for f in fl])),
            "stopped_pct": 100.0 * sum(f["stopped_cycles"] for f in fl) / max(warm, 1),
            "fallbacks_mean": float(np.mean([f["fallbacks"] for f in fl])),
            "deadline_misses": int(sum(f["deadline_misses"] for f in fl)),
            "tilt_resolves_mean": float(np.mean([f["tilt_resolves"] for f in fl])),
        }
    return rows


def main(argv: list[str] | None = None) -> int:
    """Run the variants and write the JSON; print one line per variant and bound."""
    from bench.run_bench import machine_info, write_record

    parser = argparse.ArgumentParser(prog="bench.ablate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--variant", action="append", required=True, help="name:field=value,...")
    parser.add_argument("--max-iter", type=int, default=14, help="warm iteration cap (0: the profile's)")
    parser.add_argument("--budget-s", type=float, default=0.0, help="warm solve budget [s] (0: none)")
    parser.add_argument("--cpu-budget", action="store_true", help="the budget counts CPU time, not wall time")
    parser.add_argument("--tilt-resolves", type=int, help="controller.TILT_RESOLVES for every variant")
    parser.add_argument("--seeds", default="1,2,3,4")
    parser.add_argument("--bounds", default="0,1,2", help="disturbance bounds W flown")
    parser.add_argument("--repeats", type=int, default=1, help="flights per bound and seed")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.tilt_resolves is not None:
        from vhmpc_ros.core import controller

        controller.TILT_RESOLVES = args.tilt_resolves
    bounds = tuple(float(w) for w in args.bounds.split(","))
    record: dict[str, Any] = {
        "max_iter": args.max_iter,
        "budget_s": args.budget_s,
        "cpu_budget": args.cpu_budget,
        "tilt_resolves": args.tilt_resolves,
        "seeds": seeds,
        "repeats": args.repeats,
        "machine": machine_info(),
        "variants": {},
    }
    for text in args.variant:
        name, overrides = parse_variant(text)
        flights = fly_variant(
            overrides, args.max_iter, seeds, args.budget_s, bounds, args.repeats, args.cpu_budget
        )
        rows = variant_rows(flights)
        record["variants"][name] = {
            "overrides": {k: repr(v) if k == "extra_options" else v for k, v in overrides.items()},
            "rows": rows,
            "flights": flights,
        }
        for bound, row in rows.items():
            print(
                f"{name} W={bound}: {row['succeeded']}/{row['flights']} succeeded, flight mean "
                f"{row['flight_time_s_mean']:.2f} s (max {row['flight_time_s_max']:.2f}), CPU median "
                f"{row['cpu_median_ms']:.1f} p99 {row['cpu_p99_ms']:.1f} ms, wall median "
                f"{row['wall_median_ms']:.1f} p99 {row['wall_p99_ms']:.1f} ms, iterations "
                f"{row['iterations_median']:.0f}, stopped {row['stopped_pct']:.1f} %, fallbacks "
                f"{row['fallbacks_mean']:.1f}, tilt re-solves {row['tilt_resolves_mean']:.1f}, "
                f"deadline misses {row['deadline_misses']}",
                flush=True,
            )
    write_record(record, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
