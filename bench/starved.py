"""The realtime thesis flight with the planner starved of CPU: does the vehicle stay upright?

Each flight is ``vhmpc demo`` (planner and plant as two processes over DDS, the wall
clock, the default 30 ms solve budget) while ``--hogs`` busy-loop processes run at the
demo's own priority, so the planner, the plant and DDS get a share of the two cores
instead of all of them. The planner then misses its budget, flies previous plans, and
its setpoint stream has gaps long enough for the plant's failsafe to take over and hand
back. Every flight's record (completion, flight time, max tilt, fallbacks, failsafe
engagements, largest setpoint gap, the load average) goes to the JSON, with a figure::

    .venv/bin/python -m bench.starved --hogs 0,2,4 --repeats 3 --out bench/results/faults/starved

``--in-process`` flies the same stall deterministically instead, in simulated time
(:mod:`vhmpc_ros.tools.stall_sim`: the planner on the CPU only at a repeating pattern
of gaps), with and without the setpoints sent ahead (``command_ahead_s``)::

    .venv/bin/python -m bench.starved --in-process --out bench/results/faults/starved

With ``--record`` each flight is also recorded (``vhmpc demo --record``) and its
handovers are judged from the odometry and the plant's log: who flew the vehicle
(the planner or the plant's failsafe) when its tilt peaked, how long after the last
handover, and the tilt and body rate at every engagement and release.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

TILT_FLIP_RAD = math.pi / 2
_LOG_LINE = re.compile(r"^\[\w+\] \[(?P<stamp>[0-9.]+)\] \[plant\]: failsafe (?P<what>engaged|released)")


def _hog() -> None:
    """Burn one core until terminated."""
    while True:
        pass


def failsafe_spans(plant_log: Path) -> list[tuple[float, float]]:
    """Return the (engaged, released) ROS times [s] of the plant's failsafe from its log (inf: never)."""
    spans: list[tuple[float, float]] = []
    engaged: float | None = None
    for line in plant_log.read_text().splitlines():
        m = _LOG_LINE.match(line)
        if m is None:
            continue
        t = float(m["stamp"])
        if m["what"] == "engaged" and engaged is None:
            engaged = t
        elif m["what"] == "released" and engaged is not None:
            spans.append((engaged, t))
            engaged = None
    if engaged is not None:
        spans.append((engaged, math.inf))
    return spans


def handovers(record: Path, plant_log: Path, after_s: float = 1.0) -> dict[str, Any]:
    """Judge who flew the vehicle when its tilt peaked, from a flight's MCAP record and plant log.

    The log's stamps are ROS time when a line was written; the odometry's, the plant time
    it measured (a late plant integrates a few steps at once, so the two differ by up to
    a tick's catch-up, 0.25 s at most).

    Returns
    -------
    dict
        ``peak``: time [s from the first odometry], tilt [rad] and who flew (``failsafe`` or
        ``planner``) at the largest tilt, and the seconds since the last handover before it;
        ``engagements`` / ``releases``: per handover, tilt [rad] and body-rate norm [rad/s] at it,
        and the largest tilt within ``after_s`` after it.
    """
    import numpy as np

    from sim_plant.failsafe import tilt_rad
    from vhmpc_ros.tools.record import recorded_flight

    odom = sorted(recorded_flight(record).log.odom, key=lambda s: s[0])
    t = np.array([s[0] for s in odom])
    x = np.array([s[1] for s in odom])
    tilt = np.asarray(tilt_rad(x))
    rate = np.linalg.norm(x[:, 9:12], axis=1)
    spans = failsafe_spans(plant_log)

    def at(t_s: float) -> dict[str, float]:
        k = min(int(np.searchsorted(t, t_s)), len(t) - 1)
        after = (t >= t_s) & (t <= t_s + after_s)
        return {
            "t_s": round(float(t_s - t[0]), 3),
            "tilt_rad": round(float(tilt[k]), 3),
            "rate_radps": round(float(rate[k]), 2),
            "tilt_max_after_rad": round(float(np.max(tilt[after])) if after.any() else float(tilt[k]), 3),
        }

    k = int(np.argmax(tilt))
    t_peak = float(t[k])
    under_failsafe = any(a <= t_peak < b for a, b in spans)
    marks = [a for a, _ in spans] + [b for _, b in spans if math.isfinite(b)]
    before = [m for m in marks if m <= t_peak]
    return {
        "peak": {
            "t_s": round(float(t_peak - t[0]), 3),
            "tilt_rad": round(float(tilt[k]), 3),
            "rate_radps": round(float(rate[k]), 2),
            "flown_by": "failsafe" if under_failsafe else "planner",
            "since_handover_s": round(float(t_peak - max(before)), 3) if before else None,
        },
        "engagements": [at(a) for a, _ in spans if a >= t[0]],
        "releases": [at(b) for _, b in spans if math.isfinite(b) and b >= t[0]],
    }


