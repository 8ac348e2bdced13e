"""A planner process starved of CPU: the vehicle stays upright and the mission completes.

The realtime demo on a loaded machine overturned under the planner's own command
(bench/starved.py, docs/faults.md, "A planner starved of CPU"). Here the stall is made
deterministic in simulated time (:mod:`vhmpc_ros.tools.stall_sim`): the planner runs
only at a repeating pattern of gaps, 10-40 ms (within the stall limit: the setpoints sent
ahead cover them) or 20-100 ms (past it: the planner stops, the failsafe holds, the
planner resumes when the CPU is back). Without the stop the vehicle is handed back and
forth; the flip itself needs the realtime path and is measured by bench/starved.py. The
runtime's schedule, its refusal of a late plan and its forgetting of setpoints the vehicle
did not fly are checked on the runtime directly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.starved import IN_PROCESS_GAPS_S, IN_PROCESS_SHORT_GAPS_S
from vhmpc_ros.core.params import load_config
from vhmpc_ros.core.runtime import Level, PlannerRuntime, RuntimeSettings
from vhmpc_ros.tools.stall_sim import fly_starved

CFG = load_config()
STALLS_S = IN_PROCESS_GAPS_S  # the planner's turns on the CPU, 20 to 100 ms apart, repeated
STALLED_UNTIL_S = 4.0  # then the CPU is back (mid-mission: the vehicle is past waypoint 1)
SHORT_STALLS_S = IN_PROCESS_SHORT_GAPS_S  # 10 to 40 ms: within the stall limit


AHEAD_S = 0.1  # command_ahead_s of these flights (the default is 0: one setpoint per tick)


def test_short_stalls_the_setpoints_sent_ahead_cover_and_the_mission_flies_as_on_time() -> None:
    result = fly_starved(CFG, CFG.mission, SHORT_STALLS_S, AHEAD_S, max_time_s=25.0)
    assert result["success"], result
    assert result["max_tilt_rad"] < math.pi / 2 - 0.05, result
    # The schedule covers every stall: the plant never had to take over, the planner never stopped.
    assert result["failsafe_engagements"] == 0 and result["stream_stalls"] == 0, result


@pytest.mark.parametrize("ahead_s", [0.0, AHEAD_S])  # the default, and with the schedule
def test_long_stalls_the_planner_stops_the_failsafe_holds_and_the_mission_completes_after(
    ahead_s: float,
) -> None:
    result = fly_starved(
        CFG,
        CFG.mission,
        STALLS_S,
        ahead_s,
        max_time_s=30.0,
        stall_until_s=STALLED_UNTIL_S,
    )
    assert result["success"], result
    assert result["max_tilt_rad"] < math.pi / 2 - 0.05, result
    assert result["stream_stalls"] >= 1 and result["failsafe_engagements"] >= 1, result


def test_long_stalls_without_the_stop_hand_the_vehicle_back_and_forth() -> None:
    """The same stalls with one setpoint per turn and no stop: the failsafe takes over at every gap
    past the hold and hands back 0.2 s later, again and again (what the stop prevents)."""
    result = fly_starved(CFG, CFG.mission, STALLS_S, 0.0, max_time_s=STALLED_UNTIL_S, command_stall_s=10.0)
    assert result["failsafe_engagements"] >= 5 and result["stream_stalls"] == 0, result


def _runtime(clock: list[float], ahead_s: float) -> PlannerRuntime:
    settings = RuntimeSettings(lockstep=False, command_ahead_s=ahead_s, latency_compensation=False)
    return PlannerRuntime(CFG, settings, clock=lambda: clock[0], wall=lambda: clock[0])


@pytest.mark.parametrize("ahead_s", [0.0, 0.05, 0.1])
def test_the_schedule_is_the_laws_prediction_every_10_ms_and_is_recorded_as_sent(ahead_s: float) -> None:
    from vhmpc_ros.core.delay import predict_state

    clock = [1.0]
    rt = _runtime(clock, ahead_s)
    x = np.zeros(12)
    x[2], x[3], x[6] = 2.0, 1.0, 0.2  # moving and rolled: the hover law works on it
    rt.on_odometry(0.98, x)
    schedule = rt.setpoint_schedule(1.0)
    assert len(schedule) == 1 + round(ahead_s / 0.01)
    times = np.array([t for t, _ in schedule])
    np.testing.assert_allclose(np.diff(times), 0.01, atol=1e-12)
    assert times[0] == pytest.approx(1.0)
    law = rt.law
    # Each is the law's command for the state the ones before it lead to (the nominal model).
    x_k = predict_state(law.command, CFG.vehicle, x, 0.98, 1.0)
    for t_k, u_k in schedule:
        np.testing.assert_allclose(u_k, law.command(t_k, x_k), atol=1e-9)
        x_k = predict_state(lambda t, y, u=u_k: u, CFG.vehicle, x_k, t_k, t_k + 0.01)
    assert all(np.all(np.isfinite(u)) for _, u in schedule)
    # The first setpoint alone is what setpoint_at gives.
    t0, u0 = rt.setpoint_at(1.0)
    assert t0 == pytest.approx(1.0) and np.allclose(u0, schedule[0][1], atol=1e-6)


def test_no_odometry_no_schedule() -> None:
    rt = _runtime([0.0], 0.1)
    assert rt.setpoint_schedule(0.0) == []
    assert rt.setpoint_at(0.0)[1] is None


def test_lockstep_answers_one_setpoint_whatever_command_ahead_s() -> None:
    rt = PlannerRuntime(CFG, RuntimeSettings(lockstep=True, command_ahead_s=0.1))
    rt.on_odometry(0.0, np.zeros(12))
    assert len(rt.setpoint_schedule(0.0)) == 1


class _Lines:
    def __init__(self) -> None:
        self.errors: list[str] = []

    def info(self, message: str) -> None:
        pass

    def warning(self, message: str) -> None:
        pass

    def error(self, message: str) -> None:
        self.errors.append(message)


def test_a_plan_handed_over_late_is_not_flown_and_the_next_on_time_one_is() -> None:
    import dataclasses

    from vhmpc_ros.core.controller import CommandSource
    from vhmpc_ros.core.params import Mission

    det = dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, solve_budget_s=0.0))
    clock, log = [0.0], _Lines()
    rt = PlannerRuntime(det, RuntimeSettings(lockstep=False), clock=lambda: clock[0], log=log)
    x = np.zeros(12)
    x[2] = 1.0
    rt.on_odometry(0.0, x)
    rt.submit_mission(Mission(np.array([[2.0, 0.0, 2.0]]), np.array([2.0, 2.0, 2.0]), 0.0))
    assert rt.build_pending()
    rt.run_cycle(0.0)  # the mission's first plan
    assert rt.law.tracking
    # The next solve is handed over 0.4 s after the cycle began: far past the start it was made for.
    rt.on_odometry(0.1, x)
    clock[0] = 0.5
    out = rt.run_cycle(0.1)
    assert rt.law.source is CommandSource.HOVER and not rt.law.tracking  # braking in place
    assert rt.counters["late_plans"] == 1 and out.status.values["late_plans"] == 1
    assert any("after its start" in m for m in log.errors), log.errors
    assert out.status.level is Level.ERROR and "after its start" in out.status.message, out.status
    assert rt.controller.plan is None  # a failed solve next cannot fall back to the late plan
    # On time again: the new (cold) plan is flown.
    rt.on_odometry(0.6, x)
    clock[0] = 0.6
    rt.run_cycle(0.6)
    assert rt.law.tracking and rt.counters["late_plans"] == 1


def test_setpoints_the_vehicle_did_not_fly_are_forgotten_by_the_prediction() -> None:
    """Odometry that departs from the prediction under the setpoints sent (the autopilot flew meanwhile)
    makes the runtime predict from the odometry under the law alone, not on with those setpoints."""
    from vhmpc_ros.core.delay import predict_state

    clock = [1.0]
    rt = _runtime(clock, 0.1)
    x = np.zeros(12)
    x[2], x[6] = 2.0, 0.3  # rolled: the law torques it back
    rt.on_odometry(1.0, x)
    sent = rt.setpoint_schedule(1.0)
    assert abs(sent[0][1][1]) > 0.05  # a real torque was sent
    # The vehicle flew it: the odometry agrees with the prediction, nothing is forgotten.
    flown = predict_state(lambda t, y: sent[0][1], CFG.vehicle, x, 1.0, 1.01)
    rt.on_odometry(1.01, flown)
    assert rt.counters["unflown_setpoints"] == 0
    # Held level by something else instead: its rates are far from what those torques give.
    clock[0] = 1.02
    rt.setpoint_schedule(1.02)
    held = flown.copy()
    held[9:12] = -flown[9:12]
    rt.on_odometry(1.03, held)
    assert rt.counters["unflown_setpoints"] == 1
    # The next setpoint is the law's for the state predicted from that odometry under the law alone.
    clock[0] = 1.04
    (t_apply, u), *_ = rt.setpoint_schedule(1.04)
    law = rt.law
    np.testing.assert_allclose(
        u, law.command(t_apply, predict_state(law.command, CFG.vehicle, held, 1.03, t_apply))
    )
