"""Run the benchmark: the thesis mission closed loop, per method in its own process.

Methods (each run in a fresh subprocess, so its peak resident memory is its own):

- ``vhmpc``: the product's default controller, the full mission at W = 0, at
  the admissible random disturbance W = 1 (all components, seed 1) and at W = 2
  (success only is asked there; its solve times are pooled all the same), and on two
  16-waypoint random missions at W = 0;
- ``vhmpc-box``: the same flights with the next target in a box of ``BOX_M``
  (``mpc.next_target_box_m``, opt-in);
- ``reference``: look-ahead over all remaining waypoints, every phase at N nodes,
  solved to full convergence (tol 1e-8, no wall-time budget) every cycle; W = 0, 1;
- ``naive`` and ``rockit`` (bench/baselines.py): W = 0, capped at ``--cycles``
  cycles (a solve takes seconds), so their solve statistics cover those cycles.

``DIR/bench.json`` holds ``machine``, ``methods`` (per method: ``solve_ms``
{median, p95, p99, max}, ``iterations_median``, ``deadline_misses``, ``success``,
``flight_time_s``, ``peak_rss_mb``, pooled over the method's runs, with each run
under ``runs``), ``ratios`` and ``targets``. Solves are instantaneous in simulated
time; their wall time is measured and a solve longer than the cycle is a miss.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import gc
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

METHODS = ("vhmpc", "vhmpc-box", "reference", "naive", "rockit", "fatrop")
BOX_M = 0.1  # vhmpc-box: mpc.next_target_box_m (docs/performance.md, "The next target in a box")
BASELINE_CYCLES = 40
DISTURBANCE_SEED = 1
ADMISSIBLE_W = 1.0
SUCCESS_W = 2.0
MAX_TIME_S = 30.0

# name: (W, capped to --cycles, mission: "thesis" or "random16-SEED", 16 random waypoints)
RUNS = {
    "vhmpc": (
        (0.0, False, "thesis"),
        (ADMISSIBLE_W, False, "thesis"),
        (SUCCESS_W, False, "thesis"),
        (0.0, False, "random16-1"),
        (0.0, False, "random16-2"),
    ),
    "reference": ((0.0, False, "thesis"), (ADMISSIBLE_W, False, "thesis")),
    "naive": ((0.0, True, "thesis"),),
    "rockit": ((0.0, True, "thesis"),),
    "fatrop": ((0.0, True, "thesis"),),
}
RUNS["vhmpc-box"] = RUNS["vhmpc"]  # the same flights with the next target in a box (opt-in)


def mission_of(name: str, cfg: Any) -> Any:
    """Return the mission a run names: the thesis mission, or random16-SEED."""
    if name == "thesis":
        return cfg.mission
    from bench.length_sweep import random_mission

    return random_mission(16, int(name.split("-")[1]))


def _stopped(report: Any) -> bool:
    """Return True for a cycle whose solve ended without a converged plan (budget, cap or failure)."""
    return report.status is not None and (report.fallback or not report.status.usable)


def _percentiles(values_ms: np.ndarray) -> dict[str, float]:
    from vhmpc_ros.tools.simulation import percentiles

    return percentiles(values_ms)


def run_method(method: str, cycles: int) -> dict[str, Any]:
    """Fly every run of one method in this process; return its record."""
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import disturbance_from_args, run_closed_loop

    cfg = load_config()
    if method == "reference":  # every remaining phase, however many
        cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, lookahead_phases=50))
    elif method == "vhmpc-box":
        cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, next_target_box_m=BOX_M))
    runs, all_ms, all_iters, all_cpu, cold_ms = [], [], [], [], []
    stopped = [0, 0]  # warm cycles stopped, warm cycles
    steal0 = _steal_s()
    first_cycles_ms = []
    for bound, capped, mission_name in RUNS[method]:
        mission = mission_of(mission_name, cfg)
        if method in ("naive", "rockit"):
            from bench.baselines import make_controller

            ctrl = make_controller(method, cfg)
        elif method == "fatrop":
            from vhmpc_ros.core.backends import make_backend

            ctrl = VhMpc(cfg, backend=make_backend("fatrop"))
        else:
            from vhmpc_ros.core.controller import FAST_PROFILE, REFERENCE_PROFILE

            ctrl = VhMpc(cfg, profile=REFERENCE_PROFILE if method == "reference" else FAST_PROFILE)
        disturbance = disturbance_from_args(
            cfg, bound, "random" if bound > 0 else "none", "all", DISTURBANCE_SEED
        )
        cpu_ms = _time_cpu(ctrl)
        max_time = (cycles - 0.5) * cfg.mpc.cycle_period_s if capped else MAX_TIME_S
        start = time.perf_counter()
        result = run_closed_loop(cfg, mission, disturbance=disturbance, max_time_s=max_time, controller=ctrl)
        _release(ctrl)
        summary = result.summary()
        solve_ms = result.solve_times_ms(cold=False)  # the cycles' solves
        cold_ms.extend(result.solve_times_ms(cold=True).tolist())
        iters = [r.iterations for r in result.reports if r.status is not None and not r.fallback]
        all_ms.extend(solve_ms.tolist())
        all_cpu.extend(c for c, cold in cpu_ms if not cold)
        all_iters.extend(iters)
        warm = [r for r in result.reports if r.status is not None and not r.cold]
        run_stopped = sum(map(_stopped, warm))
        stopped[0] += run_stopped
        stopped[1] += len(warm)
        if bound == 0.0 and mission_name == "thesis":
            first_cycles_ms = solve_ms[:cycles].tolist()
        runs.append(
            {
                "mission": mission_name,
                "disturbance_bound": bound,
                "disturbance": {"profile": "random" if bound > 0 else "none", "components": "all"},
                "seed": DISTURBANCE_SEED,
                "capped_cycles": cycles if capped else None,
                "cycles": summary["cycles"],
                "solve_ms": summary["warm_solve_ms"],
                "cold_solve_ms": summary["cold_solve_ms"],
                "solve_cpu_ms": _percentiles(np.asarray([c for c, cold in cpu_ms if not cold])),
                "iterations_median": summary["iterations_median"],
                "stopped_pct": 100.0 * run_stopped / max(len(warm), 1),
                "deadline_misses": summary["deadline_misses"],
                "success": summary["success"] if not capped else None,
                "captured": result.captured,
                "flight_time_s": summary["flight_time_s"] if result.captured else None,
                "fallbacks": summary["fallbacks"],
                "solver_failures": summary["solver_failures"],
                "final_error_m": summary["final_error_m"],
                "wall_time_s": time.perf_counter() - start,
            }
        )
    capped_any = any(c for _, c, _ in RUNS[method])
    nominal = runs[0]
    ms = np.asarray(all_ms)
    every = np.concatenate([ms, np.asarray(cold_ms)])
    return {
        "solve_ms": _percentiles(ms),
        "solve_ms_samples": [round(float(v), 4) for v in ms],  # bench/figures.py draws their distribution
        # Cold solves run from straight lines with their own budget: a mission's first,
        # as it starts (the vehicle at rest), and restarts after a long hover.
        "cold_solve_ms": cold_ms,
        "solve_ms_with_cold": _percentiles(every),
        "solve_cpu_ms": _percentiles(np.asarray(all_cpu)),
        "iterations_median": float(np.median(all_iters)) if all_iters else 0.0,
        # Warm cycles whose solve ended without a converged plan: stopped by the budget
        # or the iteration cap (a feasible enough iterate may still be flown) or failed.
        "stopped_pct": 100.0 * stopped[0] / max(stopped[1], 1),
        "deadline_misses": int(np.sum(every > cfg.mpc.cycle_period_s * 1e3)),
        "success": None if capped_any else all(r["success"] for r in runs),
        "flight_time_s": nominal["flight_time_s"],
        "solves": int(every.size),
        f"solve_ms_first_{cycles}_cycles_w0": _percentiles(np.asarray(first_cycles_ms)),
        # CPU time the hypervisor gave to other guests while this method ran (both cores).
        "cpu_steal_s": _steal_s() - steal0,
        "runs": runs,
    }


def _release(ctrl: Any) -> None:
    """Free a flown controller's NLPs now, not inside a timed solve of the next flight.

    The timing wrapper of ``_time_cpu`` makes a reference cycle (controller ->
    wrapper -> bound method -> controller), so only the cyclic collector frees the
    controller, whenever it next runs: measured, 25-117 ms inside a later solve.
    """
    ctrl.__dict__.pop("cycle", None)
    gc.collect()


def _steal_s() -> float:
    """Return the machine's accumulated steal time [s] (/proc/stat; 0 when unknown)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return float(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _time_cpu(ctrl: Any) -> list[tuple[float, bool]]:
    """Record (thread CPU time [ms], cold) of every cycle that solved (less sensitive to other load)."""
    samples: list[tuple[float, bool]] = []
    cycle = ctrl.cycle

    def timed(t_s: float, x: np.ndarray) -> Any:
        start = time.thread_time()
        report = cycle(t_s, x)
        if report.status is not None:
            samples.append(((time.thread_time() - start) * 1e3, report.cold))
        return report

    ctrl.cycle = timed
    return samples


