"""A mission replaced mid-manoeuvre: replace it at 12 points of a fast flight and judge the attitude.

In process, the planner runtime in lockstep against the plant's RK4 (no wall-time budget,
so the outcome does not depend on the machine): fly AWAY (to (6, 0, 4), rest at (6, 6, 4)),
and when the vehicle is d = 0.5, 1.0, ..., 6.0 m from the start replace it with BACK
(through (0, 3, 3) to rest at (-1, 3, 1)), then fly BACK to capture. Each run records the
speed at the replacement, the largest |roll|, |pitch| and body rate flown after it, whether
BACK was captured, and the controller's tilt re-solves (``VhMpc.tilt_resolves``).
``--no-tilt-resolves`` flies the same with the re-solves off, as before they existed.

    .venv/bin/python -m bench.replace_sweep --out bench/results/faults/replace
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sim_plant.plant import Plant
from vhmpc_ros.core import controller
from vhmpc_ros.core.params import Config, Mission, load_config
from vhmpc_ros.core.runtime import PlannerRuntime, RuntimeSettings

AWAY = Mission(np.array([[6.0, 0.0, 4.0]]), np.array([6.0, 6.0, 4.0]), 0.0)
BACK = Mission(np.array([[0.0, 3.0, 3.0]]), np.array([-1.0, 3.0, 1.0]), 0.0)
DISTANCES_M = tuple(0.5 * k for k in range(1, 13))
STEP_S = 0.01  # the plant's odometry period
MAX_FLIGHT_S = 10.0


def replaced_run(cfg: Config, distance_m: float) -> dict[str, Any]:
    """Fly AWAY, replace it by BACK at distance_m from the start, fly BACK; return the judged run."""
    rt = PlannerRuntime(cfg, RuntimeSettings(lockstep=True))
    plant = Plant(cfg.vehicle, cfg.limits)

    def step() -> None:
        t, x = plant.time_s, plant.state
        rt.on_odometry(t, x)
        plant.advance(rt.answer_step(t).setpoint, STEP_S)

    rt.on_odometry(0.0, plant.state)
    rt.submit_mission(AWAY)
    while np.linalg.norm(plant.state[0:3]) <= distance_m and plant.time_s < MAX_FLIGHT_S:
        step()
    at = plant.state
    rt.submit_mission(BACK)
    flown = []
    t_end = plant.time_s + MAX_FLIGHT_S
    while not (rt.controller.done and rt.mission_id == 2) and plant.time_s < t_end:
        step()
        flown.append(plant.state)
    states = np.array(flown)
    return {
        "distance_m": distance_m,
        "speed_at_replacement_mps": float(np.linalg.norm(at[3:6])),
        "max_tilt_rad": float(np.max(np.abs(states[:, 6:8]))),
        "max_rate_radps": float(np.max(np.abs(states[:, 9:12]))),
        "max_speed_mps": float(np.max(np.linalg.norm(states[:, 3:6], axis=1))),
        "captured": bool(rt.controller.done and rt.mission_id == 2),
        "tilt_resolves": rt.controller.tilt_resolves,
        "fallbacks": rt.controller.fallbacks,
    }


def figure(runs: list[dict[str, Any]], bound_rad: float, path: Path) -> None:
    """Plot the largest flown tilt against the replacement distance, with the bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    d = [r["distance_m"] for r in runs]
    ax.plot(d, [r["max_tilt_rad"] for r in runs], "o-", label="largest |roll|, |pitch| after the replacement")
    ax.axhline(bound_rad, color="k", ls="--", label="tilt bound (at the plan's nodes)")
    ax.axhline(np.pi / 2, color="r", ls=":", label="90 deg")
    ax.set_xlabel("distance from the start at the replacement [m]")
    ax.set_ylabel("tilt [rad]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; write replace_sweep.json and replace_sweep.png under --out."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/faults/replace"))
    parser.add_argument("--no-tilt-resolves", action="store_true", help="fly with the tilt re-solves off")
    args = parser.parse_args(argv)
    base = load_config()
    cfg = dataclasses.replace(base, mpc=dataclasses.replace(base.mpc, solve_budget_s=0.0))
    if args.no_tilt_resolves:
        controller.TILT_RESOLVES = 0
    runs = []
    for distance_m in DISTANCES_M:
        runs.append(replaced_run(cfg, distance_m))
        r = runs[-1]
        speed, tilt = r["speed_at_replacement_mps"], r["max_tilt_rad"]
        print(f"d = {distance_m:.1f} m: {speed:.1f} m/s, tilt {tilt:.3f} rad, "
              f"rates {r['max_rate_radps']:.1f} rad/s, captured {r['captured']}")  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    name = "replace_sweep_no_resolves" if args.no_tilt_resolves else "replace_sweep"
    summary = {
        "tilt_resolves_on": not args.no_tilt_resolves,
        "tilt_bound_rad": cfg.limits.tilt_max_rad,
        "worst_tilt_rad": max(r["max_tilt_rad"] for r in runs),
        "all_captured": all(r["captured"] for r in runs),
        "loadavg": os.getloadavg(),  # the outcome does not depend on it (no wall-time budget)
        "runs": runs,
    }
    (args.out / f"{name}.json").write_text(json.dumps(summary, indent=2))
    figure(runs, cfg.limits.tilt_max_rad, args.out / f"{name}.png")
    print(f"worst tilt {summary['worst_tilt_rad']:.3f} rad; wrote {args.out / name}.json and .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
