"""A long survey flown to the end: the real ``planner`` and ``plant`` over DDS, lockstep.

A lawnmower of N poses (default 200: rows of 5 points 2 m apart, flown to and fro at 2 m
altitude, resting at the last) is published to an idle planner and flown until the
planner reports the final state captured. Recorded: whether it was captured, the flight
time, the planner's peak RSS (VmHWM, sampled while it flies), its NLP count, the cycles by
source (solved / previous plan / brake), the largest flown tilt, and any non-finite setpoint.

    .venv/bin/python -m bench.long_mission --out bench/results/faults/long
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from vhmpc_ros.core.params import Mission


def lawnmower(n_poses: int, spacing_m: float = 2.0, per_row: int = 5, altitude_m: float = 2.0) -> Mission:
    """Return a survey of n_poses: rows of per_row points spacing_m apart, to and fro; rests at the end."""
    rows, cols = np.divmod(np.arange(n_poses), per_row)
    cols = np.where(rows % 2 == 0, cols, per_row - 1 - cols)
    points = np.column_stack([spacing_m * (cols + 1), spacing_m * rows, np.full(n_poses, altitude_m)])
    return Mission(points[:-1], points[-1], 0.0)


def peak_rss_mb(pid: int) -> float:
    """Return a process's peak resident set size (VmHWM) [MB]."""
    with open(f"/proc/{pid}/status") as f:
        line = next(row for row in f if row.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024.0


def fly(n_poses: int, timeout_s: float) -> dict[str, Any]:
    """Fly a lawnmower of n_poses to capture (or the timeout); return the record."""
    from bench.kill_sweep import Flight

    flight = Flight(lockstep=True, plant_args=[])
    mission = lawnmower(n_poses)
    flight.watcher.mission = mission
    start = time.monotonic()
    rss_mb = 0.0
    try:
        flight.start_mission()
        pid = flight.procs["planner"].popen.pid

        def captured() -> bool:
            nonlocal rss_mb
            rss_mb = max(rss_mb, peak_rss_mb(pid))
            report = flight.watcher.mission_report(1)
            return report is not None and report.get("phase") == "captured"

        error = None
        try:
            flight.wait(captured, timeout_s, "the survey captured")
        except RuntimeError as exc:
            error = str(exc)
        report = flight.watcher.mission_report(1) or {}
        rss_mb = max(rss_mb, peak_rss_mb(pid))
        statuses = [v for v in flight.watcher.planner if v.get("mission_id") == "1"]
        _, states = flight.odometry()
    finally:
        codes = flight.close()
    return {
        "n_poses": n_poses,
        "captured": report.get("phase") == "captured",
        "error": error,
        "flight_time_s": float(report.get("capture_time_s", "nan"))
        - float(report.get("mission_start_s", "nan")),
        "active_waypoint": int(report.get("active_waypoint", -1)),
        "planner_peak_rss_mb": rss_mb,
        "nlps": int(report.get("nlps", -1)),
        "mission_build_s": float(report.get("mission_build_s", "nan")),
        "cycles_by_source": dict(collections.Counter(v.get("source") for v in statuses)),
        "max_n_phases": max((int(v.get("n_phases", 0)) for v in statuses), default=0),
        "max_tilt_rad": float(np.max(np.abs(states[:, 6:8]))) if len(states) else math.nan,
        "setpoints": flight.setpoints_seen,
        "nonfinite_setpoints": flight.nonfinite_setpoints,
        "exit_codes": codes,
        "wall_time_s": time.monotonic() - start,
    }


def main(argv: list[str] | None = None) -> int:
    """Fly the survey; write long_mission.json under --out."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/faults/long"))
    parser.add_argument("--poses", type=int, default=200)
    parser.add_argument("--timeout-s", type=float, default=1200.0, help="wall time allowed for the flight")
    args = parser.parse_args(argv)
    load_start = os.getloadavg()
    record = fly(args.poses, args.timeout_s)
    record["loadavg_start"], record["loadavg_end"] = load_start, os.getloadavg()
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "long_mission.json"
    path.write_text(json.dumps(record, indent=2))
    print(json.dumps(record, indent=2))
    print(f"wrote {path}")
    return 0 if record["captured"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
