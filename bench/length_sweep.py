"""Solve time, stopped cycles and memory against mission length: lawnmower surveys of n waypoints.

Each length flies in its own subprocess (so its peak resident memory is its own)
with the shipped controller and budget (``config/vhmpc.yaml``): beyond
``WINDOW_PHASES`` targets it solves a sliding window of that many phases, so the
cost of a cycle should not grow with n. Where it is affordable (``--reference-max``
waypoints) the same mission is flown again with the converged full look-ahead
(every remaining phase, ``REFERENCE_PROFILE``, no budget) for the flight-time
ratio.

    .venv/bin/python -m bench.length_sweep --out runs/length_sweep

writes ``length_sweep.json`` (per length: solve_ms {median, p95, p99, max}, thread
CPU ms, stopped %, fallback %, iterations, NLPs built, prepare time, peak RSS,
flight time and success; the reference's flight time; the machine's load) and
``length_sweep.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

LENGTHS = (2, 4, 8, 16, 32, 64, 200)
ROW_LENGTH_M = 12.0
ROW_SPACING_M = 4.0
POINTS_PER_ROW = 4  # waypoints every ROW_LENGTH_M / 3 along a row
ALTITUDE_M = 3.0


def lawnmower(n: int):
    """Return a survey of n waypoints: rows along x, alternating direction, then rest at the start.

    Rows of ``POINTS_PER_ROW`` waypoints, ``ROW_LENGTH_M`` long and ``ROW_SPACING_M``
    apart at ``ALTITUDE_M``; the final rest point is (0, -ROW_SPACING_M, ALTITUDE_M).
    """
    from vhmpc_ros.core.params import Mission

    xs = np.linspace(0.0, ROW_LENGTH_M, POINTS_PER_ROW)
    points = []
    for i in range(n):
        row, col = divmod(i, POINTS_PER_ROW)
        x = xs[col] if row % 2 == 0 else xs[-1 - col]
        points.append([x, row * ROW_SPACING_M, ALTITUDE_M])
    return Mission(np.array(points), np.array([0.0, -ROW_SPACING_M, ALTITUDE_M]))


def random_mission(n: int, seed: int):
    """Return n waypoints drawn uniformly in [-10, 10]^2 x [2, 8] m (seeded), final rest at (0, 0, 3)."""
    from vhmpc_ros.core.params import Mission

    rng = np.random.default_rng(seed)
    wps = np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(2, 8, n)])
    return Mission(wps, np.array([0.0, 0.0, 3.0]))


def fly(n: int, reference: bool, max_time_s: float, budget_s: float | None = None) -> dict[str, Any]:
    """Fly one lawnmower mission in this process; return its record.

    ``budget_s``: the warm solves' wall-time budget (None: the config's; 0: none,
    so that the flight and its iteration counts do not depend on the machine's load).
    """
    from bench.run_bench import _peak_rss_mb, _stopped, _time_cpu
    from vhmpc_ros.core.controller import FAST_PROFILE, REFERENCE_PROFILE, VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import percentiles, run_closed_loop

    cfg = load_config()
    if budget_s is not None:
        cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=budget_s))
    if reference:  # every remaining phase, converged, no budget
        mpc = dataclasses.replace(cfg.mpc, lookahead_phases=50, solve_budget_s=0.0)
        cfg = dataclasses.replace(cfg, mpc=mpc)
    mission = lawnmower(n)
    ctrl = VhMpc(cfg, mission, profile=REFERENCE_PROFILE if reference else FAST_PROFILE)
    start = time.perf_counter()
    ctrl.prepare()
    prepare_s = time.perf_counter() - start
    cpu = _time_cpu(ctrl)
    result = run_closed_loop(cfg, mission, max_time_s=max_time_s, controller=ctrl)
    summary = result.summary()
    warm = [r for r in result.reports if r.status is not None and not r.cold]
    iters = [r.iterations for r in warm]
    return {
        "waypoints": n,
        "reference": reference,
        "success": summary["success"],
        "flight_time_s": summary["flight_time_s"],
        "cycles": len(warm),
        "solve_ms": summary["warm_solve_ms"],
        "cold_solve_ms": summary["cold_solve_ms"],
        "solve_cpu_ms": percentiles(np.asarray([c for c, cold in cpu if not cold])),
        "stopped_pct": 100.0 * sum(map(_stopped, warm)) / max(len(warm), 1),
        "fallback_pct": 100.0 * sum(r.fallback for r in warm) / max(len(warm), 1),
        "iterations_median": float(np.median(iters)) if iters else 0.0,
        "deadline_misses": summary["deadline_misses"],
        "nlps": len(ctrl.problems),
        "largest_window_phases": max(r.n_phases for r in result.reports),
        "prepare_s": prepare_s,
        "peak_rss_mb": _peak_rss_mb(),
        "wall_time_s": time.perf_counter() - start,
    }


def run(
    out_dir: Path,
    lengths: tuple[int, ...],
    reference_max: int,
    budget_s: float | None = None,
    log: Any = sys.stderr,
) -> dict:
    """Fly every length (and the affordable references) in subprocesses; write the JSON and figure."""
    from bench.run_bench import machine_info

    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    root = Path(__file__).resolve().parent.parent
    env["PYTHONPATH"] = os.pathsep.join([str(root)] + [p for p in [env.get("PYTHONPATH")] if p])
    info = machine_info()
    rows, refs = [], {}
    jobs = [(n, False) for n in lengths] + [(n, True) for n in lengths if n <= reference_max]
    record: dict = {}
    for n, reference in jobs:
        part = out_dir / f".{n}-{int(reference)}.json"
        cmd = [sys.executable, "-m", "bench.length_sweep", "--worker", str(n), "--out", str(part)]
        cmd += ["--reference"] if reference else []
        cmd += [] if budget_s is None else ["--budget-s", str(budget_s)]
        print(f"length sweep: {n} waypoints{' (reference)' if reference else ''} ...", file=log, flush=True)
        proc = subprocess.run(cmd, env=env, cwd=root, check=False)
        if proc.returncode != 0 or not part.is_file():
            rec = {"waypoints": n, "reference": reference, "error": f"worker exit {proc.returncode}"}
        else:
            rec = json.loads(part.read_text())
            part.unlink()
            print(
                f"  median {rec['solve_ms']['median']:.1f} ms, p99 {rec['solve_ms']['p99']:.1f}, "
                f"stopped {rec['stopped_pct']:.1f} %, flight {rec['flight_time_s']:.2f} s, "
                f"{rec['nlps']} NLPs, {rec['peak_rss_mb']:.0f} MB",
                file=log,
                flush=True,
            )
        (refs.__setitem__(n, rec) if reference else rows.append(rec))
        # Written after every flight: a long sweep stopped early keeps what it measured.
        record = _record(info, rows, refs, budget_s)
        (out_dir / "length_sweep.json").write_text(json.dumps(record, indent=1) + "\n")
        figure(record, out_dir / "length_sweep.png")
    return record


def _record(info: dict, rows: list[dict], refs: dict[int, dict], budget_s: float | None) -> dict:
    """Return the sweep's JSON record from the flights so far."""
    from vhmpc_ros.core.controller import WINDOW_PHASES, WINDOW_TERMINAL

    for rec in rows:
        ref = refs.get(rec["waypoints"])
        ok = ref is not None and "error" not in ref and "error" not in rec
        rec["reference_flight_time_s"] = ref["flight_time_s"] if ok else None
        rec["flight_time_vs_reference"] = rec["flight_time_s"] / ref["flight_time_s"] if ok else None
    return {
        "machine": {**info, "load_average_now": list(os.getloadavg())},
        "mission": f"lawnmower: rows of {POINTS_PER_ROW} waypoints over {ROW_LENGTH_M} m, "
        f"{ROW_SPACING_M} m apart at {ALTITUDE_M} m, final rest at (0, -{ROW_SPACING_M}, {ALTITUDE_M})",
        "window": {"phases": WINDOW_PHASES, "terminal": WINDOW_TERMINAL},
        "solve_budget_s": "config" if budget_s is None else budget_s,
        "notes": "solve_ms, stopped_pct over the warm cycle solves; stopped = ended without a converged "
        "plan (budget, iteration cap or failure; a feasible enough early iterate may still be flown); "
        "reference = every remaining phase, tol 1e-8, no budget",
        "lengths": rows,
        "references": list(refs.values()),
    }