def _peak_rss_mb() -> float:
    """Return this process' peak resident set size (VmHWM) [MB]."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _worker(method: str, cycles: int, out: Path) -> int:
    record = run_method(method, cycles)
    record["peak_rss_mb"] = _peak_rss_mb()
    out.write_text(json.dumps(record, indent=1))
    return 0


def write_record(record: dict[str, Any], out: Path) -> None:
    """Stamp ``record["machine"]`` with the load average at the end and write it to out as JSON."""
    record["machine"]["load_average_end"] = list(os.getloadavg())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1) + "\n")


def machine_info() -> dict[str, Any]:
    """Return what the numbers were measured on."""
    import casadi

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    commit = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "cpu_model": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "casadi": casadi.__version__,
        "platform": platform.platform(),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "load_average_start": list(os.getloadavg()),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": commit or None,
    }


def _ratio(num: float | None, den: float | None) -> float | None:
    if num is None or den is None or den <= 0:
        return None
    return float(num) / float(den)


def derived(methods: dict[str, Any], cycles: int, cycle_ms: float) -> tuple[dict, dict]:
    """Return (ratios, targets) from the methods measured in this run."""
    first = f"solve_ms_first_{cycles}_cycles_w0"
    ratios: dict[str, float | None] = {}
    v = methods.get("vhmpc")
    ref = methods.get("reference")
    for base in ("naive", "rockit"):
        b = methods.get(base)
        if v and b:
            ratios[f"{base}_over_vhmpc_median"] = _ratio(b["solve_ms"]["median"], v["solve_ms"]["median"])
            ratios[f"{base}_over_vhmpc_median_same_cycles"] = _ratio(b[first]["median"], v[first]["median"])
    box = methods.get("vhmpc-box")
    if box and ref:
        ratios["flight_time_box_vs_reference"] = _ratio(box["flight_time_s"], ref["flight_time_s"])
    if v and ref:
        ratios["flight_time_vs_reference"] = _ratio(v["flight_time_s"], ref["flight_time_s"])
        ratios["reference_over_vhmpc_median"] = _ratio(ref["solve_ms"]["median"], v["solve_ms"]["median"])
    targets: dict[str, Any] = {}
    if v:
        targets = {
            "zero_deadline_misses": v["deadline_misses"] == 0,
            "median_le_10ms": v["solve_ms"]["median"] <= 10.0,
            "p99_le_30ms": v["solve_ms"]["p99"] <= 30.0,
            "p99_with_cold_ms": v["solve_ms_with_cold"]["p99"],
            "cold_solves": len(v["cold_solve_ms"]),
            "success_w1_w2": bool(v["success"]),
            "peak_rss_le_300mb": v.get("peak_rss_mb", 1e9) <= 300.0,
            "cycle_ms": cycle_ms,
        }
        r_naive = ratios.get("naive_over_vhmpc_median_same_cycles")
        r_rockit = ratios.get("rockit_over_vhmpc_median_same_cycles")
        ft = ratios.get("flight_time_vs_reference")
        targets["ge_20x_naive_median"] = None if r_naive is None else r_naive >= 20.0
        targets["faster_than_rockit"] = None if r_rockit is None else r_rockit > 1.0
        targets["flight_time_within_3pct_of_reference"] = None if ft is None else abs(ft - 1.0) <= 0.03
        # The real-time goals: every cycle solved, fast enough to leave the core to others.
        targets["median_le_3ms"] = v["solve_ms"]["median"] <= 3.0
        targets["p99_le_15ms"] = v["solve_ms"]["p99"] <= 15.0
        targets["stopped_le_1pct"] = v.get("stopped_pct", 100.0) <= 1.0
        targets["flight_time_within_1pct_of_reference"] = None if ft is None else abs(ft - 1.0) <= 0.01
        targets["ge_300x_rockit_median"] = None if r_rockit is None else r_rockit >= 300.0
    return ratios, targets


def run(out_dir: Path, methods: tuple[str, ...], cycles: int, log: Any = sys.stderr) -> dict[str, Any]:
    """Run every method in its own subprocess and write out_dir/bench.json; return it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # one thread: MUMPS' small fronts lose to threading
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    root = Path(__file__).resolve().parent.parent
    env["PYTHONPATH"] = os.pathsep.join([str(root)] + [p for p in [env.get("PYTHONPATH")] if p])
    info = machine_info()
    info["openblas_num_threads"] = env["OPENBLAS_NUM_THREADS"]
    results: dict[str, Any] = {}
    bench_start = time.perf_counter()
    for k, method in enumerate(methods, start=1):
        part = out_dir / f".{method}.json"
        start = time.perf_counter()
        # No ETA: the methods' costs differ by orders of magnitude.
        elapsed = f"elapsed {start - bench_start:.0f} s"
        print(f"vhmpc bench: method {k}/{len(methods)} {method} ({elapsed}) ...", file=log, flush=True)
        cmd = [sys.executable, "-m", "bench.run_bench", "--worker", method, "--cycles", str(cycles)]
        proc = subprocess.run(cmd + ["--out", str(part)], env=env, cwd=root, check=False)
        if proc.returncode != 0 or not part.is_file():
            results[method] = {"error": f"worker exited with status {proc.returncode}"}
            continue
        results[method] = json.loads(part.read_text())
        results[method]["bench_wall_time_s"] = time.perf_counter() - start
        part.unlink()
        s = results[method]["solve_ms"]
        print(
            f"vhmpc bench: {method}: median {s['median']:.1f} ms, p99 {s['p99']:.1f} ms, "
            f"max {s['max']:.1f} ms, {results[method]['peak_rss_mb']:.0f} MB",
            file=log,
            flush=True,
        )
    info["load_average_end"] = list(os.getloadavg())
    ok = {k: v for k, v in results.items() if "error" not in v}
    ratios, targets = derived(ok, cycles, 100.0)
    record = {
        "machine": info,
        "mission": "thesis mission (config/vhmpc.yaml), default configuration",
        "notes": {
            "runs": "vhmpc: thesis mission at W=0, 1, 2 (random, all components, seed 1) and two "
            "16-waypoint random missions (bench.length_sweep.random_mission, seeds 1, 2) at W=0; "
            f"vhmpc-box: the same flights with mpc.next_target_box_m = {BOX_M} m; "
            f"reference: W=0, 1; naive, rockit, fatrop: W=0, first {cycles} cycles only",
            "stopped_pct": "warm cycles whose solve ended without a converged plan (budget, iteration "
            "cap or failure), pooled over the method's runs",
            "pooling": "solve_ms, iterations_median, deadline_misses pool every run of a method; "
            "flight_time_s is the W=0 run's",
            "cold": "solve_ms covers the cycles' warm-started solves; cold solves (a mission's first, "
            "from straight lines as the vehicle waits at the start, and restarts after a long hover) "
            "are listed in cold_solve_ms and pooled in solve_ms_with_cold; deadline_misses counts both",
            "solve_cpu_ms": "thread CPU time of the same cycles: what a solve costs when other "
            "processes do not take the core",
            "ratios": "*_same_cycles compares the first cycles of the W=0 runs",
        },
        "methods": results,
        "ratios": ratios,
        "targets": targets,
    }
    from bench.figures import write_figures

    record["figures"] = [p.name for p in write_figures(record, out_dir)]
    (out_dir / "bench.json").write_text(json.dumps(record, indent=1) + "\n")
    return record


