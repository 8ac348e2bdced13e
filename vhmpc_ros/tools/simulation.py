"""Closed-loop VH-MPC against the simulated plant in one process (no ROS).

The loop: every cycle period the controller re-plans from the plant's state;
between cycles, at the control rate, it commands u*(t) (+ tracking feedback)
and the plant integrates x' = f(x, u) + w(t) at its fine step. Passage is judged
on the plant's fine-step path, not at cycle instants. Solves are treated as
instantaneous in simulated time; their wall time is measured and counted
against the cycle period (a solve longer than it is a deadline miss).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from sim_plant.disturbances import DisturbanceFn, disturbance_from_settings
from sim_plant.plant import Mismatch, Plant, plant_from_config
from vhmpc_ros.core.controller import CycleReport, VhMpc
from vhmpc_ros.core.json_values import finite_or_none
from vhmpc_ros.core.params import Config, MismatchSettings, Mission, check_settings

CONTROL_RATE_HZ = 100.0


@dataclasses.dataclass
class SimResult:
    """Everything one closed-loop run produced (``summary()`` is the sim.json contract)."""

    mission: Mission
    cycle_period_s: float
    reports: list[CycleReport]
    times_s: np.ndarray  # fine-step path
    states: np.ndarray  # (n, 12)
    command_times_s: np.ndarray  # control-rate samples
    commands: np.ndarray  # (m, 4)
    records: list[dict[str, Any]]
    captured: bool
    capture_time_s: float | None
    final_error_m: float
    final_speed_mps: float
    max_disturbance_norm: float
    fallbacks: int
    solver_failures: int
    wall_time_s: float
    horizon_mode: str

    def solve_times_ms(self, cold: bool | None = None) -> np.ndarray:
        """Return the wall time of every attempted solve [ms]; only cold or warm ones if given."""
        return np.array(
            [
                r.solve_time_s * 1e3
                for r in self.reports
                if r.status is not None and (cold is None or r.cold == cold)
            ]
        )

    def summary(self) -> dict[str, Any]:
        """Return the sim.json fields."""
        solve_ms = self.solve_times_ms()
        interior = self.records[:-1]
        success = self.captured and all(r["passed"] for r in interior)
        solved = [r for r in self.reports if r.status is not None and not r.fallback]
        return {
            "success": bool(success),
            "waypoints": interior,
            "final": self.records[-1],
            "final_error_m": self.final_error_m,
            "final_speed_mps": self.final_speed_mps,
            "flight_time_s": self.capture_time_s if self.captured else float(self.times_s[-1]),
            "cycles": len(solve_ms),  # MPC cycles that ran a solve (flying, not yet captured)
            "cycles_total": len(self.reports),
            "solve_ms": percentiles(solve_ms),
            # Cold solves (the mission's first, before the vehicle leaves, and restarts
            # after a long hover) and the warm-started cycle solves; solve_ms pools both.
            "cold_solve_ms": [float(v) for v in self.solve_times_ms(cold=True)],
            "warm_solve_ms": percentiles(self.solve_times_ms(cold=False)),
            "iterations_median": float(np.median([r.iterations for r in solved])) if solved else 0.0,
            "deadline_misses": int(np.sum(solve_ms > self.cycle_period_s * 1e3)),
            "fallbacks": self.fallbacks,
            "solver_failures": self.solver_failures,
            # Why: stopped by a limit with too large a defect, infeasible, failed.
            "solver_failure_statuses": dict(
                collections.Counter(
                    r.status.value for r in self.reports if r.fallback and r.status is not None
                )
            ),
            "cost_history": [finite_or_none(r.cost) for r in self.reports if r.status is not None],
            "horizon_history_s": [finite_or_none(r.horizon_s) for r in self.reports if r.status is not None],
            "cycle_times_s": [r.time_s for r in self.reports if r.status is not None],
            "max_disturbance_norm": self.max_disturbance_norm,
            "horizon_mode": self.horizon_mode,
            "wall_time_s": self.wall_time_s,
        }


def percentiles(values_ms: np.ndarray) -> dict[str, float]:
    """Return {median, p95, p99, max} of a sample (zeros when empty)."""
    if values_ms.size == 0:
        return {"median": 0.0, "p95": 0.0, "p99": 0.0, "max": 0.0}
    return {
        "median": float(np.median(values_ms)),
        "p95": float(np.percentile(values_ms, 95)),
        "p99": float(np.percentile(values_ms, 99)),
        "max": float(np.max(values_ms)),
    }


def disturbance_from_args(
    cfg: Config, bound: float | None, profile: str | None, components: str | None, seed: int | None
) -> DisturbanceFn:
    """Return the disturbance of the config's plant section with command-line overrides.

    A bound given without a profile selects the ``random`` profile when the
    config's is ``none`` (as ``vhmpc demo`` does). Raises ConfigError on a bad value.
    """
    settings = cfg.plant.disturbance.with_overrides(bound, profile, components, seed)
    check_settings(settings, "disturbance.")
    return disturbance_from_settings(settings)


def config_with_mismatch(cfg: Config, mismatch: Mismatch) -> Config:
    """Return the config with the plant's model mismatch replaced (the planner keeps the nominal model)."""
    settings = MismatchSettings(**dataclasses.asdict(mismatch))
    return dataclasses.replace(cfg, plant=dataclasses.replace(cfg.plant, mismatch=settings))


