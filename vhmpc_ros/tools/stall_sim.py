"""A planner process starved of CPU, in simulated time (no ROS): its setpoint stream as the vehicle sees it.

The realtime planner node runs its 100 Hz control timer and its MPC cycles in one
process; on a loaded machine that process gets the CPU in bursts, tens of
milliseconds apart. Each time it runs it takes the odometry queued meanwhile, runs
a cycle if one is due and sends what :meth:`PlannerRuntime.setpoint_schedule`
returns. The plant holds the newest setpoint whose stamp is due for at most
``setpoint_hold_s`` and then flies its failsafe (:class:`sim_plant.failsafe.Failsafe`)
until the stream has been steady for ``failsafe_release_s``, and takes over whenever
the vehicle tilts past ``failsafe_tilt_rad`` until it is upright again, as the plant
node does.

Here the planner runs only at the instants of a repeating pattern of gaps, the
runtime reads a simulated clock, solves have no wall-time budget and take no
simulated time, and latency compensation is off (the plan starts at the
measurement it was solved from): a flight is a function of its arguments. Passage
is judged on the plant's true fine-step path.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sim_plant.failsafe import AttitudeGuard, Failsafe, GuardStep, tilt_rad
from sim_plant.plant import plant_from_config
from vhmpc_ros.core.controller import VhMpc
from vhmpc_ros.core.delay import SetpointSchedule
from vhmpc_ros.core.params import Config, Mission
from vhmpc_ros.core.runtime import PlannerRuntime, RuntimeSettings

STEP_S = 0.01  # the plant's step and odometry period
STAMP_EPS_S = 1e-9


class _Quiet:
    """A log that keeps its error lines only."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def info(self, message: str) -> None:  # noqa: D102
        pass

    def warning(self, message: str) -> None:  # noqa: D102
        pass

    def error(self, message: str) -> None:  # noqa: D102
        self.errors.append(message)


def fly_starved(
    cfg: Config,
    mission: Mission,
    gaps_s: Sequence[float],
    command_ahead_s: float,
    max_time_s: float = 30.0,
    stall_until_s: float = math.inf,
    **settings: float,
) -> dict[str, Any]:
    """Fly the mission with the planner running only every ``gaps_s[k % len]`` seconds; return the summary.

    Parameters
    ----------
    cfg : configuration (its solve budget is replaced by 0: no wall-time limit).
    mission : waypoints and final rest point.
    gaps_s : the planner's turns on the CPU, as the gaps between them [s], repeated.
    command_ahead_s : setpoints each turn sends ahead (the planner parameter) [s].
    max_time_s : simulated time limit [s].
    stall_until_s : from this time on the planner runs every 10 ms (the CPU is back) [s].
    settings : other :class:`RuntimeSettings` fields (e.g. ``command_stall_s``).

    Returns
    -------
    dict
        ``success`` (captured, every waypoint passed), ``flight_time_s``, ``max_tilt_rad``,
        ``max_rate_radps``, ``failsafe_engagements``, ``setpoints_sent``, ``flipped``.
    """
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    if not gaps_s or min(gaps_s) < STEP_S - STAMP_EPS_S:
        raise ValueError(f"gaps_s must be non-empty, each >= {STEP_S} s, got {list(gaps_s)}")
    clock = [0.0]
    runtime_settings = dataclasses.replace(
        RuntimeSettings.from_planner(cfg.planner, lockstep=False),
        command_ahead_s=command_ahead_s,
        latency_compensation=False,
        **settings,
    )
    log = _Quiet()
    rt = PlannerRuntime(cfg, runtime_settings, clock=lambda: clock[0], log=log, wall=lambda: clock[0])
    plant = plant_from_config(cfg)
    judge = VhMpc(cfg, mission)  # observes the true path only
    failsafe = Failsafe(plant.vehicle, cfg.limits, cfg.plant.failsafe_action)
    hold_s, release_s = cfg.plant.setpoint_hold_s, cfg.plant.failsafe_release_s
    guard = AttitudeGuard()
    schedule = SetpointSchedule()
    rt.on_odometry(0.0, plant.state)
    rt.submit_mission(mission)
    rt.build_pending()
    queued: list[tuple[float, np.ndarray]] = []
    next_turn_s, next_cycle_s, turn = 0.0, 0.0, 0
    newest_s, engaged, steady_from_s = -math.inf, False, None
    engagements, sent = 0, 0
    max_tilt, max_rate = 0.0, 0.0
    judge.observe(plant.time_s, plant.state)
    while plant.time_s < max_time_s - STAMP_EPS_S:
        now = plant.time_s
        clock[0] = now
        queued.append((now, plant.state.copy()))
        if now >= next_turn_s - STAMP_EPS_S:  # the planner process has the CPU
            for t_s, x in queued:
                rt.on_odometry(t_s, x)
            queued = []
            if now >= next_cycle_s - STAMP_EPS_S:
                rt.run_cycle(now)
                next_cycle_s = now + cfg.mpc.cycle_period_s
            for t_s, u in rt.setpoint_schedule(now):
                schedule.push(t_s, u, now)
                newest_s = max(newest_s, t_s)
                sent += 1
            next_turn_s = now + (gaps_s[turn % len(gaps_s)] if now < stall_until_s else STEP_S)
            turn += 1
        due = schedule.due(now + STEP_S - STAMP_EPS_S)
        fresh = now - newest_s <= hold_s + STAMP_EPS_S
        step = guard.update(plant.state, cfg.plant.failsafe_tilt_rad)  # as the node: hand back upright
        if step in (GuardStep.PAST, GuardStep.RELEASED):
            steady_from_s = None
        if step is GuardStep.PAST and not engaged:
            engaged, engagements = True, engagements + 1
            failsafe.reset(now)
        if guard.holding:
            pass  # the failsafe flies until the vehicle is upright and still again
        elif not fresh:
            steady_from_s = None
            if not engaged:
                engaged, engagements = True, engagements + 1
                failsafe.reset(now)
        elif engaged:
            steady_from_s = now if steady_from_s is None else steady_from_s
            engaged = now - steady_from_s < release_s - STAMP_EPS_S
        u = failsafe.command(plant.state, now) if engaged else (due[1] if due is not None else None)
        path = plant.advance_dense(u, STEP_S, target=judge.active_target)
        judge.observe_path(path.times_s[1:], path.states[1:])
        max_tilt = max(max_tilt, float(np.max(tilt_rad(path.states))))
        max_rate = max(max_rate, float(np.max(np.linalg.norm(path.states[:, 9:12], axis=1))))
        if judge.done and plant.time_s >= judge.capture_time_s + cfg.mpc.capture_hold_s:
            break
        if not np.all(np.isfinite(plant.state)) or max_tilt > math.pi / 2:
            break  # upside down: nothing left to fly
    rt.close()
    success = judge.done and all(r.passed for r in judge.records[:-1])
    return {
        "gaps_ms": [round(g * 1e3, 3) for g in gaps_s],
        "command_ahead_s": command_ahead_s,
        "success": bool(success),
        "flight_time_s": judge.capture_time_s if success else None,
        "max_tilt_rad": max_tilt,
        "max_rate_radps": max_rate,
        "flipped": max_tilt >= math.pi / 2,
        "failsafe_engagements": engagements,
        "setpoints_sent": sent,
        "planner_errors": len(log.errors),
        "stream_stalls": rt.counters["stream_stalls"],
    }
