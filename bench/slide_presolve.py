"""Measure the window slide: the passage cycle's cost, and what solving the next window ahead buys.

On a mission longer than the sliding window, each passage slides the window on: the
passage cycle's warm start is the previous plan with a straight-line phase appended
(``VhMpc._extended_plan``), and it is the hardest solve of the flight. This flies
random missions (``bench.length_sweep.random_mission``) with the shipped controller,
budget off (deterministic; ``--budget-s`` flies with one), and with a variant that, once the active phase ends
within ``--lead-s``, solves the window after the next slide from the plan's state at
the coming knot (the cold NLP) and warm-starts the passage cycle from that solution.
The pre-solve's time is reported apart: it would need the solver thread's idle time
between cycles.

    .venv/bin/python -m bench.slide_presolve --out runs/slide_presolve.json --seeds 1,2
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def presolving_controller(cfg: Any, lead_s: float) -> Any:
    """Return a VhMpc that solves the window after the next slide ahead of the passage."""
    from vhmpc_ros.core.controller import FAST_PROFILE, Seed, VhMpc
    from vhmpc_ros.core.trajectory import Trajectory

    class Presolving(VhMpc):
        def __init__(self) -> None:
            super().__init__(cfg, profile=FAST_PROFILE)
            self.presolved: tuple[int, Seed] | None = None  # (target index, its warm start)
            self.presolve_ms: list[float] = []

        def cycle(self, t_s: float, x: np.ndarray) -> Any:
            slid = self._seed is not None and self._seed.first_target != self.active
            if slid and self.presolved is not None and self.presolved[0] == self.active:
                self._seed = self.presolved[1]
            report = super().cycle(t_s, x)
            if report.source.value == "solved":
                self._presolve(t_s)
            return report

        def _presolve(self, t_s: float) -> None:
            coming = self.active + 1
            plan = self.plan
            if self.presolved is not None and self.presolved[0] == coming:
                return
            if self.n_targets - self.active <= self.window_phases or plan is None or plan.n_phases < 2:
                return  # no slide at the next passage
            knots = plan.knot_times_s
            if knots[1] - t_s > lead_s:
                return
            k, terminal = self._window_for(self.n_targets - coming)
            start = time.perf_counter()
            warm_ocp = self.solver(k, terminal, warm=True)
            ocp = self._solvers.get((k, terminal, False)) or warm_ocp
            active, self.active = self.active, coming
            try:
                interior, final = self._targets(k, terminal)
                ext = self._extended_plan(warm_ocp, plan, 1, k) if plan.n_phases - 1 < k else plan
                guess = Trajectory(
                    knots[1], ext.durations_s[1 : 1 + k], ext.states[1 : 1 + k], ext.controls[1 : 1 + k]
                )
                sol = ocp.solve(
                    plan.states[1, 0], interior, final, self.mpc.gamma, guess=guess, t0_s=float(knots[1])
                )
            finally:
                self.active = active
            self.presolve_ms.append(1e3 * (time.perf_counter() - start))
            if self._usable(sol):
                self.presolved = (coming, Seed(sol.trajectory, coming, (sol.lam_g, sol.lam_x), ocp))

    return Presolving()


def fly(waypoints: int, seed: int, presolve: bool, lead_s: float, budget_s: float = 0.0) -> dict[str, Any]:
    """Fly one random mission; return the passage cycles' and all warm cycles' figures.

    ``budget_s``: the warm solve budget (0: none, deterministic; > 0: timed, load-dependent).
    """
    from bench.length_sweep import random_mission
    from bench.run_bench import _stopped
    from vhmpc_ros.core.controller import FAST_PROFILE, VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=budget_s))
    ctrl = presolving_controller(cfg, lead_s) if presolve else VhMpc(cfg, profile=FAST_PROFILE)
    result = run_closed_loop(cfg, random_mission(waypoints, seed), max_time_s=200.0, controller=ctrl)
    reports = result.reports
    passages = [
        k for k in range(1, len(reports)) if reports[k].active_waypoint != reports[k - 1].active_waypoint
    ]
    at = [reports[k] for k in passages if reports[k].status is not None]
    warm = [r for r in reports if r.status is not None and not r.cold]
    warm_ms = np.array([1e3 * r.solve_time_s for r in warm])
    summary = result.summary()
    presolve_ms = list(getattr(ctrl, "presolve_ms", []))
    return {
        "waypoints": waypoints,
        "seed": seed,
        "presolve": presolve,
        "success": summary["success"],
        "flight_time_s": summary["flight_time_s"],
        "warm_cycles": len(warm),
        "stopped_cycles": sum(map(_stopped, warm)),
        "passage_cycles": len(at),
        "passage_iterations_median": float(np.median([r.iterations for r in at])) if at else None,
        "passage_ms_median": float(np.median([1e3 * r.solve_time_s for r in at])) if at else None,
        "passage_ms_max": float(max(1e3 * r.solve_time_s for r in at)) if at else None,
        "warm_ms_median": float(np.median(warm_ms)),
        "warm_ms_p99": float(np.percentile(warm_ms, 99)),
        "deadline_misses": summary["deadline_misses"],
        "presolves": len(presolve_ms),
        "presolve_ms_median": float(np.median(presolve_ms)) if presolve_ms else None,
        "presolve_ms_max": float(max(presolve_ms)) if presolve_ms else None,
    }


def main(argv: list[str] | None = None) -> int:
    """Fly both variants on every seed; write the JSON and print a line per flight."""
    from bench.run_bench import machine_info, write_record

    parser = argparse.ArgumentParser(prog="bench.slide_presolve", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--waypoints", type=int, default=16)
    parser.add_argument("--budget-s", type=float, default=0.0, help="warm solve budget [s] (0: none)")
    parser.add_argument("--seeds", default="1,2")
    parser.add_argument(
        "--lead-s", type=float, default=0.35, help="pre-solve once the active phase ends this soon"
    )
    args = parser.parse_args(argv)
    record: dict[str, Any] = {
        "machine": machine_info(),
        "waypoints": args.waypoints,
        "lead_s": args.lead_s,
        "budget_s": args.budget_s,
    }
    flights = []
    for seed in (int(s) for s in args.seeds.split(",")):
        for presolve in (False, True):
            row = fly(args.waypoints, seed, presolve, args.lead_s, args.budget_s)
            flights.append(row)
            print(
                f"seed {seed} presolve {presolve}: flight {row['flight_time_s']:.2f} s, "
                f"success {row['success']}, stopped {row['stopped_cycles']}/{row['warm_cycles']}; "
                f"passage cycles: {row['passage_iterations_median']:.0f} iterations, "
                f"{row['passage_ms_median']:.0f} ms median "
                f"(max {row['passage_ms_max']:.0f}); warm median {row['warm_ms_median']:.1f} ms, "
                f"p99 {row['warm_ms_p99']:.0f} ms; pre-solves {row['presolves']}, "
                f"{row['presolve_ms_median'] or 0:.0f} ms median (max {row['presolve_ms_max'] or 0:.0f})",
                flush=True,
            )
    record["flights"] = flights
    write_record(record, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
