"""How well the plant's failsafe holds its point over the ground under a disturbance that steps.

Two in-process measurements (the plant's RK4, simulated time, deterministic):

- ``held``: the failsafe engaged at rest at 10 m and flown for ``--duration-s`` under the
  random profile (W, all 12 components, a new w every 0.5 s) for each seed; figures from
  ``--settle-s`` on: the largest distance from the latched point, the 1 s mean ground
  speed (``bench.kill_sweep.ground_speed_1s_mps``: mean, largest, share of the time
  below the 0.3 m/s rest speed), the largest tilt and |v|;
- ``steps``: held at rest, then w_p steps by ``dw`` m/s along x at t = 1 s; the largest
  displacement it causes and when, against dw^2 / (2 g tan(tilt bound)), what an instant
  re-tilt to the bound would cost.

    .venv/bin/python -m bench.hold_drift --out bench/results/faults
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bench.kill_sweep import REST_SPEED_MPS, ground_speed_1s_mps


def held(bound: float, seed: int, duration_s: float, settle_s: float) -> dict[str, Any]:
    """Fly the failsafe's hold from rest under the seeded random disturbance; return its figures."""
    from sim_plant.disturbances import make_disturbance
    from sim_plant.failsafe import Failsafe, fly_failsafe, tilt_rad
    from sim_plant.plant import Plant
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    x0 = np.zeros(12)
    x0[2] = 10.0
    plant = Plant(
        cfg.vehicle, cfg.limits, x0=x0, disturbance=make_disturbance("random", bound, "all", seed, 0.5)
    )
    failsafe = Failsafe(plant.vehicle, cfg.limits)
    path = fly_failsafe(plant, failsafe, duration_s)
    t, x = path.times_s, path.states
    late = t >= settle_s
    ground = ground_speed_1s_mps(t, x[:, 0:3])[late]
    return {
        "seed": seed,
        "phase": failsafe.phase.value,
        "max_distance_from_hold_point_m": float(
            np.max(np.linalg.norm(x[late, 0:3] - failsafe.hold_position_m, axis=1))
        ),
        "mean_ground_speed_1s_mps": float(np.mean(ground)),
        "max_ground_speed_1s_mps": float(np.max(ground)),
        "share_below_rest_speed": float(np.mean(ground < REST_SPEED_MPS)),
        "max_tilt_deg": float(np.degrees(np.max(tilt_rad(x[late])))),
        "median_speed_state_mps": float(np.median(np.linalg.norm(x[late, 3:6], axis=1))),
    }


def step(dw_mps: float) -> dict[str, Any]:
    """Hold at rest, step w_p along x by dw_mps at t = 1 s; return the displacement it causes."""
    from sim_plant.failsafe import Failsafe, fly_failsafe
    from sim_plant.plant import Plant
    from vhmpc_ros.core.params import load_config

    cfg = load_config()

    def w(t: float, x: Any = None, target: Any = None) -> np.ndarray:
        out = np.zeros(12)
        out[0] = dw_mps if t >= 1.0 else 0.0
        return out

    x0 = np.zeros(12)
    x0[2] = 10.0
    failsafe = Failsafe(cfg.vehicle, cfg.limits)
    path = fly_failsafe(Plant(cfg.vehicle, cfg.limits, x0=x0, disturbance=w), failsafe, 4.0)
    d = path.states[:, 0] - x0[0]
    k = int(np.argmax(d))
    a_max = cfg.vehicle.gravity_mps2 * math.tan(failsafe.gains.tilt_max_rad)
    return {
        "dw_mps": dw_mps,
        "max_displacement_m": float(d[k]),
        "at_s_after_step": float(path.times_s[k] - 1.0),
        "instant_retilt_m": dw_mps**2 / (2 * a_max),
    }


def main(argv: list[str] | None = None) -> int:
    """Run both measurements; write hold_drift.json under --out."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/faults"))
    parser.add_argument("--bound", type=float, default=2.0, help="W of the random profile")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(6)))
    parser.add_argument("--duration-s", type=float, default=20.0)
    parser.add_argument("--settle-s", type=float, default=3.0)
    args = parser.parse_args(argv)
    out = {
        "info": {
            "load_average": list(os.getloadavg()),
            "bound": args.bound,
            "components": "all",
            "duration_s": args.duration_s,
            "settle_s": args.settle_s,
        },  # fmt: skip
        "held": [held(args.bound, s, args.duration_s, args.settle_s) for s in args.seeds],
        "steps": [step(dw) for dw in (0.5, 1.0, 1.5, 2.0)],
    }
    for row in out["held"] + out["steps"]:
        print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "hold_drift.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out / 'hold_drift.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
