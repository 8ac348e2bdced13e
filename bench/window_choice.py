"""Choose the planning window: flight time of K phases x terminal against the full look-ahead.

Random missions (``bench.length_sweep.random_mission``), budget off so that every
flight is deterministic, shipped profile. Each variant is ``K:terminal`` (terminal
``position`` or ``stop``; ``0:full`` = every remaining phase).

    .venv/bin/python -m bench.window_choice --out runs/window_choice.json --waypoints 12 \\
        --seeds 0,1 --variants 0:full,3:position,3:stop,4:position,4:stop,6:position,6:stop
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def fly(n: int, seed: int, k: int, terminal: str) -> dict[str, Any]:
    """Fly one random mission with a window of k phases (0: all) ending with ``terminal``."""
    from bench.length_sweep import random_mission
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    ctrl = VhMpc(cfg)
    ctrl.window_phases = 50 if k == 0 else k
    if terminal != "full":
        ctrl.window_terminal = terminal
    start = time.process_time()
    result = run_closed_loop(cfg, random_mission(n, seed), max_time_s=200.0, controller=ctrl)
    summary = result.summary()
    warm = [r.iterations for r in result.reports if r.status is not None and not r.cold]
    return {
        "seed": seed,
        "window_phases": k,
        "terminal": terminal,
        "success": summary["success"],
        "flight_time_s": summary["flight_time_s"],
        "fallbacks": summary["fallbacks"],
        "iterations_median": float(np.median(warm)) if warm else 0.0,
        "cpu_s": time.process_time() - start,
    }


def main(argv: list[str] | None = None) -> int:
    """Fly every variant at every seed; write the JSON, print each flight against the full look-ahead."""
    parser = argparse.ArgumentParser(prog="bench.window_choice", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--waypoints", type=int, default=12)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--variants", default="0:full,3:position,3:stop,4:position,4:stop,6:position,6:stop")
    args = parser.parse_args(argv)
    flights = []
    for seed in (int(s) for s in args.seeds.split(",")):
        full = None
        for text in args.variants.split(","):
            k, terminal = text.split(":")
            rec = fly(args.waypoints, seed, int(k), terminal)
            full = rec["flight_time_s"] if terminal == "full" else full
            rec["vs_full"] = None if full is None else rec["flight_time_s"] / full
            flights.append(rec)
            ratio = "" if rec["vs_full"] is None else f" ({rec['vs_full']:.4f} x full)"
            print(f"seed {seed} K={k} {terminal}: {rec['flight_time_s']:.3f} s{ratio}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"waypoints": args.waypoints, "flights": flights}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
