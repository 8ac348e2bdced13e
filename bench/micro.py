"""Time small pieces of the controller: building a mission's NLPs, the decayed deviation, the tilt judge.

    .venv/bin/python -m bench.micro --out runs/micro.json

- ``prepare_s``: ``VhMpc.prepare()`` for the thesis mission from nothing, and
  again for a second mission that reuses the first one's NLPs (``reuse_solvers``);
- ``decay_ms``: ``TrackingFeedback.decay`` over the 9 nodes of a first phase,
  against the ``scipy.linalg.expm`` per node it replaced (same result);
- ``tilt_judge_ms``: ``plan_tilt_excess_rad`` on every plan of a budget-free thesis
  flight, one interpolation per phase, against the ``Trajectory.state_at`` per sample
  it replaced (same result);
- ``warm_solve_profile``: where the thread CPU time of a budget-free thesis flight's
  warm cycles goes: the NLP function evaluations (IPOPT's ``t_proc_nlp_*`` statistics),
  the rest of the solver call (IPOPT and MUMPS), and the controller's Python around it
  (guess, multipliers, bounds, unpacking, the tilt judge);
- ``jit`` (with ``--jit``): one two-phase NLP of the thesis mission built with CasADi's
  JIT (the system C compiler through ``compiler: shell``) against the interpreted
  one: build time, and the CPU time of a solve from straight lines and of its function
  evaluations.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def time_prepare() -> dict[str, float]:
    """Return the build time of the thesis mission's NLPs, fresh and reused [s]."""
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    first = VhMpc(cfg, cfg.mission)
    start = time.perf_counter()
    first.prepare()
    fresh = time.perf_counter() - start
    second = VhMpc(cfg, cfg.mission)
    start = time.perf_counter()
    second.reuse_solvers(first)
    second.prepare()
    reused = time.perf_counter() - start
    return {"fresh": fresh, "reused": reused, "nlps": float(len(first.problems))}


def time_decay(repeats: int) -> dict[str, float]:
    """Return the mean time of one decay over 9 nodes, by eigen-decomposition and by expm [ms]."""
    from scipy.linalg import expm

    from vhmpc_ros.core.feedback import TrackingFeedback, yaw_frame_error
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    fb = TrackingFeedback(cfg.vehicle, cfg.limits)
    rng = np.random.default_rng(0)
    x_ref = np.zeros(12)
    x = rng.normal(size=12) * 0.1
    x[8] = 0.0
    times = np.linspace(0.0, 1.5, 9)

    def by_expm() -> np.ndarray:
        err = -yaw_frame_error(x_ref, x)
        return np.array([expm(fb.closed_loop * t) @ err for t in times])

    out: dict[str, float] = {}
    for name, fn in (("eigen", lambda: fb.decay(x_ref, x, times)), ("expm", by_expm)):
        fn()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        out[name] = (time.perf_counter() - start) / repeats * 1e3
    out["max_difference"] = float(np.max(np.abs(fb.decay(x_ref, x, times)[0] - by_expm())))
    return out


def time_tilt_judge(repeats: int) -> dict[str, float]:
    """Return the mean thread CPU time of judging one plan's tilt, vectorised and per sample [ms]."""
    import dataclasses

    from vhmpc_ros.core.controller import TILT_JUDGED_CYCLES, VhMpc, plan_tilt_excess_rad
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    plans = []

    def keep(t_s: float, ctrl: VhMpc, report: Any) -> None:
        if report.source.value == "solved":  # a new plan; it starts at the measured state
            plans.append((ctrl.plan, ctrl.plan.states[0, 0].copy()))

    run_closed_loop(cfg, cfg.mission, max_time_s=30.0, progress=keep)
    tilt, horizon_s, recover_s = cfg.limits.tilt_max_rad, TILT_JUDGED_CYCLES * cfg.mpc.cycle_period_s, 0.1

    def per_sample(plan, x0) -> float:  # what plan_tilt_excess_rad did before
        t_end = plan.t0_s + min(horizon_s, plan.end_time_s - plan.t0_s)
        times = np.append(np.arange(plan.t0_s, t_end, 0.01), t_end)
        start_box = max(tilt, float(np.max(np.abs(x0[6:8]))))
        return max(
            float(np.max(np.abs(plan.state_at(float(t))[6:8])))
            - (start_box if t < plan.t0_s + recover_s else tilt)
            for t in times
        )

    out: dict[str, float] = {"plans": float(len(plans))}
    results = {}
    for name, fn in (
        ("vectorised", lambda p, x: plan_tilt_excess_rad(p, x, tilt, horizon_s, recover_s)),
        ("per_sample", per_sample),
    ):
        start = time.thread_time()
        for _ in range(repeats):
            results[name] = [fn(p, x) for p, x in plans]
        out[name] = (time.thread_time() - start) / (repeats * len(plans)) * 1e3
    out["max_difference"] = float(np.max(np.abs(np.subtract(results["vectorised"], results["per_sample"]))))
    return out