def fly(
    hogs: int, disturbance: float, seed: int, timeout_s: float, out: Path, recorded: bool = False
) -> dict[str, Any]:
    """Fly one realtime demo beside ``hogs`` busy loops; return its record."""
    vhmpc = str(Path(sys.executable).with_name("vhmpc"))
    argv = [vhmpc, "demo", "--timeout-s", f"{timeout_s:g}", "--out", str(out)]
    if recorded:
        argv.append("--record")
    if disturbance > 0:
        argv += ["--disturbance", f"{disturbance:g}", "--seed", str(seed)]
    workers = [multiprocessing.Process(target=_hog, daemon=True) for _ in range(hogs)]
    for w in workers:
        w.start()
    load_start = list(os.getloadavg())
    env = dict(os.environ)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s + 120.0, env=env)
        code, tail = done.returncode, (done.stdout + done.stderr)[-1500:]
    except subprocess.TimeoutExpired as exc:
        code, tail = None, f"killed after {exc.timeout:g} s"
    finally:
        for w in workers:
            w.terminate()
            w.join(5.0)
    record: dict[str, Any] = {
        "hogs": hogs,
        "disturbance": disturbance,
        "seed": seed,
        "command": " ".join(argv),
        "exit_code": code,
        "load_average_start": load_start,
        "load_average_end": list(os.getloadavg()),
    }
    path = out / "sim.json"
    if not path.exists():
        return {**record, "success": False, "error": f"no sim.json: {tail}"}
    s = json.loads(path.read_text())
    warm = s.get("warm_solve_ms") or {}
    record.update({
        "success": bool(s["success"]),
        "flight_time_s": s["flight_time_s"] if s["success"] else None,
        "waypoints_passed": sum(1 for w in s["waypoints"] if w["passed"]),
        "max_tilt_rad": s.get("max_tilt_rad"),
        "final_tilt_rad": s.get("final_tilt_rad"),
        "final_speed_mps": s.get("final_speed_mps"),
        "cycles": s["cycles"],
        "fallbacks": s["fallbacks"],
        "warm_median_ms": warm.get("median") if isinstance(warm, dict) else None,
        "plant_failsafe_engagements": s.get("plant_failsafe_engagements"),
        "setpoint_gap_max_ms": s.get("setpoint_gap_max_ms"),
        "flipped": (s.get("max_tilt_rad") or 0.0) >= TILT_FLIP_RAD,
    })  # fmt: skip
    if recorded and (out / "flight.mcap").exists() and (out / "plant.log").exists():
        record["handovers"] = handovers(out / "flight.mcap", out / "plant.log")
    return record


