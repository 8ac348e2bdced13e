"""Odometry gaps mid-mission: lose the plant's odometry for 0.3, 0.6, 1.0 s at 10 times of the thesis mission.

Real ``plant`` and ``planner`` processes over DDS (see :class:`bench.kill_sweep.Flight`). After
the mission's first plan, the plant's ``faults.odom_drop_windows_s`` is set to one window
[t0, t0 + gap] relative to the mission start; the planner then gets no odometry for that
long. Each run is judged on:

- no flip: tilt < 90 deg throughout the flight;
- never beyond the plan's tilt bound (|roll|, |pitch| <= limits.tilt_max_rad) for more than 1 s
  in a row;
- no setpoint that is not finite (counted on the raw cmd_wrench messages);
- the mission completes (the planner reports the final state captured).

It also records what the plant did (failsafe engagements and releases, odometry dropped) and
the planner's diagnostics messages during the gap.

    .venv/bin/python -m bench.odom_gap_sweep --out bench/results/odom_gap_sweep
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

from bench.kill_sweep import Flight, SweepOptions, finish_figure, plant_arguments
from vhmpc_ros.tools.cli_common import eta_text

GAPS_S = (0.3, 0.6, 1.0)
LOCKSTEP_WAIT_S = 30.0  # the plant's wait for a planner answer in lockstep [s, wall time]
STARTS_S = tuple(round(1.0 + 0.9 * k, 1) for k in range(10))  # 1.0, 1.9, ..., 9.1 s into the mission
TILT_BEYOND_MAX_S = 1.0


def longest_run_s(times_s: np.ndarray, mask: np.ndarray) -> float:
    """Return the longest time [s] a boolean mask stays true along sorted sample times."""
    best, start = 0.0, None
    for t, m in zip(times_s, mask):
        if m and start is None:
            start = t
        elif not m and start is not None:
            best, start = max(best, t - start), None
    if start is not None:
        best = max(best, times_s[-1] - start)
    return float(best)


def gap_run(
    mode: str, gap_s: float, start_s: float, bound: float, seed: int, timeout_s: float
) -> dict[str, Any]:
    """Fly the mission with one odometry gap; return the judged run."""
    # The planner is never frozen here: the plant's lockstep wait for its answers may be long, so
    # that a slow answer on a loaded machine is waited for (the kill sweep's 1 s engaged the
    # failsafe mid-flight at load 12-20) and the outcome does not depend on the load.
    plant_args = plant_arguments(bound, SweepOptions(seed=seed)) + [
        "-p",
        f"lockstep_timeout_s:={LOCKSTEP_WAIT_S!r}",
    ]
    flight = Flight(mode == "lockstep", plant_args)
    try:
        t0 = flight.start_mission()
        window = [t0 + start_s, t0 + start_s + gap_s]
        flight.set_plant_windows("faults.odom_drop_windows_s", window)
        window_set_at_s = flight.latest_odom_s()
        flight.wait(lambda: flight.latest_odom_s() >= window[1], timeout_s, "the end of the gap")
        during = {v.get("status", "") + ": " + str(v.get("message", "")) for v in flight.watcher.planner
                  if window[0] <= float(v.get("time_s", "nan") or "nan") <= window[1]}  # fmt: skip

        def captured() -> bool:
            report = flight.watcher.mission_report(1)
            return report is not None and report.get("phase") == "captured"

        completed = True
        try:
            flight.wait(captured, timeout_s, "the mission captured")
        except RuntimeError:
            completed = False
        flight.watcher.spin_for(0.3)
        times, states = flight.odometry()
        keep = times >= t0
        times, states = times[keep], states[keep]
        tilt = np.degrees(np.arccos(np.clip(np.cos(states[:, 6]) * np.cos(states[:, 7]), -1, 1)))
        beyond = np.maximum(np.abs(states[:, 6]), np.abs(states[:, 7])) > flight.cfg.limits.tilt_max_rad
        gaps = np.diff(times)
        report = flight.watcher.mission_report(1) or {}
        result = {
            "gap_s": gap_s,
            "start_s": start_s,
            "window_s": [w - t0 for w in window],
            "window_in_future_when_set": bool(window_set_at_s < window[0]),
            "largest_odometry_gap_s": float(np.max(gaps)) if gaps.size else None,
            "max_tilt_deg": float(np.max(tilt)),
            "longest_beyond_tilt_bound_s": longest_run_s(times, beyond),
            "nonfinite_setpoints": flight.nonfinite_setpoints,
            "setpoints_seen": flight.setpoints_seen,
            "completed": completed,
            "capture_time_s": float(report["capture_time_s"]) - t0 if completed else None,
            "min_altitude_m": float(np.min(states[:, 2])),
            "plant": {
                k: flight.watcher.plant.get(k)
                for k in ("failsafe_engagements", "failsafe_releases", "dropped_odometry", "skipped_s")
            },  # fmt: skip
            "planner_during_gap": sorted(during)[:10],
        }
        result["ok"] = {
            "no_flip": result["max_tilt_deg"] < 90.0,
            "tilt_bound": result["longest_beyond_tilt_bound_s"] <= TILT_BEYOND_MAX_S,
            "finite_setpoints": result["nonfinite_setpoints"] == 0,
            "completed": completed,
        }
        result["passed"] = all(result["ok"].values())
    finally:
        result_codes = flight.close()
    result["exit_codes"] = result_codes
    return result


def figure(results: list[dict[str, Any]], path: Path) -> None:
    """Plot max tilt and flight time per gap start, one line per gap length."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    for i, gap in enumerate(sorted({r["gap_s"] for r in results})):
        rows = [r for r in results if r["gap_s"] == gap and "error" not in r]
        t = [r["start_s"] for r in rows]
        axes[0].plot(t, [r["max_tilt_deg"] for r in rows], "o-", color=f"C{i}", label=f"gap {gap:g} s")
        axes[1].plot(t, [r["longest_beyond_tilt_bound_s"] for r in rows], "o-", color=f"C{i}")
        capture = [np.nan if r["capture_time_s"] is None else r["capture_time_s"] for r in rows]
        axes[2].plot(t, capture, "o-", color=f"C{i}", label=f"gap {gap:g} s")
    axes[0].axhline(90.0, color="k", lw=1, label="flip")
    axes[1].axhline(TILT_BEYOND_MAX_S, color="k", lw=1, ls="--", label="1 s")
    titles = (
        "max tilt [deg]",
        "longest beyond the tilt bound [s]",
        "capture time [s] (missing: not completed)",
    )
    finish_figure(fig, axes, titles, "gap start, into the mission [s]", path)


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; write odom_gap_sweep_<mode>.json and .png under --out."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--out", type=Path, default=Path("bench/results/odom_gap_sweep"))
    parser.add_argument("--gaps", type=float, nargs="+", default=list(GAPS_S))
    parser.add_argument("--starts", type=float, nargs="+", default=list(STARTS_S))
    parser.add_argument("--bound", type=float, default=0.0, help="W (random profile)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout-s", type=float, default=90.0, help="wall time per wait")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] = {"mode": args.mode, "bound": args.bound, "seed": args.seed,
                            "load_average_start": list(os.getloadavg())}  # fmt: skip
    start = time.perf_counter()
    results = []
    for gap in args.gaps:
        for t0 in args.starts:
            try:
                r = gap_run(args.mode, gap, t0, args.bound, args.seed, args.timeout_s)
            except RuntimeError as exc:
                r = {"gap_s": gap, "start_s": t0, "error": str(exc)[-2000:], "passed": False}
            results.append(r)
            shown = {k: r.get(k) for k in ("max_tilt_deg", "longest_beyond_tilt_bound_s", "completed",
                                           "nonfinite_setpoints", "capture_time_s")}  # fmt: skip
            done = eta_text(len(results), len(args.gaps) * len(args.starts), time.perf_counter() - start)
            print(f"[{done}] gap {gap:g} s at {t0:.1f} s: passed={r['passed']} {json.dumps(shown)}"
                  + (f" ERROR {r['error'][-300:]}" if "error" in r else ""), flush=True)  # fmt: skip
    info["load_average_end"] = list(os.getloadavg())
    info["wall_time_s"] = time.perf_counter() - start
    ran = [r for r in results if "error" not in r]
    summary = {
        "info": info,
        "runs": len(results),
        "errors": len(results) - len(ran),
        "passed": sum(r["passed"] for r in results),
        "completed": sum(bool(r.get("completed")) for r in ran),
        "worst_max_tilt_deg": max((r["max_tilt_deg"] for r in ran), default=None),
        "worst_beyond_tilt_bound_s": max((r["longest_beyond_tilt_bound_s"] for r in ran), default=None),
        "nonfinite_setpoints": sum(r["nonfinite_setpoints"] for r in ran),
        "results": results,
    }
    (args.out / f"odom_gap_sweep_{args.mode}.json").write_text(json.dumps(summary, indent=1))
    if ran:
        figure(ran, args.out / f"odom_gap_sweep_{args.mode}.png")
    print(json.dumps({k: v for k, v in summary.items() if k != "results"}))
    return 0 if summary["passed"] == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