def profile_warm_solves() -> dict[str, Any]:
    """Return the CPU split of a budget-free thesis flight's warm cycles [ms: medians, totals]."""
    import dataclasses

    from vhmpc_ros.core import ocp as ocp_module
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    calls: list[dict[str, float]] = []
    cycles: list[tuple[float, int]] = []  # (thread CPU of the cycle [ms], solver calls in it)
    replays: list[tuple[Any, tuple, dict]] = []  # the first warm solves, to replay with 0 and 1 iterations
    solve, cycle = ocp_module.WaypointOcp.solve, VhMpc.cycle

    def timed_solve(self: Any, *args: Any, **kwargs: Any) -> Any:
        inner = self._solver

        def call(**a: Any) -> Any:
            start = time.thread_time()
            res = inner(**a)
            calls[-1]["solver"] = (time.thread_time() - start) * 1e3
            return res

        calls.append({"warm": float(self.settings.warm_start)})
        if self.settings.warm_start and len(replays) < 40:
            replays.append((self.settings, args, kwargs))
        self._solver = call
        self._solver.stats = inner.stats  # type: ignore[attr-defined]
        start = time.thread_time()
        try:
            sol = solve(self, *args, **kwargs)
        finally:
            self._solver = inner
        stats = inner.stats()
        calls[-1]["solve"] = (time.thread_time() - start) * 1e3
        calls[-1]["functions"] = 1e3 * sum(v for k, v in stats.items() if k.startswith("t_proc_nlp_"))
        calls[-1]["iterations"] = float(sol.iterations)
        return sol

    def timed_cycle(self: Any, t_s: float, x: np.ndarray) -> Any:
        n, start = len(calls), time.thread_time()
        report = cycle(self, t_s, x)
        if report.status is not None and not report.cold:
            cycles.append(((time.thread_time() - start) * 1e3, n))
        return report

    ocp_module.WaypointOcp.solve, VhMpc.cycle = timed_solve, timed_cycle
    try:
        run_closed_loop(cfg, cfg.mission, max_time_s=30.0)
    finally:
        ocp_module.WaypointOcp.solve, VhMpc.cycle = solve, cycle
    bounds = [n for _, n in cycles] + [len(calls)]
    rows = []
    for (cpu_ms, first), end in zip(cycles, bounds[1:], strict=True):
        mine = calls[first:end]
        rows.append(
            {
                "cycle": cpu_ms,
                "functions": sum(c["functions"] for c in mine),
                "solver_rest": sum(c["solver"] - c["functions"] for c in mine),
                "around_solver": sum(c["solve"] - c["solver"] for c in mine),
                "controller": cpu_ms - sum(c["solve"] for c in mine),
                "solves": float(len(mine)),
                "iterations": sum(c["iterations"] for c in mine),
            }
        )
    out: dict[str, Any] = {"warm_cycles": len(rows)}
    for key in rows[0]:
        values = np.array([r[key] for r in rows])
        out[key] = {"median": float(np.median(values)), "total": float(np.sum(values))}
    total = out["cycle"]["total"]
    out["share_of_cycle_cpu"] = {
        k: out[k]["total"] / total for k in ("functions", "solver_rest", "around_solver", "controller")
    }
    solver_ms = out["functions"]["total"] + out["solver_rest"]["total"]
    out["ms_per_iteration"] = solver_ms / out["iterations"]["total"]
    # The same warm solves stopped after 0 and 1 iterations: what a solve costs before its
    # first step (bounds, packing, IPOPT's set-up, the first evaluations, unpacking), and
    # what the first step adds (the KKT matrix's first analysis and factorisation).
    capped: dict[tuple[Any, int], Any] = {}
    for cap in (0, 1):
        cpu = []
        for settings, args, kwargs in replays:
            key = (settings, cap)
            if key not in capped:
                capped_settings = dataclasses.replace(settings, max_iter=cap)
                capped[key] = ocp_module.WaypointOcp(cfg.vehicle, cfg.limits, capped_settings)
            start = time.thread_time()
            capped[key].solve(*args, **kwargs)
            cpu.append((time.thread_time() - start) * 1e3)
        out[f"solve_capped_at_{cap}_iterations_ms"] = {"median": float(np.median(cpu)), "solves": len(cpu)}
    return out


def time_jit(flags: str) -> dict[str, Any]:
    """Return the build time [s] and solve and function CPU [ms] of one NLP, interpreted and JIT."""
    from vhmpc_ros.core.backends import IpoptBackend
    from vhmpc_ros.core.ocp import OcpSettings
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    mission = cfg.mission
    jit = (("jit", True), ("compiler", "shell"), ("jit_options", {"flags": flags.split(), "verbose": False}))
    out: dict[str, Any] = {"flags": flags}
    for name, options in (("interpreted", ()), ("jit", jit)):
        settings = OcpSettings.from_mpc(cfg.mpc, 2, nodes_later_phases=5, extra_options=options)
        start = time.perf_counter()
        ocp = IpoptBackend().build(cfg, settings)
        build_s = time.perf_counter() - start
        start = time.thread_time()
        sol = ocp.solve(np.zeros(12), mission.waypoints_m[:1], mission.final_state(), cfg.mpc.gamma)
        solve_ms = (time.thread_time() - start) * 1e3
        stats = ocp._solver.stats()
        out[name] = {
            "build_s": build_s,
            "solve_cpu_ms": solve_ms,
            "functions_cpu_ms": 1e3 * sum(v for k, v in stats.items() if k.startswith("t_proc_nlp_")),
            "iterations": sol.iterations,
            "cost": sol.cost,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """Run both timings, print them and write the JSON."""
    parser = argparse.ArgumentParser(prog="bench.micro", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=1000)
    parser.add_argument("--jit", metavar="FLAGS", help="also time a JIT-compiled NLP, e.g. --jit=-O1")
    args = parser.parse_args(argv)
    record: dict[str, Any] = {
        "load_average_start": list(os.getloadavg()),
        "prepare_s": time_prepare(),
        "decay_ms": time_decay(args.repeats),
        "tilt_judge_ms": time_tilt_judge(max(1, args.repeats // 100)),
        "warm_solve_profile": profile_warm_solves(),
    }
    if args.jit:
        record["jit"] = time_jit(args.jit)
    record["load_average_end"] = list(os.getloadavg())
    print(json.dumps(record, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