def figure(flights: list[dict[str, Any]], path: Path) -> None:
    """Plot flight time and max tilt of every flight against the number of busy loops."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    ok = [f for f in flights if f.get("success")]
    bad = [f for f in flights if not f.get("success")]
    axes[0].plot([f["hogs"] for f in ok], [f["flight_time_s"] for f in ok], "o", label="completed")
    axes[0].plot([f["hogs"] for f in bad], [0.0] * len(bad), "rx", label="not completed (at 0)")
    axes[0].set(xlabel="busy loops beside the demo", ylabel="flight time [s]", title="realtime flight")
    axes[1].plot([f["hogs"] for f in flights], [f.get("max_tilt_rad") or 0.0 for f in flights], "o")
    axes[1].axhline(TILT_FLIP_RAD, color="k", label="flip (90 deg)")
    axes[1].set(xlabel="busy loops beside the demo", ylabel="max tilt [rad]", title="max tilt of the flight")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# test/test_starved.py flies these too: stalls within the stall limit, and past it for the first 4 s.
IN_PROCESS_SHORT_GAPS_S = (0.01, 0.02, 0.03, 0.04, 0.02, 0.03)
IN_PROCESS_GAPS_S = (0.02, 0.04, 0.06, 0.08, 0.03, 0.10, 0.05)
IN_PROCESS_STALLED_UNTIL_S = 4.0


def in_process(out: Path, max_time_s: float = 30.0) -> int:
    """Fly both stall patterns in simulated time, as the planner does now and with both fixes off."""
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.stall_sim import fly_starved

    cfg = load_config()
    ahead_s = cfg.planner.command_ahead_s
    cases = [
        ("short stalls, one setpoint per turn", IN_PROCESS_SHORT_GAPS_S, 0.0, {}),
        ("short stalls, setpoints ahead", IN_PROCESS_SHORT_GAPS_S, ahead_s, {}),
        (
            "long stalls to 4 s, one setpoint per turn, no stop",
            IN_PROCESS_GAPS_S,
            0.0,
            {"command_stall_s": 10.0},
        ),
        ("long stalls to 4 s, setpoints ahead and the stop", IN_PROCESS_GAPS_S, ahead_s, {}),
    ]
    runs = []
    for name, gaps, ahead, settings in cases:
        until = IN_PROCESS_STALLED_UNTIL_S if gaps is IN_PROCESS_GAPS_S else math.inf
        r = fly_starved(cfg, cfg.mission, gaps, ahead, max_time_s, stall_until_s=until, **settings)
        runs.append({"case": name, "stall_until_s": until, **settings, **r})
        print(
            f"{name}: success {r['success']}, flight {r['flight_time_s']}, "
            f"max tilt {r['max_tilt_rad']:.3f} rad, failsafe {r['failsafe_engagements']}, "
            f"stalls {r['stream_stalls']}",
            flush=True,
        )
    (out / "stall_sim.json").write_text(json.dumps({"max_time_s": max_time_s, "runs": runs}, indent=1))
    return 0 if all(r["success"] and not r["flipped"] for r in runs[1::2]) else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hogs", default="0,2,4", help="busy loops beside each flight, comma-separated")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--disturbance", type=float, default=0.0, help="W (random profile)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout-s", type=float, default=120.0)
    p.add_argument("--out", type=Path, default=Path("bench/results/faults/starved"))
    p.add_argument("--record", action="store_true", help="record each flight (MCAP) and judge its handovers")
    p.add_argument("--in-process", action="store_true", help="the stall in simulated time instead (no ROS)")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.in_process:
        return in_process(args.out)
    flights = []
    for hogs in [int(h) for h in args.hogs.split(",")]:
        for r in range(args.repeats):
            started = time.monotonic()
            out = args.out / f"flight_h{hogs}_r{r}"
            f = fly(hogs, args.disturbance, args.seed + r, args.timeout_s, out, args.record)
            flights.append(f)
            print(
                f"hogs {hogs} run {r}: success {f['success']}, flight {f.get('flight_time_s')}, "
                f"max tilt {f.get('max_tilt_rad')}, fallbacks {f.get('fallbacks')}/{f.get('cycles')}, "
                f"failsafe {f.get('plant_failsafe_engagements')}, {time.monotonic() - started:.0f} s",
                flush=True,
            )
            if "handovers" in f:
                print(f"  peak {f['handovers']['peak']}", flush=True)
            (args.out / "starved.json").write_text(json.dumps({"flights": flights}, indent=1))
    figure(flights, args.out / "starved.png")
    flipped = [f for f in flights if f.get("flipped")]
    print(f"{len(flights) - len(flipped)}/{len(flights)} flights upright; wrote {args.out / 'starved.json'}")
    return 1 if flipped else 0


if __name__ == "__main__":
    sys.exit(main())