def table(record: dict[str, Any]) -> str:
    """Return the README's Markdown table of one bench.json."""
    head = (
        "| method | median ms | p95 ms | p99 ms | max ms | CPU median ms | iter. median | stopped % "
        "| misses | success | flight s | RSS MB |"
    )
    rows = [head, "|" + "---|" * 12]
    for name, m in record["methods"].items():
        if "error" in m:
            continue
        s = m["solve_ms"]
        ft = "—" if m["flight_time_s"] is None else f"{m['flight_time_s']:.2f}"
        ok = "—" if m["success"] is None else ("yes" if m["success"] else "no")
        rows.append(
            f"| {name} | {s['median']:.1f} | {s['p95']:.1f} | {s['p99']:.1f} | {s['max']:.0f} | "
            f"{m['solve_cpu_ms']['median']:.1f} | {m['iterations_median']:.0f} | "
            f"{m.get('stopped_pct', 0.0):.1f} | "
            f"{m['deadline_misses']}/{m['solves']} | {ok} | {ft} | "
            f"{m['peak_rss_mb']:.0f} |"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (or, with --worker, one method of it)."""
    parser = argparse.ArgumentParser(prog="vhmpc bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="directory for bench.json")
    parser.add_argument(
        "--methods", default=",".join(METHODS), help="comma-separated subset of " + ",".join(METHODS)
    )
    parser.add_argument(
        "--cycles", type=int, default=BASELINE_CYCLES, help="cycles flown by naive and rockit"
    )
    parser.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        return _worker(args.worker, args.cycles, args.out)
    methods = tuple(m for m in args.methods.split(",") if m)
    unknown = set(methods) - set(METHODS)
    if unknown:
        parser.error(f"unknown methods: {sorted(unknown)}")
    record = run(args.out, methods, args.cycles)
    print(table(record))
    print(json.dumps({"ratios": record["ratios"], "targets": record["targets"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
