"""Fly the thesis mission with variants of the fast path, deterministically, and compare.

Wall-time budgets make every flight depend on the machine's load, so a change
worth less than the noise cannot be judged from two timed runs. Here the budget
is off (``mpc.solve_budget_s = 0``) and an iteration cap stands in for it
(``--max-iter``, 14 by default: about what 26 ms buys early in the mission).
Each variant is ``FAST_PROFILE`` with some fields replaced; every variant flies
W = 0 and W = 1, 2 (random, all components) at the given seeds.

    .venv/bin/python -m bench.ablate --out runs/ablate.json \\
        --variant shipped: --variant no-carry:carry_iterates=0 \\
        --variant no-decay:smooth_guess=0

writes per variant and flight: success, flight time, fallbacks, hover cycles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """Return (name, profile overrides) of 'name:field=value,field=value'."""
    from vhmpc_ros.core.controller import FAST_PROFILE

    name, _, body = text.partition(":")
    overrides: dict[str, Any] = {}
    for item in filter(None, body.split(",")):
        field, _, value = item.partition("=")
        if not hasattr(FAST_PROFILE, field):
            raise ValueError(f"{field!r} is not a SolverProfile field")
        default = getattr(FAST_PROFILE, field)
        if isinstance(default, bool):
            overrides[field] = value in ("1", "true")
        else:
            overrides[field] = type(default)(float(value))
    return name, overrides


def fly_variant(overrides: dict[str, Any], max_iter: int, seeds: list[int]) -> list[dict[str, Any]]:
    """Fly every flight of one variant; return one record per flight."""
    from vhmpc_ros.core.controller import FAST_PROFILE, VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import disturbance_from_args, run_closed_loop

    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    profile = dataclasses.replace(FAST_PROFILE, **{"max_iter": max_iter, **overrides})
    flights = [(0.0, 0)] + [(w, s) for w in (1.0, 2.0) for s in seeds]
    out = []
    for bound, seed in flights:
        ctrl = VhMpc(cfg, profile=profile)
        dist = disturbance_from_args(cfg, bound, "random" if bound > 0 else "none", "all", seed)
        result = run_closed_loop(cfg, cfg.mission, disturbance=dist, max_time_s=30.0, controller=ctrl)
        summary = result.summary()
        out.append(
            {
                "disturbance_bound": bound,
                "seed": seed,
                "success": summary["success"],
                "flight_time_s": summary["flight_time_s"],
                "fallbacks": summary["fallbacks"],
                "hover_cycles": sum(r.source.value == "hover" for r in result.reports),
                "cold_solves": len(summary["cold_solve_ms"]),
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the variants and write the JSON; print one line per variant and bound."""
    parser = argparse.ArgumentParser(prog="bench.ablate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--variant", action="append", required=True, help="name:field=value,...")
    parser.add_argument("--max-iter", type=int, default=14)
    parser.add_argument("--seeds", default="1,2,3,4")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    record: dict[str, Any] = {"max_iter": args.max_iter, "seeds": seeds, "variants": {}}
    for text in args.variant:
        name, overrides = parse_variant(text)
        flights = fly_variant(overrides, args.max_iter, seeds)
        record["variants"][name] = {"overrides": overrides, "flights": flights}
        for bound in (0.0, 1.0, 2.0):
            fl = [f for f in flights if f["disturbance_bound"] == bound]
            times = [f["flight_time_s"] for f in fl]
            print(
                f"{name} W={bound:g}: {sum(f['success'] for f in fl)}/{len(fl)} succeeded, "
                f"flight mean {np.mean(times):.2f} s (max {max(times):.2f}), "
                f"hover cycles {[f['hover_cycles'] for f in fl]}",
                flush=True,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
