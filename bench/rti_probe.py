"""Replay the thesis mission's warm solves with CasADi's SQP method and other QP solvers.

The shipped controller flies the thesis mission (budget off); every warm solve's
arguments are recorded. A sample of them is re-solved by ``sqpmethod`` with the
given QP solver and iteration cap (one iteration: a real-time iteration from the
shifted plan), on the same NLP. Printed per solver: thread CPU time per solve,
iterations, the defect left (max |g|), the largest duration change against IPOPT's
solution and the statuses.

    .venv/bin/python -m bench.rti_probe --qp daqp --iterations 1 --samples 12
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import Any

import casadi as ca
import numpy as np

QP_OPTIONS = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 4000}},
    "qpoases": {"printLevel": "none", "sparse": True},
}


class _Recorder:
    """Stands in for an NLP's solver: records every call's arguments and IPOPT's answer."""

    def __init__(self, solver: ca.Function, ocp: Any, calls: list) -> None:
        self.solver, self.ocp, self.calls = solver, ocp, calls

    def __call__(self, **args: Any) -> dict:
        out = self.solver(**args)
        self.calls.append((self.ocp, dict(args), np.asarray(out["x"]).ravel()))
        return out

    def stats(self) -> dict:
        return self.solver.stats()


def main(argv: list[str] | None = None) -> int:
    """Fly, record, replay with sqpmethod; print the comparison."""
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import run_closed_loop

    parser = argparse.ArgumentParser(prog="bench.rti_probe", description=__doc__.split("\n\n")[0])
    parser.add_argument("--qp", default="daqp", help="qrqp, osqp, qpoases, daqp, proxqp, ...")
    parser.add_argument("--iterations", type=int, default=1, help="SQP iterations per solve")
    parser.add_argument("--samples", type=int, default=12, help="warm solves replayed")
    args = parser.parse_args(argv)
    cfg = load_config()
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    ctrl = VhMpc(cfg, cfg.mission)
    ctrl.prepare()
    calls: list = []
    nlps = {}
    for ocp in ctrl.problems:
        holder: dict = {}
        ocp._nlpsol = lambda nlp, _h=holder: _h.setdefault("nlp", nlp)  # capture the NLP on rebuild
        solver = ocp._solver
        ocp._build()
        del ocp._nlpsol
        nlps[id(ocp)] = holder["nlp"]
        ocp._solver = _Recorder(solver, ocp, calls)
    run_closed_loop(cfg, cfg.mission, max_time_s=30.0, controller=ctrl)
    warm = [c for c in calls if c[0].settings.warm_start]
    opts = {
        "qpsol": args.qp,
        "qpsol_options": {**QP_OPTIONS.get(args.qp, {}), "error_on_fail": False},
        "max_iter": args.iterations,
        "print_time": False,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "error_on_fail": False,
    }
    solvers: dict = {}
    rows, statuses = [], set()
    for ocp, kw, ipopt_x in warm[:: max(1, len(warm) // args.samples)]:
        if id(ocp) not in solvers:
            solvers[id(ocp)] = ca.nlpsol("sqp", "sqpmethod", nlps[id(ocp)], opts)
        sqp = solvers[id(ocp)]
        start = time.thread_time()
        out = sqp(**kw)
        cpu = time.thread_time() - start
        stats = sqp.stats()
        k = ocp.settings.n_phases
        x = np.asarray(out["x"]).ravel()
        rows.append((cpu, stats.get("iter_count", -1), np.max(np.abs(np.asarray(out["g"]))),
                     np.max(np.abs(x[:k] - ipopt_x[:k]))))  # fmt: skip
        statuses.add(str(stats.get("return_status")))
    a = np.array(rows, float)
    print(
        f"{args.qp}, {args.iterations} SQP iteration(s), {len(rows)} solves: CPU median "
        f"{1e3 * np.median(a[:, 0]):.2f} ms (IPOPT on the same solves: see bench.json solve_cpu_ms), "
        f"iterations median {np.median(a[:, 1]):.0f}, max|g| median {np.median(a[:, 2]):.1e} "
        f"(max {a[:, 2].max():.1e}), |dT| vs IPOPT median {np.median(a[:, 3]):.3f} s, statuses {statuses}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