def figure(record: dict, path: Path) -> Path:
    """Draw solve time (median, p99), stopped % and RSS against the number of waypoints."""
    from vhmpc_ros.tools.plotting import new_figure, save_figure

    rows = [r for r in record["lengths"] if "error" not in r]
    n = [r["waypoints"] for r in rows]
    fig = new_figure(11.0, 3.8)
    ax_t, ax_s, ax_m = fig.subplots(1, 3)
    ax_t.plot(n, [r["solve_ms"]["median"] for r in rows], "o-", label="median")
    ax_t.plot(n, [r["solve_ms"]["p99"] for r in rows], "s-", label="p99")
    ax_t.plot(n, [r["solve_cpu_ms"]["median"] for r in rows], "^--", label="median, thread CPU")
    ax_t.plot(n, [r["solve_cpu_ms"]["p99"] for r in rows], "v--", label="p99, thread CPU")
    ax_t.set_yscale("log")
    ax_t.set_ylabel("warm solve [ms]")
    ax_t.legend()
    ax_s.plot(n, [r["stopped_pct"] for r in rows], "o-", label="stopped")
    ax_s.plot(n, [r["fallback_pct"] for r in rows], "s-", label="previous plan flown")
    ax_s.set_ylabel("cycles [%]")
    ax_s.legend()
    ax_m.plot(n, [r["peak_rss_mb"] for r in rows], "o-")
    ax_m.axhline(300.0, color="grey", ls=":", label="300 MB")
    ax_m.set_ylabel("peak RSS [MB]")
    ax_m.legend()
    for ax in (ax_t, ax_s, ax_m):
        ax.set_xscale("log")
        ax.set_xlabel("waypoints")
        ax.grid(True, alpha=0.3)
    load = record["machine"]["load_average_start"][0]
    fig.suptitle(f"lawnmower missions, window of {record['window']['phases']} phases (load {load:.1f})")
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    """Run the sweep (or, with --worker N, fly one length)."""
    parser = argparse.ArgumentParser(prog="bench.length_sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--lengths", default=",".join(map(str, LENGTHS)))
    parser.add_argument("--reference-max", type=int, default=16, help="longest mission flown as reference")
    parser.add_argument(
        "--budget-s", type=float, help="warm solve budget [s] (default: config; 0: none, deterministic)"
    )
    parser.add_argument("--figure-from", type=Path, help="only redraw the figure of this length_sweep.json")
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--reference", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        rec = fly(args.worker, args.reference, 30.0 + 6.0 * args.worker, args.budget_s)
        args.out.write_text(json.dumps(rec))
        return 0
    if args.figure_from is not None:
        figure(json.loads(args.figure_from.read_text()), args.out)
        return 0
    lengths = tuple(int(v) for v in args.lengths.split(",") if v)
    record = run(args.out, lengths, args.reference_max, args.budget_s)
    for r in record["lengths"]:
        if "error" not in r:
            ratio = r["flight_time_vs_reference"]
            print(
                f"{r['waypoints']:4d} wp: median {r['solve_ms']['median']:.1f} ms, "
                f"p99 {r['solve_ms']['p99']:.1f}, "
                f"stopped {r['stopped_pct']:.1f} %, RSS {r['peak_rss_mb']:.0f} MB, success {r['success']}, "
                f"flight {r['flight_time_s']:.2f} s" + ("" if ratio is None else f" ({ratio:.4f} x ref)")
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
