"""Hunt slow warm solves in disturbed flights and replay them from their inputs.

A warm solve normally costs 1.5-2 ms of thread CPU time per IPOPT iteration.
This flies the thesis mission with the shipped controller and budget at W = 1, 2
(random, all components) for the given seeds and repeats, keeps every warm solve
whose CPU time per iteration exceeds ``--per-iteration-ms``, and solves each
again, twice, on a freshly built NLP with the same settings and inputs. A
replay at the usual speed points to the machine, not to the problem.

    .venv/bin/python -m bench.stalls --out runs/stalls.json
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path
from typing import Any


def hunt(
    seeds: list[int], repeats: int, per_iteration_ms: float, release: bool = True
) -> tuple[list[dict[str, Any]], int]:
    """Fly the flights; return (the slow solves with their inputs, the number of warm solves)."""
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import disturbance_from_args, run_closed_loop

    cfg = load_config()
    found: list[dict[str, Any]] = []
    warm = [0]
    for _ in range(repeats):
        for bound in (1.0, 2.0):
            for seed in seeds:
                ctrl = VhMpc(cfg, cfg.mission)
                ctrl.prepare()
                for ocp in ctrl.problems:
                    ocp.solve = _recording(ocp, found, warm, per_iteration_ms, bound, seed)
                dist = disturbance_from_args(cfg, bound, "random", "all", seed)
                run_closed_loop(cfg, cfg.mission, disturbance=dist, max_time_s=30.0, controller=ctrl)
                if release:
                    # The recording wrappers make reference cycles (NLP -> wrapper -> NLP):
                    # free the flown NLPs here, not inside a solve of the next flight.
                    for ocp in ctrl.problems:
                        ocp.__dict__.pop("solve", None)
                    gc.collect()
    return found, warm[0]


def _recording(ocp: Any, found: list, warm: list, per_iteration_ms: float, bound: float, seed: int) -> Any:
    solve = ocp.solve

    def recorded(x0, interior, final, gamma, guess=None, multipliers=None, t0_s=0.0):
        start, wall0, steal0, gc0 = time.thread_time(), time.perf_counter(), _steal_s(), _GC_MS[0]
        sol = solve(x0, interior, final, gamma, guess=guess, multipliers=multipliers, t0_s=t0_s)
        cpu_ms = (time.thread_time() - start) * 1e3
        wall_ms, steal_ms = (time.perf_counter() - wall0) * 1e3, (_steal_s() - steal0) * 1e3
        gc_ms = _GC_MS[0] - gc0
        if guess is not None:
            warm[0] += 1
            if cpu_ms / max(sol.iterations, 1) > per_iteration_ms and cpu_ms > 2 * per_iteration_ms:
                found.append(
                    {
                        "disturbance_bound": bound,
                        "seed": seed,
                        "t_s": t0_s,
                        "cpu_ms": cpu_ms,
                        "wall_ms": wall_ms,
                        "ipopt_call_wall_ms": sol.solve_time_s * 1e3,  # the solver call alone
                        "host_steal_ms": steal_ms,  # both cores
                        "garbage_collection_ms": gc_ms,
                        "iterations": sol.iterations,
                        "status": sol.solver_status,
                        "inputs": (ocp.settings, x0, interior, final, gamma, guess, multipliers),
                    }
                )
        return sol

    return recorded


_GC_MS = [0.0]  # time spent in the cyclic garbage collector so far
_GC_START = [0.0]


def _time_gc(phase: str, _info: dict) -> None:
    if phase == "start":
        _GC_START[0] = time.perf_counter()
    else:
        _GC_MS[0] += (time.perf_counter() - _GC_START[0]) * 1e3


def _steal_s() -> float:
    from bench.run_bench import _steal_s as steal

    return steal()


def replay(entry: dict[str, Any]) -> list[dict[str, Any]]:
    """Solve a recorded solve twice more on a new NLP; return CPU time and iterations of each."""
    from vhmpc_ros.core.ocp import WaypointOcp
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    settings, x0, interior, final, gamma, guess, multipliers = entry["inputs"]
    ocp = WaypointOcp(cfg.vehicle, cfg.limits, settings)
    out = []
    for _ in range(2):
        start = time.thread_time()
        sol = ocp.solve(x0, interior, final, gamma, guess=guess, multipliers=multipliers)
        cpu_ms = (time.thread_time() - start) * 1e3
        out.append({"cpu_ms": cpu_ms, "iterations": sol.iterations, "status": sol.solver_status})
    return out


def main(argv: list[str] | None = None) -> int:
    """Hunt, replay, print one line per slow solve and write the JSON."""
    parser = argparse.ArgumentParser(prog="bench.stalls", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seeds", default="1,2,3")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--per-iteration-ms", type=float, default=4.0)
    parser.add_argument(
        "--no-release",
        action="store_true",
        help="leave each flight's NLPs to the cyclic garbage collector (to see what that costs)",
    )
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    gc.callbacks.append(_time_gc)
    found, n_warm = hunt(seeds, args.repeats, args.per_iteration_ms, release=not args.no_release)
    records = []
    for entry in found:
        again = replay(entry)
        rec = {k: v for k, v in entry.items() if k != "inputs"}
        rec["replays"] = again
        records.append(rec)
        print(
            f"W={rec['disturbance_bound']:g} seed {rec['seed']} t={rec['t_s']:.2f} s: "
            f"{rec['cpu_ms']:.1f} ms CPU ({rec['wall_ms']:.1f} wall, "
            f"solver call {rec['ipopt_call_wall_ms']:.1f}, "
            f"garbage collection {rec['garbage_collection_ms']:.1f}, "
            f"host steal {rec['host_steal_ms']:.0f}) in {rec['iterations']} iterations ({rec['status']}); "
            "replayed: " + ", ".join(f"{r['cpu_ms']:.1f} ms in {r['iterations']}" for r in again),
            flush=True,
        )
    flights = 2 * len(seeds) * args.repeats
    print(f"{len(records)} slow warm solves of {n_warm} in {flights} flights")
    record = {"flights": flights, "warm_solves": n_warm, "per_iteration_ms": args.per_iteration_ms}
    record["released_between_flights"] = not args.no_release
    record["slow_solves"] = records
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