def run_closed_loop(
    cfg: Config,
    mission: Mission,
    disturbance: DisturbanceFn | None = None,
    max_time_s: float = 60.0,
    x0: np.ndarray | None = None,
    progress: Callable[[float, VhMpc, CycleReport], None] | None = None,
    controller: VhMpc | None = None,
    plant: Plant | None = None,
) -> SimResult:
    """Fly a mission closed loop; return the full record.

    Parameters
    ----------
    cfg : configuration (cfg.mpc selects variable/fixed horizon, look-ahead, ...).
    mission : waypoints and final rest point.
    disturbance : w(t) generator; the config's plant disturbance when None.
    max_time_s : simulated time limit [s].
    x0 : initial state (rest at the origin by default).
    progress : called after every cycle with (t, controller, report).
    controller, plant : pre-built instances (e.g. to reuse built NLPs across runs).
    """
    start_wall = time.perf_counter()
    if plant is None:
        plant = plant_from_config(cfg, x0=x0, disturbance=disturbance)
    ctrl = controller if controller is not None else VhMpc(cfg)
    # The controller's counters run across missions (a node reports them so); count this run's.
    fallbacks0, failures0 = ctrl.fallbacks, ctrl.solver_failures
    ctrl.set_mission(mission)
    ctrl.prepare()
    dt = cfg.mpc.cycle_period_s
    substeps = max(1, round(dt * CONTROL_RATE_HZ))
    h = dt / substeps
    reports: list[CycleReport] = []
    times, states = [plant.time_s], [plant.state.copy()]
    cmd_t, cmds = [], []
    ctrl.observe(plant.time_s, plant.state)
    hold_until = math.inf
    n_cycles = int(math.ceil(max_time_s / dt))
    for _ in range(n_cycles):
        t = plant.time_s
        if t >= hold_until:
            break
        report = ctrl.cycle(t, plant.state)
        reports.append(report)
        for _ in range(substeps):
            u = ctrl.command(plant.time_s, plant.state)
            cmd_t.append(plant.time_s)
            cmds.append(u)
            path = plant.advance_dense(u, h, target=ctrl.active_target)
            ctrl.observe_path(path.times_s[1:], path.states[1:])
            times.extend(path.times_s[1:])
            states.extend(path.states[1:])
        if ctrl.done and hold_until == math.inf:
            hold_until = ctrl.capture_time_s + cfg.mpc.capture_hold_s
        if progress is not None:
            progress(plant.time_s, ctrl, report)
    x_end = plant.state
    final_pos = mission.final_position_m
    path_m = np.asarray(states)[:, 0:3]
    records = [
        {
            "position_m": [float(v) for v in r.position_m],
            "passed": bool(r.passed),
            "time_s": None if r.time_s is None else float(r.time_s),
            # A target never made active: its closest approach over the whole path.
            "min_distance_m": float(
                r.min_distance_m
                if math.isfinite(r.min_distance_m)
                else np.min(np.linalg.norm(path_m - r.position_m, axis=1))
            ),
        }
        for r in ctrl.records
    ]
    return SimResult(
        mission=mission,
        cycle_period_s=dt,
        reports=reports,
        times_s=np.asarray(times),
        states=np.asarray(states),
        command_times_s=np.asarray(cmd_t),
        commands=np.asarray(cmds).reshape(-1, 4),
        records=records,
        captured=ctrl.done,
        capture_time_s=ctrl.capture_time_s,
        final_error_m=float(np.linalg.norm(x_end[0:3] - final_pos)),
        final_speed_mps=float(np.linalg.norm(x_end[3:6])),
        max_disturbance_norm=float(plant.max_disturbance_norm),
        fallbacks=ctrl.fallbacks - fallbacks0,
        solver_failures=ctrl.solver_failures - failures0,
        wall_time_s=time.perf_counter() - start_wall,
        horizon_mode=cfg.mpc.horizon_mode,
    )


def active_waypoint_error(result: SimResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (times, distance to the active target [m], active index) along the fine path."""
    targets = result.mission.targets()
    pass_times = [r["time_s"] if r["passed"] else math.inf for r in result.records]
    idx = np.zeros(result.times_s.shape[0], dtype=int)
    for k, tp in enumerate(pass_times[:-1]):
        idx += (result.times_s > tp).astype(int) * (idx == k)
    dist = np.linalg.norm(result.states[:, 0:3] - targets[idx], axis=1)
    return result.times_s, dist, idx
