"""The planner runtime's bookkeeping, exactly, without a solve (found by `make mutate`).

test_runtime.py flies missions and judges where the vehicle goes; those flights tolerate
a wrong word in a refusal, a counter off by one or a rate limit that never waits. Here the
runtime is driven by hand (a fake wall clock, hand-made states, no mission solved) and
what the operator and the diagnostics see is checked word for word and number for number.
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import time
import types

import numpy as np
import pytest

from test_runtime import ListLog, flying_short
from vhmpc_ros.core import runtime as runtime_module
from vhmpc_ros.core.controller import CommandSource, CycleReport, Phase, VhMpc, brake_state
from vhmpc_ros.core.delay import predict_state
from vhmpc_ros.core.model import rk4_step
from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.params import Mission, PlannerSettings, load_config
from vhmpc_ros.core.runtime import (
    CHECK_FLOWN_RATE_RADPS,
    STAMP_EPS_S,
    Level,
    PlannerRuntime,
    RuntimeSettings,
    Verdict,
    _Throttle,
    minimum_mission_time_s,
    same_mission,
    seconds_text,
)
from vhmpc_ros.core.trajectory import Trajectory

CFG = load_config()
DET = dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, solve_budget_s=0.0))
SHORT = Mission(np.array([[2.0, 0.0, 2.0]]), np.array([2.0, 2.0, 2.0]), 0.0)
OTHER = Mission(np.array([[0.0, 2.0, 1.0]]), np.array([-1.0, 2.0, 1.0]), 0.0)
A_MAX = CFG.limits.thrust_max_n / CFG.vehicle.mass_kg + CFG.vehicle.gravity_mps2  # 34.3 m/s^2


def said(answer) -> tuple[bool, str]:
    return answer.success, answer.message


def errors(log: ListLog) -> list[str]:
    return [m for level, m in log.lines if level == "error"]


def infos(log: ListLog) -> list[str]:
    return [m for level, m in log.lines if level == "info"]


def warnings(log: ListLog) -> list[str]:
    return [m for level, m in log.lines if level == "warning"]


class Wall:
    """A wall clock the test moves."""

    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


def runtime(lockstep: bool = False, **settings) -> tuple[PlannerRuntime, ListLog, Wall]:
    log, wall = ListLog(), Wall()
    rt = PlannerRuntime(
        DET, RuntimeSettings(lockstep=lockstep, **settings), clock=lambda: 0.0, log=log, wall=wall
    )
    return rt, log, wall


def at(x: float = 0.0, y: float = 0.0, z: float = 1.0, psi: float = 0.0) -> np.ndarray:
    s = np.zeros(12)
    s[0:3] = x, y, z
    s[8] = psi
    return s


# ---- the module's functions


def test_the_minimum_mission_time_is_the_rest_to_rest_bound_along_the_polyline() -> None:
    mission = Mission(np.array([[3.0, 4.0, 0.0]]), np.array([3.0, 4.0, 12.0]))
    assert minimum_mission_time_s(np.zeros(3), mission, CFG) == pytest.approx(2 * math.sqrt(17.0 / A_MAX))
    assert minimum_mission_time_s(
        np.array([3.0, 4.0, 12.0]), Mission(np.zeros((0, 3)), np.zeros(3)), CFG
    ) == (pytest.approx(2 * math.sqrt(13.0 / A_MAX)))
    assert (
        minimum_mission_time_s([[3.0, 4.0, 12.0]], Mission(np.zeros((0, 3)), np.array([3.0, 4.0, 12.0])), CFG)
        == 0
    )


def test_same_mission_compares_every_part() -> None:
    assert not same_mission(None, SHORT) and not same_mission(SHORT, None) and not same_mission(None, None)
    copy = Mission(SHORT.waypoints_m.copy(), SHORT.final_position_m.copy(), 0.0)
    assert same_mission(SHORT, copy)
    assert not same_mission(SHORT, dataclasses.replace(copy, final_yaw_rad=0.1))
    assert not same_mission(SHORT, dataclasses.replace(copy, final_position_m=np.array([2.0, 2.0, 2.5])))
    assert not same_mission(SHORT, dataclasses.replace(copy, waypoints_m=np.array([[2.0, 0.5, 2.0]])))
    bare = Mission(np.zeros((0, 3)), np.ones(3))
    assert same_mission(bare, Mission(np.zeros(0), np.ones(3)))  # no waypoints, in any shape


def test_seconds_text_keeps_the_microsecond_and_says_nan() -> None:
    assert seconds_text(1765000000.1234567) == "1765000000.123457"
    assert seconds_text(0.0) == "0.000000"
    assert seconds_text(math.nan) == "nan" and seconds_text(math.inf) == "nan"


def test_the_throttle_lets_one_line_through_per_period_and_key() -> None:
    wall = Wall()
    throttle = _Throttle(wall)
    assert throttle.ready("a")
    assert not throttle.ready("a")
    assert throttle.ready("b")
    wall.t_s += 0.999
    assert not throttle.ready("a")
    wall.t_s += 0.001
    assert throttle.ready("a")  # a whole period later
    assert not throttle.ready("a", period_s=0.5)
    wall.t_s += 0.5
    assert throttle.ready("a", period_s=0.5)


def test_runtime_settings_come_from_the_planner_parameters() -> None:
    planner = dataclasses.replace(
        PlannerSettings(), odom_timeout_s=0.7, max_waypoints=9, workspace_radius_m=50.0
    )
    s = RuntimeSettings.from_planner(planner, lockstep=True)
    assert s.lockstep and not s.await_graph
    assert (s.odom_timeout_s, s.max_waypoints, s.workspace_radius_m) == (0.7, 9, 50.0)
    assert s.max_mission_time_s == planner.max_mission_time_s
    assert s.latency_window == planner.latency_window and s.initial_latency_s == planner.initial_latency_s
    assert not RuntimeSettings.from_planner(planner, lockstep=False).lockstep


# ---- the door


def test_the_door_words_each_refusal_and_counts_it() -> None:
    rt, log, _ = runtime(max_waypoints=3, workspace_radius_m=10.0, max_mission_time_s=5.0)
    answer = rt.submit_mission(Mission(np.zeros((3, 3)) + [[1, 0, 0], [2, 0, 0], [3, 0, 0]], np.ones(3)))
    assert answer.verdict is Verdict.REJECTED and answer.mission_id == 0
    assert answer.reason == "4 poses, more than max_waypoints = 3"
    assert answer.status.level is Level.ERROR
    assert (
        answer.status.message
        == "waypoint list rejected: 4 poses, more than max_waypoints = 3; no mission change"
    )
    assert answer.status.values == {
        "missions_received": 1, "missions_rejected": 1, "mission_id": 0, "reason": answer.reason,
    }  # fmt: skip
    assert errors(log) == [answer.status.message]
    far = rt.submit_mission(Mission(np.array([[1.0, 0.0, 0.0]]), np.array([0.0, 12.0, 5.0])))
    assert (
        far.reason == "poses[1] is 13 m from the odom origin, outside the workspace (workspace_radius_m = 10)"
    )
    edge = Mission(np.zeros((0, 3)), np.array([0.0, 6.0, 8.0]))  # exactly 10 m: inside
    assert rt.submit_mission(edge).verdict is Verdict.ACCEPTED
    rt.update_settings(max_mission_time_s=1.0)
    slow = rt.submit_mission(Mission(np.zeros((0, 3)), np.array([0.0, 0.0, 9.5])))
    t_min = 2 * math.sqrt(9.5 / A_MAX)
    assert (
        slow.reason == f"the mission needs at least {t_min:.0f} s of flight, more than max_mission_time_s = 1"
    )
    assert (rt.counters["missions_received"], rt.counters["missions_rejected"]) == (4, 3)
    assert rt.counters["missions_accepted"] == 1


def test_the_time_bound_is_from_where_the_vehicle_is() -> None:
    rt, _, _ = runtime(max_mission_time_s=1.0)
    mission = Mission(np.zeros((0, 3)), np.array([0.0, 0.0, 9.0]))
    rt.on_odometry(0.0, at(z=-40.0))  # 49 m below: 2.4 s at least
    assert "needs at least 2 s" in rt.submit_mission(mission).reason
    rt.on_odometry(0.1, at(z=8.0))
    assert rt.submit_mission(mission).verdict is Verdict.ACCEPTED


def test_an_unreadable_waypoint_message_is_counted_as_received_and_refused() -> None:
    rt, log, _ = runtime()
    answer = rt.reject_waypoints("waypoints: the pose list is empty")
    assert answer.verdict is Verdict.REJECTED and answer.reason == "waypoints: the pose list is empty"
    assert answer.status.values["missions_received"] == 1 and answer.status.values["missions_rejected"] == 1
    assert errors(log) == ["waypoint list rejected: waypoints: the pose list is empty; no mission change"]


def test_accepted_missions_are_numbered_and_a_copy_names_the_pending_one() -> None:
    rt, log, _ = runtime()
    first = rt.submit_mission(SHORT)
    assert (first.verdict, first.mission_id, first.reason) == (Verdict.ACCEPTED, 1, "")
    assert infos(log) == ["mission 1 received: 1 waypoints, final rest point [2.0, 2.0, 2.0] m"]
    copy = rt.submit_mission(Mission(SHORT.waypoints_m.copy(), SHORT.final_position_m.copy()))
    assert (copy.verdict, copy.mission_id, copy.reason) == (
        Verdict.DUPLICATE,
        1,
        "identical to the latest mission",
    )
    rt.submit_mission(SHORT)
    assert infos(log)[1:] == [
        "waypoint list identical to mission 1: ignored (further copies are ignored without a log line)"
    ]
    assert rt.counters["missions_duplicate"] == 2
    assert rt.submit_mission(OTHER).mission_id == 2
    assert rt.submit_mission(SHORT).mission_id == 3  # not a copy of the latest any more
    assert rt.submit_mission(SHORT).verdict is Verdict.DUPLICATE
    assert sum("identical to mission 3" in m for m in infos(log)) == 1  # logged again, once
    assert rt.counters["missions_accepted"] == 3 and rt.mission_id == 0  # nothing flies until a cycle


def test_a_copy_while_nothing_is_pending_names_the_flying_mission() -> None:
    rt, _, _ = runtime()
    rt.submit_mission(SHORT)
    rt.cancel()  # forgets the pending mission and the comparison
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED


# ---- odometry and setpoints


def test_the_first_odometry_sets_the_idle_hold_point_and_older_stamps_are_ignored() -> None:
    rt, _, _ = runtime()
    assert rt.latest is None and rt.setpoint(0.0) is None
    rt.on_odometry(1.0, at(1.0, 2.0, 3.0, psi=0.5) + np.r_[0, 0, 0, 1.0, 0, 0, 0.1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(at(1.0, 2.0, 3.0, psi=0.5)))
    assert rt.law.phase is Phase.IDLE
    rt.on_odometry(1.0, at(9.0))  # a repeat
    rt.on_odometry(0.5, at(9.0))  # out of order
    rt.on_odometry(1.0 + 5e-10, at(9.0))  # within the stamp resolution
    assert rt.latest.t_s == 1.0 and rt.latest.x[0] == 1.0
    rt.on_odometry(1.01, at(4.0))
    assert rt.latest.t_s == 1.01 and rt.latest.x[0] == 4.0
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(at(1.0, 2.0, 3.0, psi=0.5)))  # kept


def test_idle_setpoints_hold_the_first_point_and_hover_there() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    t_apply, u = rt.setpoint_at(0.0)
    assert t_apply == pytest.approx(0.01)  # odometry arrived 0 s old: the lead is the 10 ms margin
    assert rt.link_delay_s() == 0.0
    np.testing.assert_allclose(u, [CFG.vehicle.hover_thrust_n, 0, 0, 0], atol=1e-9)
    rt.update_settings(latency_compensation=False)
    assert rt.setpoint_at(0.0)[0] == 0.0 and rt.lead_s() == 0.0


def test_invalid_odometry_stops_the_setpoints_and_is_logged_once_a_second() -> None:
    rt, log, wall = runtime()
    rt.on_odometry(0.0, at())
    for _ in range(3):
        rt.on_odometry_invalid(0.01, "odometry: non-finite value nan at pose.position.x")
    assert rt.counters["odom_errors"] == 3
    assert errors(log) == ["odometry rejected: odometry: non-finite value nan at pose.position.x"]
    assert rt.setpoint(0.02) is None
    assert rt.counters["odom_losses"] == 1
    blind = [m for m in errors(log) if "not commanding" in m]
    assert blind == [
        "odometry invalid (odometry: non-finite value nan at pose.position.x): not commanding "
        "(the autopilot's failsafe holds the vehicle)"
    ]
    wall.t_s += 1.0
    rt.on_odometry_invalid(0.03, "again")
    assert errors(log)[-1] == "odometry rejected: again"
    rt.on_odometry(0.04, at())
    assert rt.setpoint(0.05) is not None  # a valid sample ends it
    assert rt.counters["odom_losses"] == 1
    assert any(m.startswith("odometry back after 0.03 s: holding") for m in infos(log))


def test_stale_odometry_is_stale_only_past_the_timeout() -> None:
    rt, log, _ = runtime(odom_timeout_s=0.3)
    rt.on_odometry(1.0, at())
    assert rt.setpoint(1.29) is not None
    assert rt.setpoint(1.31) is None
    assert any("odometry stale (0.310 s old, timeout 0.3 s)" in m for m in errors(log))
    assert rt.setpoint(1.5) is None and rt.counters["odom_losses"] == 1  # one loss, however long
    out = rt.run_cycle(1.5)
    assert out.status.level is Level.ERROR
    assert out.status.message == (
        "odometry stale (0.500 s old, timeout 0.3 s): not commanding, no new plan"
        " (the autopilot's failsafe holds)"
    )
    assert out.status.values["commanding"] is False and out.status.values["odom_losses"] == 1


def test_lockstep_odometry_is_never_stale_by_the_clock() -> None:
    rt, _, _ = runtime(lockstep=True, odom_timeout_s=0.3)
    rt.on_odometry(1.0, at())
    assert rt.setpoint(50.0) is not None
    assert rt.lead_s() == 0.0


def test_a_lockstep_gap_counts_a_loss_and_holds_where_it_came_back_when_idle() -> None:
    rt, log, _ = runtime(lockstep=True, odom_timeout_s=0.3)
    rt.on_odometry(0.0, at(0.0))
    rt.on_odometry(0.3, at(0.5))  # 0.3 s: not a gap
    assert rt.counters["odom_losses"] == 0
    rt.on_odometry(0.61, at(1.0))  # 0.31 s without odometry
    assert rt.counters["odom_losses"] == 1
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(at(1.0)))  # idle: hold where it is now
    rt.submit_mission(SHORT)
    rt.answer_step(0.61)
    assert "no odometry for 0.31 s (simulated time): braking in place, replanning" in errors(log)


def test_the_setpoint_stream_stall_is_measured_in_wall_time_and_logged() -> None:
    rt, log, wall = runtime()
    rt.on_odometry(0.0, at())
    rt.setpoint(0.0)
    wall.t_s += 0.1
    rt.setpoint(0.0)
    assert warnings(log) == []  # 100 ms is not a stall
    wall.t_s += 0.25
    rt.setpoint(0.0)
    assert warnings(log) == ["setpoint stream stalled for 250 ms"]
    assert rt.run_cycle(0.0).status.values["setpoint_gap_max_ms"] == pytest.approx(250.0)
    assert rt.run_cycle(0.0).status.values["setpoint_gap_max_ms"] == 0.0  # reset by each report


# ---- verbs


def test_hold_resume_and_cancel_say_what_they_did() -> None:
    rt, log, _ = runtime()
    assert rt.hold() == type(rt.hold())(False, "no odometry yet: nothing to hold")
    assert said(rt.resume()) == (False, "not holding: nothing to resume")
    assert said(rt.cancel()) == (
        False,
        "no mission flying or waiting: nothing to cancel",
    )
    rt.on_odometry(0.0, at(1.234, -2.0, 3.0))
    held = rt.hold()
    assert (held.success, held.message) == (True, "holding at [1.23, -2.0, 3.0] m: no mission flying")
    assert infos(log)[-1] == "hold: holding at [1.23, -2.0, 3.0] m: no mission flying"
    again = rt.hold()
    assert (again.success, again.message) == (True, "already holding at [1.23, -2.0, 3.0] m; mission 0 kept")
    out = rt.run_cycle(0.0)
    assert out.status.level is Level.OK and out.status.values["held"] is True
    assert (
        out.status.message == "holding at [1.23, -2.0, 3.0] m (hold service): mission 0 kept, resume goes on"
    )
    resumed = rt.resume()
    assert (resumed.success, resumed.message) == (True, "resumed: no mission to fly")
    assert rt.run_cycle(0.0).status.values["held"] is False
    rt.submit_mission(SHORT)
    rt.submit_mission(OTHER)
    cancelled = rt.cancel()
    assert cancelled.success
    assert cancelled.message == "cancelled mission 2 (waiting): hovering at [1.23, -2.0, 3.0] m"
    assert rt.run_cycle(0.0).status.values["mission_pending"] == 0


# ---- another commander


def test_an_idle_planner_yields_while_another_commands_and_comes_back() -> None:
    rt, log, _ = runtime()
    rt.on_odometry(0.0, at())
    rt.set_conflict("another publisher on cmd_wrench")
    assert errors(log) == ["another publisher on cmd_wrench: not commanding while it lasts"]
    assert rt.setpoint(0.0) is None
    out = rt.run_cycle(0.0)
    assert out.status.level is Level.ERROR
    assert out.status.message == "another publisher on cmd_wrench: not commanding"
    assert out.status.values["conflict"] == "another publisher on cmd_wrench"
    assert out.status.values["commanding"] is False
    rt.set_conflict("another publisher on cmd_wrench")  # still there: said once, still yielding
    assert len(errors(log)) == 1 and infos(log) == []
    assert rt.setpoint(0.0) is None
    rt.set_conflict(None)
    assert infos(log)[-1] == "the command topic has no other publisher any more"
    assert rt.setpoint(0.01) is not None
    assert rt.run_cycle(0.01).status.values["conflict"] == ""


def test_await_graph_holds_every_setpoint_until_the_graph_was_watched() -> None:
    rt, _, _ = runtime(await_graph=True)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.0) is None
    rt.set_conflict(None, settled=False)
    assert rt.setpoint(0.0) is None
    rt.set_conflict(None, settled=True)
    assert rt.setpoint(0.0) is not None
    rt.set_conflict(None, settled=False)  # once settled, it stays settled
    assert rt.setpoint(0.0) is not None


# ---- what an idle cycle reports


def test_an_idle_cycle_reports_what_it_is_doing() -> None:
    rt, _, _ = runtime(lockstep=True)
    out = rt.run_cycle(0.0)
    assert (out.status.level, out.status.message) == (
        Level.OK,
        "idle: no odometry yet, waiting for waypoints",
    )
    rt.on_odometry(0.0, at())
    out = rt.run_cycle(0.0)
    assert (out.status.level, out.status.message) == (Level.OK, "idle: holding hover, waiting for waypoints")
    v = out.status.values
    assert (v["mission_id"], v["phase"], v["cycle"], v["status"], v["source"]) == (
        0,
        "idle",
        0,
        "none",
        "none",
    )
    assert (v["clock_mode"], v["solve_budget_ms"], v["commanding"], v["held"]) == (
        "lockstep",
        0.0,
        True,
        False,
    )
    assert v["time_s"] == "0.000000" and v["mission_start_s"] == "nan" and v["capture_time_s"] == "nan"
    assert math.isnan(v["solve_ms"]) and math.isnan(v["cost_J"]) and v["iterations"] == 0
    assert (v["n_phases"], v["fallback"], v["cold"], v["mission_pending"]) == (0, False, False, 0)
    assert v["expected_latency_ms"] == pytest.approx(CFG.planner.initial_latency_s * 1e3)
    assert v["command_source"] == "none"
    assert out.plan is None and out.mission_status is None
    rt.submit_mission(SHORT)
    rt2, _, _ = runtime()
    rt2.on_odometry(0.0, at())
    rt2.submit_mission(SHORT)
    out = rt2.run_cycle(0.0)  # realtime: built by the builder thread, which is not running here
    assert out.status.message == "idle: holding hover, mission pending"
    assert out.status.values["mission_pending"] == 1
    assert out.status.values["clock_mode"] == "realtime"


def test_before_the_first_mission_lockstep_answers_nothing() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    answer = rt.answer_step(0.0)
    assert answer.setpoint is None and answer.output is None


def test_a_report_stamps_its_time_after_the_epoch() -> None:
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=log, epoch_s=1765000000.0)
    rt.on_odometry(2.5, at())
    assert rt.run_cycle(2.5).status.values["time_s"] == "1765000002.500000"


# ---- suspension, release and the closed door (the managed planner's transitions)


def test_suspended_nothing_is_commanded_planned_or_answered() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    answer = rt.suspend()
    assert (answer.success, answer.message) == (True, "not commanding: no mission flying")
    assert rt.suspended
    assert said(rt.suspend()) == (False, "already suspended")
    rt.submit_mission(SHORT)  # taken while suspended, started at wake
    assert rt.setpoint(0.0) is None and rt.run_cycle(0.0) is None
    step = rt.answer_step(0.0)
    assert step.setpoint is None and step.output is None
    assert rt.mission_id == 0


def test_wake_holds_where_the_vehicle_is_now_when_idle() -> None:
    rt, _, _ = runtime()
    assert said(rt.wake()) == (False, "not suspended")
    rt.suspend()
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.on_odometry(0.5, at(4.0, 5.0, 6.0))  # the failsafe moved it meanwhile
    woke = rt.wake()
    assert (woke.success, woke.message) == (True, "commanding: holding at [4.0, 5.0, 6.0] m")
    assert not rt.suspended
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(at(4.0, 5.0, 6.0)))
    assert rt.setpoint(0.5) is not None
    blind, _, _ = runtime()
    blind.suspend()
    woke = blind.wake()
    assert (woke.success, woke.message) == (True, "commanding")


def test_wake_after_a_hold_keeps_holding_the_held_point() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at(1.0, 0.0, 1.0))
    rt.hold()
    rt.suspend()
    rt.on_odometry(0.1, at(3.0, 0.0, 1.0))
    assert rt.wake().message == "commanding: holding at [3.0, 0.0, 1.0] m"
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(at(1.0, 0.0, 1.0)))  # the hold stands


def test_release_drops_the_missions_and_says_which() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    assert said(rt.release()) == (True, "released 0 NLPs and no mission")
    rt.submit_mission(SHORT)
    rt.submit_mission(OTHER)
    rt.hold()
    released = rt.release()
    assert (released.success, released.message) == (True, "released 0 NLPs and mission 2 (waiting)")
    out = rt.run_cycle(0.0)
    assert out.status.values["mission_pending"] == 0 and out.status.values["held"] is False
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(at(1.0, 2.0, 3.0)))
    assert rt.submit_mission(OTHER).verdict is Verdict.ACCEPTED  # not a copy of a forgotten mission


def test_release_waits_for_a_running_cycle_and_gives_up_saying_so() -> None:
    rt, _, _ = runtime()
    rt.submit_mission(SHORT)
    assert rt._cycle_token.acquire(blocking=False)  # a cycle is running
    try:
        answer = rt.release(timeout_s=0.01)
    finally:
        rt._cycle_token.release()
    assert (answer.success, answer.message) == (False, "a cycle still ran after 0.01 s: nothing released")
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED  # the missions were dropped all the same


def test_a_closed_door_refuses_every_mission_with_its_reason_until_opened() -> None:
    rt, log, _ = runtime()
    rt.close_door("the planner is inactive")
    answer = rt.submit_mission(SHORT)
    assert (answer.verdict, answer.reason) == (Verdict.REJECTED, "the planner is inactive")
    assert errors(log) == ["waypoint list rejected: the planner is inactive; no mission change"]
    rt.close_door(None)
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED


# ---- what the diagnostics report, field by field


REQUIRED_FIELDS = (
    "mission_id phase cycle time_s status source solve_ms iterations cost_J horizon_T_s active_waypoint"
    " n_targets n_phases fallback cold fallbacks solver_failures odom_fallbacks deadline_misses"
    " latency_compensation_ms expected_latency_ms odom_age_ms setpoint_lead_ms mission_start_s"
    " mission_build_s mission_nlps_built nlps capture_time_s missions_rejected missions_duplicate"
    " last_rejection mission_pending odom_errors odom_losses commanding command_source cycle_exceptions"
    " command_fallbacks nonfinite_plans thread_restarts conflict held clock_mode solve_budget_ms"
    " setpoint_gap_max_ms"
).split()
COUNTERS = (
    "odom_fallbacks deadline_misses missions_rejected missions_duplicate odom_errors odom_losses"
    " cycle_exceptions command_fallbacks nonfinite_plans thread_restarts"
).split()


def test_every_diagnostics_field_is_there_and_the_counters_start_at_zero() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    values = rt.run_cycle(0.0).status.values
    assert set(REQUIRED_FIELDS) <= set(values), sorted(set(REQUIRED_FIELDS) - set(values))
    assert {k: values[k] for k in COUNTERS} == dict.fromkeys(COUNTERS, 0)
    assert all(type(values[k]) is int for k in COUNTERS)
    assert (values["active_waypoint"], values["n_targets"], values["last_rejection"]) == (0, 0, "")
    assert math.isnan(values["horizon_T_s"]) and values["setpoint_lead_ms"] == 0.0


def test_two_unreadable_waypoint_messages_count_two_received() -> None:
    rt, _, _ = runtime()
    rt.reject_waypoints("a")
    assert rt.reject_waypoints("b").status.values["missions_received"] == 2


def test_the_expected_latency_is_the_median_of_the_cycle_solves_not_the_first() -> None:
    from vhmpc_ros.core.controller import CommandSource, CycleReport

    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())

    def report(solve_s: float) -> CycleReport:
        return CycleReport(0.0, None, CommandSource.SOLVED, solve_s, 1, 1.0, 1.0, 0, 1, False)

    # a mission start: its own first solve, not counted as a cycle
    rt._record(dataclasses.replace(report(0.5), status=SolveStatus.OPTIMAL), first=True, count=False)
    for solve_s in (0.02, 0.03, 0.04):
        rt._record(dataclasses.replace(report(solve_s), status=SolveStatus.OPTIMAL), first=False)
    rt._record(report(9.0), first=False)  # no status: not a solve, not counted
    values = rt.run_cycle(0.0).status.values
    assert values["expected_latency_ms"] == pytest.approx(30.0)
    assert values["cycle"] == 3 and values["deadline_misses"] == 0


def test_the_start_line_gives_the_first_solve_in_milliseconds(monkeypatch: pytest.MonkeyPatch) -> None:
    from vhmpc_ros.core.controller import VhMpc

    real = VhMpc.cycle

    def one_second(self, t_s, x):
        return dataclasses.replace(real(self, t_s, x), solve_time_s=1.0)  # every solve took 1 s

    monkeypatch.setattr(VhMpc, "cycle", one_second)
    _, log, _ = flying_short(2)
    started = [m for m in infos(log) if "started from" in m]
    assert len(started) == 1 and "first solve 1000 ms" in started[0], started


def test_a_held_planner_still_reports_a_fault_as_an_error() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at())
    rt.hold()
    rt.on_odometry_invalid(0.01, "nan in pose")
    out = rt.run_cycle(0.01)
    assert out.status.level is Level.ERROR
    assert out.status.message.startswith("odometry invalid (nan in pose): not commanding")


def test_close_returns_within_its_timeout_when_a_cycle_hangs() -> None:
    import threading

    stuck = threading.Event()
    entered = threading.Event()

    def publish(output) -> None:
        entered.set()
        stuck.wait(30.0)

    log, wall = ListLog(), Wall()
    rt = PlannerRuntime(DET, RuntimeSettings(), clock=lambda: 0.0, publish=publish, log=log, wall=wall)
    rt.on_odometry(0.0, at())
    rt.start()
    rt.request_cycle()
    assert entered.wait(10.0), "the solver thread did not publish"
    closer = threading.Thread(target=rt.close, kwargs={"timeout_s": 0.2}, daemon=True)
    closer.start()
    closer.join(10.0)
    hung = closer.is_alive()
    stuck.set()
    assert not hung, "close() waited past its timeout for a hung solver thread"


def test_a_flight_counts_its_cycles_and_reports_its_phases() -> None:
    rt, _, f = flying_short(31)  # 0.31 s: the start and three cycles
    values = f.last().values
    assert values["mission_id"] == 1 and values["cycle"] == 4
    assert values["n_phases"] == 2 and values["horizon_T_s"] > 0.5
    assert values["mission_nlps_built"] == 3 and values["nlps"] == 3


def test_a_second_mission_with_the_same_settings_builds_no_nlp() -> None:
    rt, log, f = flying_short(11)
    rt.submit_mission(OTHER)
    f.steps(11)
    values = f.last().values
    assert values["mission_id"] == 2 and values["mission_nlps_built"] == 0 and values["nlps"] == 3
    assert values["cycle_exceptions"] == 0


def test_a_cancelled_flight_hovers_with_no_mission_and_no_exception() -> None:
    rt, _, f = flying_short(11)
    rt.cancel()
    f.steps(11)
    values = f.last().values
    assert values["phase"] == "idle" and values["cycle_exceptions"] == 0 and values["n_targets"] == 0
    assert values["nlps"] == 3  # the idle controller keeps the built NLPs


def test_realtime_plans_start_after_the_expected_latency_and_never_go_back() -> None:
    now = {"t": 0.0}
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: now["t"], log=log, wall=Wall())
    rt.on_odometry(0.0, at(0.0, 0.0, 2.0))
    rt.set_conflict(None, settled=True)
    rt.submit_mission(SHORT)
    assert rt.build_pending()
    out = rt.run_cycle(0.0)
    assert rt.mission_id == 1 and out.status.values["cycle_exceptions"] == 0
    start_s = rt.controller.plan.t0_s
    assert start_s == pytest.approx(0.05 + rt.lead_s())  # the initial latency, then the link's lead
    assert out.status.values["latency_compensation_ms"] == pytest.approx(start_s * 1e3)
    now["t"] = 0.01
    rt.on_odometry(0.01, at(0.0, 0.0, 2.0))
    rt.run_cycle(0.01)
    assert rt.controller.plan.t0_s >= start_s  # a later plan never starts earlier


# ---- survivors of `make mutate` (runtime group), each killed by its outcome


def test_without_a_log_the_lines_go_to_the_planner_logger(caplog: pytest.LogCaptureFixture) -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True))
    with caplog.at_level("INFO", logger="vhmpc.planner"):
        rt.submit_mission(SHORT)
    assert [r.getMessage() for r in caplog.records if r.name == "vhmpc.planner"] == [
        "mission 1 received: 1 waypoints, final rest point [2.0, 2.0, 2.0] m"
    ]


def test_dead_threads_are_restarted_said_and_the_builder_builds_what_waits() -> None:
    import threading
    import time

    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: 0.0, log=log, wall=Wall())
    rt.on_odometry(0.0, at(0.0, 0.0, 2.0))
    rt.set_conflict(None, settled=True)
    rt.submit_mission(SHORT)  # waits: no builder thread runs yet
    rt._build_due.clear()  # as a builder that took the request and died would have left it
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()
    rt._solver_thread = rt._builder_thread = dead
    try:
        rt.setpoint(0.0)  # the watchdog runs with every setpoint
        assert errors(log) == [
            "vhmpc_solver thread died; restarted (restart 1); braking in place until the next plan",
            "vhmpc_builder thread died; restarted (restart 2); braking in place until the next plan",
        ]
        deadline = time.monotonic() + 30.0
        while rt.mission_id != 1 and time.monotonic() < deadline:
            rt.run_cycle(0.0)  # starts the mission once the restarted builder has built it
            time.sleep(0.05)
        assert rt.mission_id == 1, "the restarted builder never built the waiting mission"
    finally:
        rt.close(5.0)


def test_a_lockstep_gap_longer_than_the_plan_age_replans_cold_at_once() -> None:
    rt, log, f = flying_short(25)
    for _ in range(60):  # 0.6 s without odometry (dropped): the plant flies its last input
        f.plant.advance(f.setpoints[-1], 0.01)
    t = f.plant.time_s
    rt.on_odometry(t, f.plant.state)
    answer = rt.answer_step(t)
    assert answer.output is not None and answer.output.status.values["cold"] is True
    assert f"replanned from the current state at t = {t:.3f} s" in infos(log)


def test_wake_while_flying_replans_at_once_from_where_the_vehicle_is() -> None:
    rt, log, f = flying_short(25)  # the next cycle is due at 0.3 s
    assert said(rt.suspend()) == (True, "not commanding: mission 1 kept")
    f.plant.advance(f.setpoints[-1], 0.02)
    t, x = f.plant.time_s, f.plant.state
    rt.on_odometry(t, x)
    woke = rt.wake()
    at_m = np.round(x[0:3], 2).tolist()
    assert said(woke) == (True, f"commanding: mission 1 replanned from {at_m} m")
    answer = rt.answer_step(t)  # 0.27 s: before the cycle boundary, the replan runs at once
    assert answer.output is not None and answer.output.status.values["cold"] is True
    assert answer.setpoint is not None


def test_a_flight_started_while_yielding_replans_warm_when_the_other_leaves() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at(0.0, 0.0, 2.0))
    rt.set_conflict("another publisher on cmd_wrench")
    rt.submit_mission(SHORT)
    first = rt.answer_step(0.0)
    assert first.setpoint is None and rt.mission_id == 1  # planned, not commanded
    rt.set_conflict(None)
    rt.on_odometry(0.01, at(0.0, 0.0, 2.0))
    answer = rt.answer_step(0.01)  # no gap: the plan in use is still a warm start
    assert answer.setpoint is not None
    assert answer.output is not None and answer.output.status.values["cold"] is False


# ---- survivors of the runtime group run whole (in part), each killed by its outcome


@pytest.mark.parametrize("factor, forgotten", [(0.98, 0), (1.02, 1)])
def test_setpoints_are_forgotten_only_past_half_a_full_torque_step_plus_the_rate_slack(
    factor: float, forgotten: int
) -> None:
    """Realtime: odometry whose body rates are off the prediction by just under / over the
    threshold 0.5 tau_max / I span + 0.2 rad/s keeps / forgets the setpoints sent, counted once each."""
    from vhmpc_ros.core.delay import predict_state
    from vhmpc_ros.core.runtime import CHECK_FLOWN_RATE_RADPS

    clock = [1.0]
    settings = RuntimeSettings(lockstep=False, command_ahead_s=0.1, latency_compensation=False)
    rt = PlannerRuntime(DET, settings, clock=lambda: clock[0], wall=lambda: clock[0])
    x = np.zeros(12)
    x[2], x[6] = 2.0, 0.3
    rt.on_odometry(1.0, x)
    sent = rt.setpoint_schedule(1.0)
    flown = predict_state(lambda t, y: sent[0][1], CFG.vehicle, x, 1.0, 1.01)
    alpha = CFG.limits.torque_xy_max_nm / max(CFG.vehicle.inertia_xx_kgm2, CFG.vehicle.inertia_yy_kgm2)
    threshold = 0.5 * alpha * 0.01 + CHECK_FLOWN_RATE_RADPS
    off = flown.copy()
    off[10] += factor * threshold  # pitch rate off the prediction
    rt.on_odometry(1.01, off)
    assert rt.counters["unflown_setpoints"] == forgotten
    # Once more from new setpoints: sent at 1.02, odometry at 1.03 as predicted, then at 1.04 off again.
    clock[0] = 1.02
    sent = rt.setpoint_schedule(1.02)

    def held(t_s: float, y: np.ndarray) -> np.ndarray:
        return [u for t_apply, u in sent if t_apply <= t_s + 1e-9][-1]

    start = predict_state(rt.law.command, CFG.vehicle, off, 1.01, sent[0][0])
    on_plan = predict_state(held, CFG.vehicle, start, sent[0][0], 1.03)
    rt.on_odometry(1.03, on_plan)
    again = predict_state(held, CFG.vehicle, on_plan, 1.03, 1.04)
    again[10] += factor * threshold
    rt.on_odometry(1.04, again)
    assert rt.counters["unflown_setpoints"] == 2 * forgotten


def test_a_resumed_flight_brakes_then_replans_cold_from_where_it_is() -> None:
    rt, log, f = flying_short(11)
    rt.hold()
    f.steps(5)
    where = np.round(rt._latest.x[0:3], 2).tolist()  # the last odometry it was given
    answer = rt.resume()
    assert (answer.success, answer.message) == (True, f"resumed mission 1: replanning from {where} m")
    assert infos(log)[-1] == f"resume: resumed mission 1: replanning from {where} m"
    assert not rt.law.tracking  # braking in place until the replan
    f.steps(1)  # lockstep: the next step runs that cycle, from straight lines
    values = f.last().values
    assert values["held"] is False and values["cold"] is True and rt.law.tracking


def test_cancelling_a_flight_with_a_mission_waiting_drops_both_and_holds_where_it_is() -> None:
    rt, log, f = flying_short(11)
    rt.submit_mission(OTHER)
    latest = rt._latest.x.copy()  # the last odometry it was given
    where = np.round(latest[0:3], 2).tolist()
    answer = rt.cancel()
    said_ = f"cancelled mission 1, mission 2 (waiting): hovering at {where} m"
    assert (answer.success, answer.message) == (True, said_)
    assert infos(log)[-1] == f"cancel: {said_}"
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(latest))
    assert rt.law.phase is Phase.IDLE
    f.steps(1)  # lockstep: the next step runs the cycle that drops the mission
    assert f.last().values["phase"] == "idle" and f.last().values["mission_pending"] == 0


def test_releasing_a_flight_drops_it_its_nlps_and_the_mission_waiting() -> None:
    rt, _, _ = flying_short(11)
    rt.submit_mission(OTHER)
    latest = rt._latest.x.copy()
    answer = rt.release()
    assert (answer.success, answer.message) == (True, "released 3 NLPs and mission 1, mission 2 (waiting)")
    np.testing.assert_array_equal(rt.law.hold_state, brake_state(latest))
    assert rt.law.phase is Phase.IDLE and not rt.law.tracking and rt.controller.problems == ()


# ---- The runtime's setpoint schedule, its check that the vehicle flew what was sent, and a refused build.
#
# Survivors of `make mutate` (runtime group) in ``PlannerRuntime._ahead``, ``_check_flown``,
# ``_forget`` and ``_feedback_delay_s``, each killed by what the vehicle is sent or what the
# diagnostics count:
#
# - the schedule sent ahead (realtime, ``command_ahead_s``): one setpoint per 10 ms of it (a
#   quotient just under a whole number of steps included), stamped in the runtime's clock, each
#   the law's command at its own stamp for the state the ones before it lead to; a law that
#   raises or turns non-finite part way leaves the setpoints before it;
# - ``unflown_setpoints``: odometry is compared with the prediction only when setpoints were
#   held and the samples are at most 50 ms apart (50 ms included), past the threshold only (the
#   threshold itself is not past it), on the body-rate difference (a spinning vehicle that flies
#   its setpoints keeps them), the prediction going on under the law after the setpoints sent;
# - a mission refused at its build: a re-published copy of the flying mission is said once;
# - a runtime switched to lockstep plans for no link delay, whatever realtime odometry came before.
#
# Hand-made states and plans, a fake wall clock, no solve but in the last two tests.

STEP_S = 0.01  # one setpoint per 10 ms
HOVER_U = np.array([CFG.vehicle.hover_thrust_n, 0.0, 0.0, 0.0])
BARE = Mission(np.zeros((0, 3)), np.array([0.0, 0.0, 2.5]))  # no waypoint: straight to its rest point
ALPHA = CFG.limits.torque_xy_max_nm / max(CFG.vehicle.inertia_xx_kgm2, CFG.vehicle.inertia_yy_kgm2)


def realtime(clock: list[float], ahead_s: float = 0.0) -> PlannerRuntime:
    """A realtime runtime on the clock the test moves, stamping setpoints at now (no lead)."""
    settings = RuntimeSettings(lockstep=False, command_ahead_s=ahead_s, latency_compensation=False)
    return PlannerRuntime(DET, settings, clock=lambda: clock[0], log=ListLog(), wall=Wall())


def threshold(span_s: float) -> float:
    """The body-rate difference past which odometry span_s after the previous shows setpoints unflown."""
    return 0.5 * ALPHA * span_s + CHECK_FLOWN_RATE_RADPS


def moving() -> np.ndarray:
    x = at(z=2.0)
    x[3], x[6], x[9] = 1.0, 0.2, 0.3  # moving, rolled and rolling: the law works on it
    return x


def ramp(t0_s: float, x: np.ndarray, durations_s=(1.0,), broken_from: int | None = None) -> Trajectory:
    """A plan holding x whose thrust rises 2 N/s from hover (its phases from ``broken_from`` on: NaN)."""
    k = len(durations_s)
    states = np.tile(x, (k, 2, 1))
    knots = np.concatenate([[0.0], np.cumsum(durations_s)])
    controls = np.zeros((k, 2, 4))
    for i in range(k):
        for j, t in enumerate(knots[i : i + 2]):
            controls[i, j] = HOVER_U + [2.0 * t, 0.0, 0.0, 0.0]
    if broken_from is not None:
        controls[broken_from:] = np.nan
    return Trajectory(t0_s, np.array(durations_s, dtype=float), states, controls)


class BreaksAt:
    """A plan whose feed-forward raises from t_break on (a broken plan the law reads)."""

    def __init__(self, plan: Trajectory, t_break_s: float) -> None:
        self.plan, self.t_break_s = plan, t_break_s

    def state_at(self, t_s: float) -> np.ndarray:
        return self.plan.state_at(t_s)

    def control_at(self, t_s: float) -> np.ndarray:
        if t_s >= self.t_break_s:
            raise FloatingPointError("plan evaluated past its end")
        return self.plan.control_at(t_s)


def fly(rt: PlannerRuntime, plan) -> None:
    """Make the runtime's law follow a hand-made plan (as after a cycle that planned it)."""
    rt._law = dataclasses.replace(rt.law, phase=Phase.FLYING, source=CommandSource.SOLVED, plan=plan)


def nominal(law, t0_s: float, x: np.ndarray, u: np.ndarray, n: int) -> list[tuple[float, np.ndarray]]:
    """The law's setpoints every 10 ms after (t0, x, u) on the nominal model, each held 10 ms."""
    out = [(t0_s, u)]
    for k in range(1, n + 1):
        x = rk4_step(x, u, STEP_S, CFG.vehicle)
        u = law.command(t0_s + k * STEP_S, x)
        out.append((t0_s + k * STEP_S, u))
    return out


# ---- the schedule sent ahead


@pytest.mark.parametrize("ahead_s", [0.0, 0.07, 0.1, 0.29])  # 0.29 / 0.01 = 28.999999999999996
@pytest.mark.parametrize("law", ["hover", "plan"])
def test_the_schedule_is_a_setpoint_per_10_ms_ahead_each_the_laws_at_its_stamp(
    ahead_s: float, law: str
) -> None:
    clock = [1.0]
    rt = realtime(clock, ahead_s)
    x = moving()
    rt.on_odometry(1.0, x)
    if law == "plan":
        fly(rt, ramp(1.0, at(z=2.0)))  # its feed-forward changes with time: read at each stamp
    schedule = rt.setpoint_schedule(1.0)
    n = round(ahead_s / STEP_S)
    assert len(schedule) == 1 + n
    times = [t for t, _ in schedule]
    assert times == pytest.approx([1.0 + k * STEP_S for k in range(n + 1)], abs=1e-12)
    expected = nominal(rt.law, 1.0, x, rt.law.command(1.0, x), n)
    for (t_k, u_k), (_, want) in zip(schedule, expected, strict=True):
        np.testing.assert_allclose(u_k, want, rtol=0, atol=1e-9, err_msg=f"setpoint at {t_k}")


def test_a_plan_that_raises_part_way_leaves_the_setpoints_before_it() -> None:
    clock = [1.0]
    rt = realtime(clock, 0.1)
    x = at(z=2.0)
    rt.on_odometry(1.0, x)
    fly(rt, BreaksAt(ramp(1.0, x), t_break_s=1.045))
    schedule = rt.setpoint_schedule(1.0)
    assert [t for t, _ in schedule] == pytest.approx([1.0, 1.01, 1.02, 1.03, 1.04], abs=1e-12)
    assert all(np.all(np.isfinite(u)) for _, u in schedule)


def test_a_plan_that_turns_non_finite_part_way_leaves_the_finite_setpoints_before_it() -> None:
    clock = [1.0]
    rt = realtime(clock, 0.1)
    x = at(z=2.0)
    rt.on_odometry(1.0, x)
    fly(rt, ramp(1.0, x, durations_s=(0.045, 1.0), broken_from=1))  # NaN controls from 1.045 s
    schedule = rt.setpoint_schedule(1.0)
    assert [t for t, _ in schedule] == pytest.approx([1.0, 1.01, 1.02, 1.03, 1.04], abs=1e-12)
    assert all(np.all(np.isfinite(u)) for _, u in schedule)
    assert rt.counters["command_fallbacks"] == 0  # the first was good: no fallback, the law kept


# ---- unflown setpoints: what odometry is compared with the prediction


def sent_at_rest(clock: list[float], t_s: float) -> tuple[PlannerRuntime, np.ndarray]:
    """A runtime that got odometry at rest at t and sent its setpoint for t (hover, no torque)."""
    clock[0] = t_s
    rt = realtime(clock)
    x = at(z=2.0)
    rt.on_odometry(t_s, x)
    (stamp, u), *_ = rt.setpoint_schedule(t_s)
    assert stamp == t_s and np.array_equal(u, HOVER_U)
    return rt, x


@pytest.mark.parametrize("above, forgotten", [(False, 0), (True, 1)])
def test_a_rate_difference_of_exactly_the_threshold_keeps_the_setpoints(above: bool, forgotten: int) -> None:
    """At rest the setpoint sent has no torque, so the rates predicted 10 ms on are 0 exactly: odometry
    with a pitch rate of exactly the threshold is not past it; one ulp more is."""
    clock = [1.0]
    rt, x = sent_at_rest(clock, 1.0)
    off = x.copy()
    limit = threshold(1.01 - 1.0)
    off[10] = np.nextafter(limit, np.inf) if above else limit
    rt.on_odometry(1.01, off)
    assert rt.counters["unflown_setpoints"] == forgotten
    assert rt.run_cycle(1.01).status.values["unflown_setpoints"] == forgotten


@pytest.mark.parametrize("off_by, forgotten", [(0.0, 0), (2.0, 1)])
def test_odometry_50_ms_on_is_still_compared_the_law_predicting_after_the_setpoint_sent(
    off_by: float, forgotten: int
) -> None:
    """One setpoint sent at 0 s (held 10 ms), odometry at 0.05 s: 50 ms apart is not too far apart; the
    prediction goes on under the law after that setpoint (at rest: no torque, rates 0)."""
    clock = [0.0]
    rt, x = sent_at_rest(clock, 0.0)
    later = x.copy()
    later[9] = off_by * threshold(0.05)  # rolling off the prediction (or not at all)
    rt.on_odometry(0.05, later)
    assert rt.counters["unflown_setpoints"] == forgotten
    assert rt.latest.t_s == 0.05


def test_nothing_is_compared_before_any_setpoint_nor_across_more_than_50_ms() -> None:
    clock = [1.0]
    rt = realtime(clock)
    spinning = at(z=2.0)
    spinning[9:12] = 3.0, -3.0, 3.0  # far from anything predicted
    rt.on_odometry(1.0, at(z=2.0))
    rt.on_odometry(1.01, spinning)  # no setpoint sent yet: nothing to forget
    assert rt.counters["unflown_setpoints"] == 0
    clock[0] = 1.01
    assert rt.setpoint_schedule(1.01)  # sent, and held from 1.01 s
    rt.on_odometry(1.07, at(z=2.0))  # 60 ms on: too far apart to compare
    assert rt.counters["unflown_setpoints"] == 0


def test_a_spinning_vehicle_that_flies_its_setpoints_keeps_them_and_one_turned_back_does_not() -> None:
    clock = [1.0]
    rt = realtime(clock)
    x = at(z=2.0)
    x[9:12] = 0.8, -0.6, 1.0  # rolling, pitching and yawing: the law torques against it
    rt.on_odometry(1.0, x)
    (_, u), *_ = rt.setpoint_schedule(1.0)
    flown = predict_state(lambda t, y: u, CFG.vehicle, x, 1.0, 1.01)
    assert np.linalg.norm(flown[9:12]) > 2 * threshold(0.01)  # still spinning fast
    rt.on_odometry(1.01, flown)
    assert rt.counters["unflown_setpoints"] == 0
    clock[0] = 1.01
    (_, u), *_ = rt.setpoint_schedule(1.01)
    back = predict_state(lambda t, y: u, CFG.vehicle, flown, 1.01, 1.02)
    back[9:12] = -back[9:12]  # something else turned it the other way
    rt.on_odometry(1.02, back)
    assert rt.counters["unflown_setpoints"] == 1


# ---- a refused build, and a runtime switched to lockstep


def flying(rt: PlannerRuntime) -> None:
    """Start BARE (one phase: the quickest NLPs to build) as mission 1 from hover at 2 m."""
    rt.on_odometry(0.01, at(z=2.0))
    assert rt.submit_mission(BARE).verdict is Verdict.ACCEPTED
    assert rt.build_pending()
    rt.run_cycle(0.01)
    assert rt.mission_id == 1


def test_a_copy_of_the_flying_mission_after_a_refused_build_is_said_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=log, wall=Wall())
    flying(rt)

    def cannot(*args, **kwargs):
        raise ValueError("no NLP for it")

    monkeypatch.setattr(runtime_module, "VhMpc", cannot)
    assert rt.submit_mission(OTHER).verdict is Verdict.ACCEPTED
    assert rt.build_pending()
    assert rt.counters["missions_rejected"] == 1
    copy = rt.submit_mission(Mission(BARE.waypoints_m.copy(), BARE.final_position_m.copy()))
    assert (copy.verdict, copy.mission_id) == (Verdict.DUPLICATE, 1)  # compared with the flying one again
    rt.submit_mission(BARE)
    said = [m for m in infos(log) if m.startswith("waypoint list identical")]
    assert said == [
        "waypoint list identical to mission 1: ignored (further copies are ignored without a log line)"
    ]


def test_a_runtime_switched_to_lockstep_plans_for_no_link_delay() -> None:
    clock = [0.1]
    rt = PlannerRuntime(
        DET, RuntimeSettings(lockstep=False), clock=lambda: clock[0], log=ListLog(), wall=Wall()
    )
    rt.on_odometry(0.0, at(z=2.0))  # realtime: it arrived 100 ms old
    assert rt.link_delay_s() == pytest.approx(0.1)
    rt.update_settings(lockstep=True)  # simulated time from now on: answers are not delayed
    flying(rt)
    assert rt.controller.link_delay_s == 0.0
    assert rt.controller.tilt_limit_rad() == CFG.limits.tilt_max_rad  # the node tilt bound not shrunk


# ---- The late-plan refusal and the hold / resume / suspend / wake / release answers (`make mutate`).
#
# What test_mutation_runtime.py left open in these functions, pinned by what the operator and the
# diagnostics see: a plan handed over too late is not flown only in realtime with latency compensation
# and a clock, only past ``plan_late_s`` (not at it), and only for a plan just solved; each one is
# counted, named in the next report and logged (rate-limited) with its lateness, its solve time and the
# count so far. The verbs name the mission they keep or drop (a started mission, held, cancelled or
# failing to release), a release leaves nothing to replan, and a wake with no odometry says it does not
# know where the vehicle is. No NLP is built or solved: a mission is started with the controller's
# ``prepare`` and ``cycle`` replaced by ones that return at once.


class JustSolved:
    """A controller that has just handed over a plan (what the late-plan check looks at)."""

    def __init__(self, plan: object = "the new plan") -> None:
        self.plan = plan

    def abandon_plan(self) -> None:
        self.plan = None


def solved(solve_s: float, source: CommandSource = CommandSource.SOLVED) -> CycleReport:
    return CycleReport(0.0, SolveStatus.OPTIMAL, source, solve_s, 5, 1.0, 1.0, 0, 1, False)


def realtime_verbs(clock: list[float] | None, **settings) -> tuple[PlannerRuntime, ListLog, Wall]:
    log, wall = ListLog(), Wall()
    rt = PlannerRuntime(
        DET,
        RuntimeSettings(lockstep=False, **settings),
        clock=None if clock is None else (lambda: clock[0]),
        log=log,
        wall=wall,
    )
    return rt, log, wall


def late_line(late_ms: int, solve_ms: int, n: int, limit: str = "0.05") -> str:
    return (
        f"plan handed over {late_ms} ms after its start (limit {limit} s; solve {solve_ms} ms): not flown, "
        f"braking in place and planning cold from where the vehicle is ({n} so far)"
    )


# ---- the late plan


def test_a_late_plan_is_dropped_counted_reported_and_logged_once_a_second() -> None:
    clock = [2.0]
    rt, log, wall = realtime_verbs(clock)
    first = JustSolved()
    rt._refuse_late_plan(first, solved(1.0), 0.0)  # handed over 2 s after its start, solved in 1 s
    assert first.plan is None  # not flown
    assert rt.counters["late_plans"] == 1
    assert errors(log) == [late_line(2000, 1000, 1)]
    clock[0] = 0.35
    rt._refuse_late_plan(JustSolved(), solved(0.25), 0.0)
    assert rt.counters["late_plans"] == 2 and len(errors(log)) == 1  # within the second: not logged
    wall.t_s += 1.0
    rt._refuse_late_plan(JustSolved(), solved(0.25), 0.0)
    assert rt.counters["late_plans"] == 3
    assert errors(log)[1:] == [late_line(350, 250, 3)]
    out = rt.run_cycle(0.0)
    assert out.status.values["late_plans"] == 3
    assert out.status.level is Level.ERROR
    assert out.status.message == (
        "plan handed over 2000 ms after its start: braking in place; "
        "plan handed over 350 ms after its start: braking in place"
    )
    assert rt.run_cycle(0.0).status.values["late_plans"] == 3  # a count, not a fault of each report


def test_a_plan_handed_over_at_the_limit_itself_is_flown() -> None:
    clock = [1.25]
    rt, log, _ = realtime_verbs(clock, plan_late_s=0.25)
    on_time = JustSolved()
    rt._refuse_late_plan(on_time, solved(0.1), 1.0)  # exactly 0.25 s after its start
    assert on_time.plan == "the new plan" and rt.counters["late_plans"] == 0 and errors(log) == []
    clock[0] = 1.2501
    late = JustSolved()
    rt._refuse_late_plan(late, solved(0.1), 1.0)
    assert late.plan is None and errors(log) == [late_line(250, 100, 1, limit="0.25")]


@pytest.mark.parametrize(
    "lockstep, compensation, has_clock", [(True, True, True), (False, False, True), (False, True, False)]
)
def test_a_late_plan_is_flown_in_lockstep_without_compensation_or_without_a_clock(
    lockstep: bool, compensation: bool, has_clock: bool
) -> None:
    log = ListLog()
    rt = PlannerRuntime(
        DET,
        RuntimeSettings(lockstep=lockstep, latency_compensation=compensation),
        clock=(lambda: 9.0) if has_clock else None,
        log=log,
        wall=Wall(),
    )
    plan = JustSolved()
    rt._refuse_late_plan(plan, solved(1.0), 0.0)  # 9 s after its start, by the clock
    assert plan.plan == "the new plan" and rt.counters["late_plans"] == 0 and errors(log) == []


def test_only_a_plan_just_solved_can_be_refused_as_late() -> None:
    rt, log, _ = realtime_verbs([9.0])
    previous = JustSolved("the previous plan")
    rt._refuse_late_plan(previous, solved(1.0, CommandSource.PREVIOUS_PLAN), 0.0)  # the solve failed
    assert previous.plan == "the previous plan"
    rt._refuse_late_plan(JustSolved(None), solved(1.0), 0.0)  # solved, but no plan to fly
    assert rt.counters["late_plans"] == 0 and errors(log) == []


# ---- a started mission (no NLP built, no solve)


def _unsolved(self: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
    return CycleReport(t_s, None, CommandSource.HOVER, 0.0, 0, math.nan, math.nan, 0, 1, True, "not solved")


@pytest.fixture
def started(monkeypatch: pytest.MonkeyPatch) -> tuple[PlannerRuntime, ListLog]:
    """A lockstep runtime flying mission 1 from (1, 2, 3), its controller solving nothing."""
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", _unsolved)
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=log, wall=Wall())
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.submit_mission(SHORT)
    rt.run_cycle(0.0)
    assert rt.mission_id == 1 and rt.run_cycle(0.0).status.values["phase"] == "flying"
    return rt, log


def test_a_hold_of_a_started_mission_says_it_is_kept(started) -> None:
    rt, log = started
    said_ = "holding at [1.0, 2.0, 3.0] m: mission 1 kept, resume goes on with it"
    assert said(rt.hold()) == (True, said_)
    assert infos(log)[-1] == f"hold: {said_}"


def test_a_release_after_a_cancel_drops_no_mission_again(started) -> None:
    rt, _ = started
    rt.cancel()
    rt.suspend()
    assert said(rt.release()) == (True, "released 0 NLPs and no mission")


def test_a_release_that_found_a_cycle_running_leaves_the_flight_flying(started) -> None:
    rt, _ = started
    assert rt._cycle_token.acquire(blocking=False)  # a cycle is running
    try:
        assert not rt.release(timeout_s=0.01).success
    finally:
        rt._cycle_token.release()
    assert rt.run_cycle(0.01).status.values["phase"] == "flying"  # nothing released, nothing cancelled


# ---- release, suspend and wake without a mission


class _Busy:
    """A cycle token some cycle holds for ever: acquiring it times out at once."""

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        return False


def test_release_waits_five_seconds_for_a_running_cycle_by_default() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=ListLog(), wall=Wall())
    rt._cycle_token = _Busy()
    assert said(rt.release()) == (False, "a cycle still ran after 5 s: nothing released")


def test_after_a_release_no_replan_is_pending() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=(log := ListLog()), wall=Wall())
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.submit_mission(SHORT)
    rt.cancel()  # a cancel replans at the next cycle; the release drops that too
    rt.suspend()
    rt.release()
    rt.wake()
    rt.run_cycle(0.0)
    assert [m for m in infos(log) if "replanned" in m] == []


def test_suspending_a_brake_with_no_mission_keeps_no_mission() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=ListLog(), wall=Wall())
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.hold()
    rt.resume()  # braking in place (no mission) until the next cycle
    assert said(rt.suspend()) == (True, "not commanding: no mission flying")
    assert rt.wake().success and rt.suspended is False


def test_wake_with_no_odometry_after_a_thread_restart_says_it_does_not_know_where() -> None:
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: 0.0, log=log, wall=Wall())
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()
    rt._builder_thread = dead
    try:
        assert rt.setpoint(0.0) is None  # restarts the builder: braking in place, with no odometry
        assert errors(log)[0].startswith("vhmpc_builder thread died; restarted")
        assert said(rt.suspend()) == (True, "not commanding: no mission flying")
        assert said(rt.wake()) == (True, "commanding: braking at ? m, no mission to replan")
    finally:
        rt.close(5.0)


def test_a_held_mission_is_named_by_suspend_and_release(started) -> None:
    rt, _ = started
    rt.hold()
    assert said(rt.suspend()) == (True, "not commanding: mission 1 kept (held)")
    assert said(rt.release()) == (True, "released 0 NLPs and mission 1")


def test_a_cancel_with_only_a_hold_says_no_mission_was_cancelled() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=(log := ListLog()), wall=Wall())
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.hold()
    assert said(rt.cancel()) == (True, "no mission to cancel: hovering at [1.0, 2.0, 3.0] m")
    assert infos(log)[-1] == "cancel: no mission to cancel: hovering at [1.0, 2.0, 3.0] m"


def test_waking_a_brake_with_no_mission_says_there_is_none_to_replan() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=ListLog(), wall=Wall())
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.hold()
    rt.resume()  # braking in place, no mission
    rt.suspend()
    assert said(rt.wake()) == (True, "commanding: braking at [1.0, 2.0, 3.0] m, no mission to replan")


def test_the_suspended_property_is_a_boolean() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=ListLog(), wall=Wall())
    assert rt.suspended is False
    rt.suspend()
    assert rt.suspended is True
    rt.wake()
    assert rt.suspended is False


# ---- The planner runtime's threads, lockstep answers, stall stop, cycle faults and cancel, exactly.
#
# Survivors of the runtime group's mutation run (`make mutate`), each killed by an outcome: the
# solver and builder threads outlive an idle spell, a failed publish is logged and the solver goes
# on, a cycle that returns nothing publishes nothing, a cycle's exception is logged with its count
# and traceback, the setpoint stream's stall stop trips and ends at its limits with its numbers in
# the log line, a lockstep step sent again gets the same answer (an older one none), a cycle runs
# on its boundary and at once for a mission waiting or after a cancel, and cancel holds where the
# vehicle is and says what it dropped. Driven by hand as in test_mutation_runtime.py (fake wall
# clock, hand-made states, no mission solved); the threads are synchronised on their own calls,
# never on sleeps.

HOVER = [CFG.vehicle.hover_thrust_n, 0.0, 0.0, 0.0]


class CountingClock:
    """The solver thread's clock (controller time 0): each call counted, the n-th one signalled."""

    def __init__(self) -> None:
        self.calls = 0
        self._lock = threading.Lock()
        self.called = [threading.Event() for _ in range(4)]

    def __call__(self) -> float:
        with self._lock:
            self.calls += 1
            if self.calls <= len(self.called):
                self.called[self.calls - 1].set()
        return 0.0

    def wait(self, n: int) -> bool:
        return self.called[n - 1].wait(10.0)


# ---- the threads


def test_the_solver_and_builder_threads_outlive_an_idle_spell(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime_module, "THREAD_WAIT_S", 0.01)  # they look at the closing flag often
    rt, log, _ = runtime()
    rt.start()
    try:
        time.sleep(0.3)  # 30 idle waits, nothing asked of either thread
        rt.setpoint(0.0)  # the watchdog runs with every setpoint
        time.sleep(0.1)
        rt.setpoint(0.0)
    finally:
        rt.close(5.0)
    assert errors(log) == [] and rt.counters["thread_restarts"] == 0


def test_a_failed_publish_is_logged_and_the_solver_goes_on() -> None:
    def publish(output) -> None:
        raise RuntimeError("middleware gone")

    clock, log = CountingClock(), ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(), clock=clock, publish=publish, log=log, wall=Wall())
    rt.start()
    try:
        rt.request_cycle()
        assert clock.wait(1), "the solver thread ran no cycle"
        rt.request_cycle()
        assert clock.wait(2), "the solver thread stopped after a failed publish"
    finally:
        rt.close(5.0)
    assert errors(log) == ["publishing a cycle's output failed: RuntimeError('middleware gone')"]


def test_a_cycle_that_returns_nothing_publishes_nothing() -> None:
    published: list = []
    got = threading.Event()

    def publish(output) -> None:
        published.append(output)
        got.set()

    clock, log = CountingClock(), ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(), clock=clock, publish=publish, log=log, wall=Wall())
    rt.suspend()  # no cycle runs: run_cycle returns None
    rt.start()
    try:
        rt.request_cycle()
        assert clock.wait(1)
        rt.request_cycle()
        assert clock.wait(2)  # the first request was handled whole
        assert published == [] and errors(log) == []
        rt.wake()
        rt.request_cycle()
        assert got.wait(10.0), "no output published once awake"
    finally:
        rt.close(5.0)
    assert len(published) >= 1 and all(o is not None for o in published)
    assert published[0].status.message == "idle: no odometry yet, waiting for waypoints"


# ---- a cycle that raises


def test_a_cycle_exception_is_logged_with_count_and_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(self, t_s, x):
        raise RuntimeError("injected observe fault")

    monkeypatch.setattr(VhMpc, "observe", broken)
    rt, log, wall = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    out = rt.run_cycle(0.0)
    assert out.status.values["cycle_exceptions"] == 1 and out.status.values["command_source"] == "brake"
    (line,) = errors(log)
    lines = line.split("\n")
    assert lines[0] == (
        "MPC cycle at t = 0.000 s raised RuntimeError('injected observe fault') (exception 1); "
        "braking in place until a cycle plans again"
    )
    assert lines[1] == "Traceback (most recent call last):"
    assert lines[2].startswith('  File "')
    assert line.endswith("\nRuntimeError: injected observe fault")  # no trailing blank line
    rt.on_odometry(0.01, at())
    rt.run_cycle(0.01)  # within the second: counted, not logged
    assert len(errors(log)) == 1
    wall.t_s += 1.0
    rt.on_odometry(0.02, at())
    rt.run_cycle(0.02)
    assert len(errors(log)) == 2
    assert errors(log)[1].startswith(
        "MPC cycle at t = 0.020 s raised RuntimeError('injected observe fault') (exception 3); "
    )


# ---- the setpoint stream's stall stop (realtime)


def test_the_stall_stop_trips_past_its_limit_says_its_numbers_and_ends_on_time() -> None:
    rt, log, wall = runtime(command_stall_s=0.75, command_resume_s=0.5)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.0) is not None
    wall.t_s += 0.75  # exactly the limit: not a stall
    assert rt.setpoint(0.0) is not None
    assert rt.counters["stream_stalls"] == 0
    wall.t_s += 2.0
    assert rt.setpoint(0.0) is None
    assert rt.counters["stream_stalls"] == 1
    assert errors(log) == [
        "setpoint stream stalled (2000 ms between ticks, limit 750 ms: this process is starved of CPU); "
        "resuming once on time for 0.5 s: not commanding (the autopilot's failsafe holds the vehicle)"
    ]
    wall.t_s += 0.25  # on time, 0.25 s after the stall
    assert rt.setpoint(0.0) is None
    wall.t_s += 0.25  # on time for exactly command_resume_s
    u = rt.setpoint(0.0)
    assert u is not None
    np.testing.assert_allclose(u, HOVER, atol=1e-9)
    assert "setpoint stream on time again after 0.00 s: holding" in infos(log)
    assert rt.counters["stream_stalls"] == 1


# ---- lockstep answers


def idle_lockstep(a_x: float, t_a: float, b_x: float, t_b: float):
    """A lockstep runtime past its first mission (cancelled, never solved): idle, held at A, now at B."""
    rt, log, wall = runtime(lockstep=True)
    rt.on_odometry(t_a, at(a_x))
    rt.submit_mission(SHORT)
    rt.cancel()  # the hold point: where it is now, A
    rt.on_odometry(t_b, at(b_x))
    return rt, log, wall


def test_a_step_sent_again_gets_the_same_answer_and_an_older_one_none() -> None:
    rt, _, _ = idle_lockstep(0.5, 0.9, 1.0, 1.0)
    first = rt.answer_step(1.0)
    assert first.output is not None  # the cancel's cycle, at once
    u = first.setpoint
    assert u is not None and np.abs(u[1:]).max() > 1e-3  # pitching back toward the hold point at x = 0.5 m
    assert rt.hold().success  # the law changes: hover where it is now
    again = rt.answer_step(1.0)  # the plant lost the first answer and sends the step again
    assert again.output is None
    np.testing.assert_array_equal(again.setpoint, u)
    older = rt.answer_step(0.99)
    assert older.setpoint is None and older.output is None
    rt.on_odometry(1.01, at(1.0))
    np.testing.assert_allclose(rt.answer_step(1.01).setpoint, HOVER, atol=1e-9)  # the next is the hold's


def test_a_step_within_the_stamp_resolution_is_the_same_step() -> None:
    rt, _, _ = idle_lockstep(-0.5, -0.1, 0.0, 0.0)
    u = rt.answer_step(0.0).setpoint
    assert u is not None and np.abs(u[1:]).max() > 1e-3
    rt.hold()
    again = rt.answer_step(STAMP_EPS_S)  # exactly the resolution after it
    assert again.output is None
    np.testing.assert_array_equal(again.setpoint, u)
    np.testing.assert_allclose(rt.answer_step(3 * STAMP_EPS_S).setpoint, HOVER, atol=1e-6)


def test_a_lockstep_cycle_runs_on_its_boundary_not_before() -> None:
    rt, _, _ = idle_lockstep(0.0, -0.1, 0.0, 0.0)
    assert rt.answer_step(0.0).output is not None
    period = CFG.mpc.cycle_period_s
    rt.on_odometry(0.05, at())
    assert rt.answer_step(0.05).output is None
    t = period - STAMP_EPS_S  # on the boundary, within the stamp resolution
    rt.on_odometry(t, at())
    answer = rt.answer_step(t)
    assert answer.output is not None and answer.setpoint is not None


def test_a_mission_waiting_in_lockstep_is_taken_at_the_next_step(monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_prepare(self):
        raise ValueError("n_phases must be in [1, 50], got 51")

    monkeypatch.setattr(VhMpc, "prepare", failing_prepare)
    rt, _, _ = idle_lockstep(0.0, -0.1, 0.0, 0.0)
    assert rt.answer_step(0.0).output is not None
    rt.submit_mission(OTHER)
    rt.on_odometry(0.01, at())
    answer = rt.answer_step(0.01)  # mid-period: the mission is built (and refused) at once
    assert answer.output is not None and answer.output.mission_status is not None
    assert "mission 2 rejected: cannot be prepared: n_phases" in answer.output.mission_status.message
    assert answer.setpoint is not None


def test_a_cancel_in_lockstep_takes_effect_at_the_next_step() -> None:
    rt, log, _ = idle_lockstep(0.0, -0.1, 0.0, 0.0)
    assert rt.answer_step(0.0).output is not None
    rt.submit_mission(OTHER)
    assert rt.cancel().success
    rt.on_odometry(0.01, at(0.2))
    answer = rt.answer_step(0.01)  # mid-period: the cancel's cycle runs at once
    assert answer.output is not None and answer.output.status.values["mission_pending"] == 0
    assert infos(log)[-1] == "replanned from the current state at t = 0.010 s"


# ---- cancel


def test_cancel_holds_where_the_vehicle_is_now_without_a_fallback() -> None:
    rt, log, _ = runtime()
    rt.on_odometry(0.0, at(0.0, 0.0, 1.0))
    rt.submit_mission(SHORT)  # realtime: waits for the builder (not running)
    rt.on_odometry(0.01, at(1.0, 0.0, 1.0))
    assert said(rt.cancel()) == (True, "cancelled mission 1 (waiting): hovering at [1.0, 0.0, 1.0] m")
    u = rt.setpoint(0.01)  # before any cycle
    np.testing.assert_allclose(u, HOVER, atol=1e-9)  # hovering at x = 1 m, not pulled back to 0
    assert rt.counters["command_fallbacks"] == 0 and errors(log) == []


def test_cancel_before_any_odometry_says_where_is_unknown() -> None:
    rt, log, _ = runtime()
    rt.submit_mission(SHORT)
    answer = rt.cancel()
    assert said(answer) == (True, "cancelled mission 1 (waiting): hovering at ? m")
    assert infos(log)[-1] == "cancel: cancelled mission 1 (waiting): hovering at ? m"


def test_cancelling_an_idle_hold_names_no_mission() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.hold()
    answer = rt.cancel()
    assert (answer.success, answer.message) == (True, "no mission to cancel: hovering at [1.0, 2.0, 3.0] m")


# ---- The runtime's fallbacks, hold and brake laws, threads and builds, exactly (survivors of `make mutate`).
#
# Pinned down here, each by what the operator or the vehicle sees, with a fake wall clock,
# hand-made states and no mission solved:
#
# - the command fallback: a law whose command is not finite is replaced by braking in place
#   once (counted once, logged once), and a brake that is not finite either sends nothing;
# - the hold law: a hold is an idle hover toward the held point (it yields to another
#   commander, pulls back to the point, reports ``command_source`` "brake"), also when the
#   hold starts from braking;
# - the brake law: odometry back after a gap while braking says "braking in place until the
#   replan", never "holding";
# - odometry back after a gap while idle holds where it came back and has nothing to replan;
#   captured, it has nothing to replan either;
# - the end of a conflict that an idle planner yielded to: it holds its point again, no replan;
# - the stall limit taken from the planner parameters is three control periods at least;
# - the solver and builder threads: their names, daemon threads, a failed publish logged once,
#   and ``close`` that waits for them, stops every cycle, and works on a runtime never started;
# - the builder: nothing requested returns False, a superseded build never waits to start, a
#   failed build leaves nothing waiting (cancel then has nothing to cancel);
# - ``prepare_all`` returns the NLPs built and the seconds they took.

HOVER_N = DET.vehicle.hover_thrust_n
CONFLICT = "another publisher on cmd_wrench"
BRAKING = "braking in place (hover LQR) until the next plan"


def held_at(point: np.ndarray, x: np.ndarray, t_s: float = 0.0) -> np.ndarray:
    """Return the setpoint of an idle planner that first saw the vehicle at ``point``, now at x."""
    rt, _, _ = runtime(latency_compensation=False)
    rt.on_odometry(t_s - 0.01, point)
    rt.on_odometry(t_s, x)
    return rt.setpoint(t_s)


def broken(rt: PlannerRuntime) -> None:
    """Put a law in effect whose command is not finite (an idle hold toward a point that is not finite)."""
    rt._law = dataclasses.replace(rt.law, phase=Phase.IDLE, hold_state=np.full(12, np.nan))


# ---- the command fallback


def test_a_command_that_is_not_finite_brakes_in_place_once_counted_and_logged() -> None:
    rt, log, wall = runtime(latency_compensation=False)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    broken(rt)
    schedule = rt.setpoint_schedule(0.0)
    assert len(schedule) == 1 and schedule[0][0] == 0.0
    np.testing.assert_allclose(schedule[0][1], [HOVER_N, 0, 0, 0], atol=1e-9)  # braking where it is
    assert errors(log) == [f"command not finite at t = 0.000 s: {BRAKING}"]
    assert rt.setpoint(0.01) is not None  # the brake is in effect now: no second fallback
    assert rt.counters["command_fallbacks"] == 1
    broken(rt)  # broken again, within the second: counted, not logged again
    assert rt.setpoint(0.02) is not None
    assert len(errors(log)) == 1
    out = rt.run_cycle(0.02)
    assert out.status.values["command_fallbacks"] == 2
    assert "command not finite: braking in place" in out.status.message
    wall.t_s += 1.0
    broken(rt)
    rt.setpoint(0.03)
    assert errors(log)[-1] == f"command not finite at t = 0.030 s: {BRAKING}"


def test_when_the_brake_is_not_finite_either_nothing_is_sent() -> None:
    rt, _, _ = runtime(latency_compensation=False)
    x = at(1.0, 0.0, 1.0)
    x[3] = np.nan  # a velocity no law can act on
    rt.on_odometry(0.0, x)
    assert rt.setpoint_schedule(0.0) == []
    assert rt.setpoint(0.0) is None
    assert rt.counters["command_fallbacks"] == 2


# ---- the hold law and the brake law


def test_a_hold_reports_its_command_source_as_the_brake() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at())
    assert rt.run_cycle(0.0).status.values["command_source"] == "none"  # idle, nothing held
    rt.hold()
    assert rt.run_cycle(0.0).status.values["command_source"] == "brake"


def test_a_hold_started_while_braking_is_an_idle_hover_toward_the_held_point() -> None:
    rt, log, _ = runtime(latency_compensation=False)
    a = at(1.0, 0.0, 1.0)
    rt.on_odometry(0.0, a)
    rt.hold()
    rt.resume()  # braking in place until a replan
    assert said(rt.hold())[0]  # held again, from braking
    moved = at(1.5, 0.0, 1.0)
    rt.on_odometry(0.01, moved)
    u = rt.setpoint(0.01)
    np.testing.assert_allclose(u, held_at(a, moved, 0.01), atol=1e-12)  # pulled back to a
    assert np.linalg.norm(u[1:]) > 1e-3
    rt.set_conflict(CONFLICT)
    assert errors(log) == [f"{CONFLICT}: not commanding while it lasts"]  # idle: it yields
    assert rt.setpoint(0.02) is None


def test_odometry_back_while_braking_says_it_brakes_until_the_replan() -> None:
    rt, log, _ = runtime(latency_compensation=False, odom_timeout_s=0.3)
    rt.on_odometry(0.0, at())
    rt.hold()
    rt.resume()  # braking in place, nothing run since
    assert rt.setpoint(0.5) is None  # stale
    rt.on_odometry(0.6, at(0.5))
    assert rt.setpoint(0.6) is not None
    assert infos(log)[-1] == "odometry back after 0.10 s: braking in place until the replan"


# ---- odometry back after a gap


def test_idle_odometry_back_after_a_gap_holds_where_it_came_back_with_nothing_to_replan() -> None:
    rt, log, _ = runtime(latency_compensation=False, odom_timeout_s=0.3)
    rt.on_odometry(0.0, at(0.0, 0.0, 1.0))
    assert rt.setpoint(0.5) is None  # stale
    back = at(1.0, 0.0, 1.0)
    rt.on_odometry(0.6, back)
    assert rt.setpoint(0.6) is not None
    assert infos(log)[-1] == "odometry back after 0.10 s: holding"
    moved = at(1.5, 0.0, 1.0)
    rt.on_odometry(0.61, moved)
    u = rt.setpoint(0.61)
    np.testing.assert_allclose(u, held_at(back, moved, 0.61), atol=1e-12)  # pulled back to where it came back
    assert np.linalg.norm(u[1:]) > 1e-3
    rt.run_cycle(0.61)
    assert not any("replanned" in m for m in infos(log))  # idle: nothing to replan


def test_captured_odometry_back_after_a_gap_has_nothing_to_replan() -> None:
    rt, log, _ = runtime(latency_compensation=False, odom_timeout_s=0.3)
    rt.on_odometry(0.0, at(2.0, 2.0, 2.0))
    rest = brake_state(at(2.0, 2.0, 2.0))
    captured = dict(phase=Phase.CAPTURED, source=CommandSource.REGULATOR, hold_state=rest)
    rt._law = dataclasses.replace(rt.law, **captured)  # a mission's final state captured
    assert rt.setpoint(0.5) is None  # stale
    rt.on_odometry(0.6, at(2.1, 2.0, 2.0))
    assert rt.setpoint(0.6) is not None
    assert infos(log)[-1] == "odometry back after 0.10 s: holding"
    rt.run_cycle(0.6)
    assert not any("replanned" in m for m in infos(log))


# ---- another commander


def test_an_idle_planner_that_yielded_holds_its_point_again_when_the_other_leaves() -> None:
    rt, log, _ = runtime(latency_compensation=False)
    a = at(1.0, 0.0, 1.0)
    rt.on_odometry(0.0, a)
    rt.set_conflict(CONFLICT)
    assert rt.setpoint(0.0) is None
    rt.set_conflict(None)
    moved = at(1.5, 0.0, 1.0)
    rt.on_odometry(0.01, moved)
    np.testing.assert_allclose(rt.setpoint(0.01), held_at(a, moved, 0.01), atol=1e-12)  # not braking
    rt.run_cycle(0.01)
    assert not any("replanned" in m for m in infos(log))


def test_a_conflict_report_settles_the_graph_by_default() -> None:
    rt, _, _ = runtime(await_graph=True)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.0) is None
    rt.set_conflict(None)
    assert rt.setpoint(0.0) is not None


# ---- the stall limit from the planner parameters


def test_the_stall_limit_is_three_control_periods_at_least() -> None:
    planner = dataclasses.replace(PlannerSettings(), command_stall_s=0.01, control_rate_hz=50.0)
    log, wall = ListLog(), Wall()
    settings = RuntimeSettings.from_planner(planner, lockstep=False)
    rt = PlannerRuntime(DET, settings, clock=lambda: 0.0, log=log, wall=wall)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.0) is not None
    wall.t_s += 0.05
    assert rt.setpoint(0.0) is not None  # 50 ms: within three 20 ms periods
    wall.t_s += 0.07
    assert rt.setpoint(0.0) is None  # 70 ms: a stall
    assert errors(log)[-1].startswith("setpoint stream stalled (70 ms between ticks, limit 60 ms:")
    slow = dataclasses.replace(PlannerSettings(), command_stall_s=0.2, control_rate_hz=100.0)
    rt, log, wall = runtime()
    rt.update_settings(command_stall_s=RuntimeSettings.from_planner(slow, lockstep=False).command_stall_s)
    rt.on_odometry(0.0, at())
    rt.setpoint(0.0)
    wall.t_s += 0.21
    assert rt.setpoint(0.0) is None
    assert "limit 200 ms" in errors(log)[-1]  # a longer parameter wins


# ---- threads


def test_the_threads_are_named_daemons_and_close_waits_for_them() -> None:
    entered = threading.Event()

    def publish(output) -> None:
        entered.set()
        time.sleep(0.3)  # a slow publish under way when close() is called

    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(), clock=lambda: 0.0, publish=publish, log=log, wall=Wall())
    rt.on_odometry(0.0, at())
    before = set(threading.enumerate())
    rt.start()
    new = [t for t in threading.enumerate() if t not in before]
    try:
        # The names say whose stack a dump or an "Exception in thread ..." line is; daemons never
        # keep the process from exiting.
        assert sorted((t.name, t.daemon) for t in new) == [("vhmpc_builder", True), ("vhmpc_solver", True)]
        rt.request_cycle()
        assert entered.wait(10.0), "the solver thread did not publish"
    finally:
        rt.close(timeout_s=2.0)
    assert [t.name for t in new if t.is_alive()] == []  # close() returned once they had ended
    assert rt.run_cycle(0.0) is None  # closed: no cycle any more


def test_a_failed_publish_is_logged_once_a_second_and_the_solver_goes_on() -> None:
    published = []

    def publish(output) -> None:
        published.append(output)
        raise RuntimeError("link down")

    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(), clock=lambda: 0.0, publish=publish, log=log, wall=Wall())
    rt.on_odometry(0.0, at())
    rt.start()
    try:
        for n in (1, 2):
            rt.request_cycle()
            deadline = time.monotonic() + 10.0
            while len(published) < n and time.monotonic() < deadline:
                time.sleep(0.01)
            assert len(published) == n, "the solver thread stopped publishing"
    finally:
        rt.close(timeout_s=5.0)
    assert errors(log) == ["publishing a cycle's output failed: RuntimeError('link down')"]


def test_close_works_on_a_runtime_never_started() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    rt.close()
    assert rt.run_cycle(0.0) is None


def test_close_gives_a_running_cycle_five_seconds_by_default() -> None:
    class Running:
        """A cycle token held by a cycle that does not end: records how long close() waits."""

        waited = None

        def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
            self.waited = timeout
            return False

    rt, _, _ = runtime()
    rt._cycle_token = token = Running()
    rt.close()
    assert token.waited == 5.0


# ---- the builder


def test_the_builder_has_nothing_to_do_until_a_mission_is_requested() -> None:
    rt, _, _ = runtime()
    assert rt.build_pending() is False


def test_a_mission_superseded_while_it_was_built_never_waits(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at())
    assert rt.submit_mission(SHORT).mission_id == 1

    def prepare(self) -> None:
        if self.mission is SHORT:
            rt.submit_mission(OTHER)  # mission 2 arrives while mission 1 is being built

    monkeypatch.setattr(VhMpc, "prepare", prepare)
    assert rt.build_pending() is True
    assert said(rt.cancel()) == (True, "cancelled mission 2 (waiting): hovering at [0.0, 0.0, 1.0] m")


def test_a_mission_that_cannot_be_built_leaves_nothing_waiting(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, log, _ = runtime()
    rt.on_odometry(0.0, at())
    rt.submit_mission(SHORT)

    def prepare(self) -> None:
        raise RuntimeError("out of memory")

    monkeypatch.setattr(VhMpc, "prepare", prepare)
    assert rt.build_pending() is True
    assert errors(log) == ["mission 1 rejected: cannot be prepared: out of memory; no mission change"]
    assert rt.build_pending() is False
    assert said(rt.cancel()) == (False, "no mission flying or waiting: nothing to cancel")
    out = rt.run_cycle(0.0)
    assert out.status.values["mission_pending"] == 0
    assert said(rt.release()) == (True, "released 0 NLPs and no mission")


# ---- prepare_all


def test_prepare_all_returns_the_nlps_built_and_the_seconds(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, _ = runtime()
    now = iter([10.0, 12.5])
    monkeypatch.setattr(VhMpc, "prepare_any", lambda self: 7)
    monkeypatch.setattr(time, "perf_counter", lambda: next(now))
    assert rt.prepare_all() == (7, 2.5)


# ---- A mission's start and the start time of each plan, exactly, without a solve (found by `make mutate`).
#
# What test_mutation_runtime.py left open in ``_start_mission``, ``_plan_start`` and
# ``_feedback_delay_s``, pinned by what the operator and the diagnostics see: a new mission
# starts after the median of the missions' first solves (not of the warm cycles'), from the
# clock's now when the cycle began earlier, and its first solve is no warm cycle's; a later
# plan never starts before the one flown, even as the expected solve time drops; a replan
# after a resume is predicted under the brake; the latency compensated is from the odometry's
# stamp, and none in lockstep or on a refusal; a mission planned longer than
# ``max_mission_time_s`` (not one exactly that long) is refused with its number, and the same
# list published again is a new mission; a new mission counts its deadline misses (a first
# solve of exactly one cycle period is none) and odometry fallbacks from zero, its start time
# is after the epoch, its start line says where it started from; a realtime plan allows for
# the link's delay.
#
# No NLP is built or solved: the controller's ``prepare`` builds nothing and its ``cycle``
# reports the solve time and T* the test scripts, leaving a plan that starts when it was asked
# to (so the controller solves warm from then on).

PERIOD_S = DET.mpc.cycle_period_s  # 0.1 s
INITIAL_S = RuntimeSettings().initial_latency_s  # 0.05 s: expected before any solve


class Solver:
    """VhMpc with no NLP: each cycle 'solves' in the time the test scripts, leaving a plan.

    ``solves``: the (solve time [s], T* [s]) of the next cycles (then 10 ms, 2 s); ``starts``:
    the (start time, initial state) each cycle was asked to plan from. A controller with a plan
    solves warm.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.solves: list[tuple[float, float]] = []
        self.starts: list[tuple[float, np.ndarray]] = []
        monkeypatch.setattr(VhMpc, "prepare", lambda ctrl: None)
        monkeypatch.setattr(VhMpc, "cycle", lambda ctrl, t_s, x: self._cycle(ctrl, t_s, x))
        monkeypatch.setattr(VhMpc, "solves_cold", property(lambda ctrl: ctrl.plan is None))

    def _cycle(self, ctrl: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
        solve_s, horizon_s = self.solves.pop(0) if self.solves else (0.01, 2.0)
        self.starts.append((t_s, np.array(x, dtype=float)))
        ctrl.plan = ramp(t_s, np.array(x, dtype=float))
        ctrl.source = CommandSource.SOLVED
        return CycleReport(
            t_s, SolveStatus.OPTIMAL, CommandSource.SOLVED, solve_s, 5, 1.0, horizon_s, 0, 1, False
        )


def lockstep(**settings) -> tuple[PlannerRuntime, ListLog]:
    log = ListLog()
    return PlannerRuntime(DET, RuntimeSettings(lockstep=True, **settings), log=log, wall=Wall()), log


def start(rt: PlannerRuntime, mission: Mission, now_s: float):
    """Submit a mission, build it (realtime: as the builder thread would) and run the cycle at now."""
    assert rt.submit_mission(mission).verdict is Verdict.ACCEPTED
    if not rt.lockstep:
        assert rt.build_pending()
    return rt.run_cycle(now_s)


def odometry(rt: PlannerRuntime, clock: list[float], t_s: float, x: np.ndarray | None = None) -> None:
    """Realtime odometry stamped t that arrives at once (the clock reads t)."""
    clock[0] = t_s
    rt.on_odometry(t_s, at(z=2.0) if x is None else x)


def realtime_scripted(
    monkeypatch: pytest.MonkeyPatch, t_s: float, x: np.ndarray | None = None, **settings: object
) -> tuple[Solver, list[float], PlannerRuntime, ListLog]:
    """Return (solver, clock, runtime, log): realtime, the cycles scripted, odometry at t."""
    solver = Solver(monkeypatch)
    clock = [t_s]
    rt, log, _ = realtime_verbs(clock, **settings)
    odometry(rt, clock, t_s, x)
    return solver, clock, rt, log


# ---- when a plan starts (realtime, latency compensation on)


def test_a_new_mission_allows_for_the_first_solves_median_and_its_first_solve_is_no_warm_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    solver, clock, rt, log = realtime_scripted(monkeypatch, 1.0)
    solver.solves = [(0.3, 2.0), (0.02, 2.0), (0.02, 2.0)]  # a slow first solve, then quick warm ones
    v = start(rt, SHORT, 1.0).status.values
    assert v["mission_id"] == 1 and v["cycle_exceptions"] == 0
    assert v["mission_start_s"] == "1.060000"  # nothing solved yet: the initial 50 ms, then the lead
    assert v["latency_compensation_ms"] == pytest.approx(60.0)
    assert v["expected_latency_ms"] == pytest.approx(INITIAL_S * 1e3)  # a first solve is no warm cycle's
    odometry(rt, clock, 1.1)
    v = rt.run_cycle(1.1).status.values  # the first warm cycle: still the initial 50 ms
    assert v["latency_compensation_ms"] == pytest.approx(60.0) and solver.starts[-1][0] == pytest.approx(1.16)
    odometry(rt, clock, 1.2)
    v = rt.run_cycle(1.2).status.values  # then the warm cycles' 20 ms
    assert v["latency_compensation_ms"] == pytest.approx(30.0)
    assert v["expected_latency_ms"] == pytest.approx(20.0)
    odometry(rt, clock, 1.3)
    v = start(rt, OTHER, 1.3).status.values  # a new mission's first solve: the first solves' 300 ms
    assert v["mission_id"] == 2 and v["mission_start_s"] == "1.610000"
    assert v["latency_compensation_ms"] == pytest.approx(310.0)
    assert solver.starts[-1][0] == pytest.approx(1.61)
    assert " m at t = 1.610 s (" in infos(log)[-1] and infos(log)[-1].startswith("mission 2 started from ")


def test_a_mission_built_while_the_clock_moved_on_starts_from_the_clocks_now(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    solver, clock, rt, _ = realtime_scripted(monkeypatch, 0.9)
    rt.submit_mission(SHORT)
    assert rt.build_pending()
    clock[0] = 1.0  # the cycle was asked for at 0.9; the clock reads 1.0 as it starts the mission
    v = rt.run_cycle(0.9).status.values
    assert v["mission_id"] == 1 and v["mission_start_s"] == "1.060000"
    assert v["latency_compensation_ms"] == pytest.approx(160.0)  # from the odometry's stamp, 0.9 s
    assert solver.starts[-1][0] == pytest.approx(1.06)


def test_a_later_plan_never_starts_before_the_one_flown_as_the_expected_solve_drops(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    solver, clock, rt, _ = realtime_scripted(monkeypatch, 1.0)
    solver.solves = [(0.001, 2.0), (0.001, 2.0), (0.001, 2.0)]
    assert start(rt, SHORT, 1.0).status.values["mission_start_s"] == "1.060000"
    odometry(rt, clock, 1.01)
    out = rt.run_cycle(1.01)  # expects 50 ms: the plan starts at 1.07
    assert solver.starts[-1][0] == pytest.approx(1.07)
    odometry(rt, clock, 1.02)
    out = rt.run_cycle(1.02)  # expects 1 ms now (1.031), but the plan flown starts at 1.07
    v = out.status.values
    assert (out.status.level, out.status.message) == (Level.OK, "solved (optimal)")
    assert v["cycle_exceptions"] == 0 and v["expected_latency_ms"] == pytest.approx(1.0)
    assert solver.starts[-1][0] == pytest.approx(1.07)
    assert v["latency_compensation_ms"] == pytest.approx(50.0)  # 1.07 s - the odometry's stamp 1.02 s


def test_a_replan_after_a_resume_starts_where_braking_takes_the_vehicle(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    moving = at(z=2.0)
    moving[3] = 1.0  # 1 m/s along x
    solver, clock, rt, log = realtime_scripted(monkeypatch, 1.0, moving)
    start(rt, SHORT, 1.0)
    assert rt.hold().success and rt.resume().success
    out = rt.run_cycle(1.0)
    assert (out.status.level, out.status.message) == (Level.OK, "solved (optimal)")
    assert out.status.values["cycle_exceptions"] == 0 and errors(log) == []
    t0, x0 = solver.starts[-1]
    assert t0 == pytest.approx(1.06)
    assert 0.0 < x0[3] < 1.0 and 1.0 * 0.06 > x0[0] > 0.0  # braking from 1 m/s for the 60 ms ahead


def test_lockstep_and_uncompensated_plans_compensate_no_latency(monkeypatch: pytest.MonkeyPatch) -> None:
    Solver(monkeypatch)
    rt, _ = lockstep()
    rt.on_odometry(2.0, at(z=2.0))
    assert start(rt, SHORT, 2.0).status.values["latency_compensation_ms"] == 0.0
    assert rt.run_cycle(2.1).status.values["latency_compensation_ms"] == 0.0
    clock = [1.0]
    rt, _, _ = realtime_verbs(clock, latency_compensation=False)
    odometry(rt, clock, 1.0)
    out = start(rt, SHORT, 1.0)
    assert out.status.values["latency_compensation_ms"] == 0.0
    assert out.status.values["mission_start_s"] == "1.000000"  # at the odometry's stamp


def test_a_realtime_plan_allows_for_the_links_delay(monkeypatch: pytest.MonkeyPatch) -> None:
    Solver(monkeypatch)
    clock = [1.05]
    rt, _, _ = realtime_verbs(clock)
    rt.on_odometry(1.0, at(z=2.0))  # arrives 50 ms old
    v = start(rt, SHORT, 1.05).status.values
    assert v["mission_id"] == 1 and v["odom_age_ms"] == pytest.approx(50.0)
    assert rt.controller.link_delay_s == pytest.approx(0.05)
    assert rt.controller.tilt_limit_rad() == pytest.approx(DET.limits.tilt_max_rad - 2 * 2.5 * 0.02)


# ---- the planned time at the start


def test_a_mission_planned_exactly_max_mission_time_long_is_flown(monkeypatch: pytest.MonkeyPatch) -> None:
    solver = Solver(monkeypatch)
    rt, log = lockstep(max_mission_time_s=10.0)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    solver.solves = [(0.01, 10.0)]
    out = start(rt, SHORT, 0.0)
    assert rt.mission_id == 1 and out.mission_status is None
    assert out.status.values["missions_rejected"] == 0 and errors(log) == []


def test_a_mission_planned_too_long_is_refused_by_number_and_can_be_published_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    solver = Solver(monkeypatch)
    rt, log = lockstep(max_mission_time_s=10.0)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    solver.solves = [(0.01, 2.0), (0.01, 12.0)]
    start(rt, SHORT, 0.0)
    out = start(rt, OTHER, 0.1)  # its first solve plans 12 s: refused, mission 1 not replanned
    assert (out.status.level, out.status.message) == (Level.WARN, "no cycle")
    assert out.status.values["phase"] == "flying" and out.status.values["status"] == "none"
    said_ = (
        "mission 2 rejected: planned total time 12.0 s exceeds max_mission_time_s = 10; "
        "mission 1 keeps flying"
    )
    assert out.mission_status.message == said_ and errors(log) == [said_]
    assert rt.mission_id == 1 and out.status.values["missions_rejected"] == 1
    assert out.status.values["latency_compensation_ms"] == 0.0 and out.plan is None  # nothing new flown
    again = rt.submit_mission(Mission(OTHER.waypoints_m.copy(), OTHER.final_position_m.copy()))
    assert (again.verdict, again.mission_id) == (Verdict.ACCEPTED, 3)  # a new mission, not a copy
    copy = rt.submit_mission(Mission(SHORT.waypoints_m.copy(), SHORT.final_position_m.copy()))
    assert copy.verdict is Verdict.ACCEPTED  # the latest accepted is mission 3 now


def test_a_refused_start_reports_no_latency_compensated(monkeypatch: pytest.MonkeyPatch) -> None:
    solver, clock, rt, _ = realtime_scripted(monkeypatch, 1.0, max_mission_time_s=10.0)
    solver.solves = [(0.01, 12.0)]
    out = start(rt, SHORT, 1.0)
    assert out.mission_status.message.startswith("mission 1 rejected: planned total time 12.0 s")
    assert out.status.values["latency_compensation_ms"] == 0.0 and rt.mission_id == 0


# ---- what a new mission counts and says


def test_a_new_mission_counts_its_deadline_misses_from_zero(monkeypatch: pytest.MonkeyPatch) -> None:
    solver = Solver(monkeypatch)
    rt, _ = lockstep()
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    solver.solves = [(PERIOD_S, 2.0), (0.2, 2.0), (0.2, 2.0), (0.01, 2.0)]
    v = start(rt, SHORT, 0.0).status.values
    assert (v["cycle"], v["deadline_misses"]) == (1, 0)  # a first solve of exactly one period is on time
    rt.run_cycle(0.1)
    v = rt.run_cycle(0.2).status.values
    assert (v["cycle"], v["deadline_misses"]) == (3, 2)
    v = start(rt, OTHER, 0.3).status.values
    assert (v["mission_id"], v["cycle"], v["deadline_misses"]) == (2, 1, 0)


def test_a_new_mission_counts_its_odometry_fallbacks_from_zero(monkeypatch: pytest.MonkeyPatch) -> None:
    Solver(monkeypatch)
    rt, _ = lockstep()
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    assert start(rt, SHORT, 0.0).status.values["odom_fallbacks"] == 0
    rt.on_odometry_invalid(0.1, "nan in pose")
    assert rt.run_cycle(0.1).status.values["odom_fallbacks"] == 1  # flying, no plan from bad odometry
    rt.on_odometry(0.2, at(1.0, 2.0, 3.0))
    v = start(rt, OTHER, 0.2).status.values
    assert v["mission_id"] == 2 and v["odom_fallbacks"] == 0


def test_a_mission_start_is_after_the_epoch_and_its_line_says_where_from(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    Solver(monkeypatch)
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=log, wall=Wall(), epoch_s=1765000000.0)
    rt.on_odometry(2.5, at(1.0, 2.0, 3.0))
    v = start(rt, SHORT, 2.5).status.values
    assert v["mission_start_s"] == "1765000002.500000"
    line = infos(log)[-1]
    assert re.fullmatch(
        r"mission 1 started from \[1\.0, 2\.0, 3\.0\] m at t = 1765000002\.500 s "
        r"\(NLPs ready in \d+\.\d\d s, first solve 10 ms, T\* = 2\.00 s\)",
        line,
    ), line


def test_a_mission_refused_at_its_start_after_a_gap_keeps_the_brake_until_the_replan(monkeypatch) -> None:
    # After 0.5 s without odometry the vehicle brakes in place until the flying mission is replanned.
    # A new mission refused at its first solve (12 s planned, 10 s allowed) in that cycle must not end
    # the brake: the old plan, from before the gap, is not flown again; the next cycle replans it.
    solver = Solver(monkeypatch)
    rt, log = lockstep(max_mission_time_s=10.0, odom_timeout_s=0.3)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    solver.solves = [(0.01, 2.0), (0.01, 12.0)]
    start(rt, SHORT, 0.0)
    plan_before = rt.law.plan
    rt.on_odometry(0.5, at(1.5, 2.0, 3.0))
    assert rt.law.source is CommandSource.HOVER  # braking after the gap
    rt.submit_mission(OTHER)
    rt.run_cycle(0.5)  # OTHER refused at its start
    assert rt.mission_id == 1 and rt.law.source is CommandSource.HOVER and rt.law.plan is None
    assert not [m for m in infos(log) if "replanned" in m]
    rt.run_cycle(0.6)  # mission 1 replanned from where the vehicle is
    assert rt.law.source is CommandSource.SOLVED and rt.law.plan is not plan_before
    assert [round(t, 3) for t, _ in solver.starts] == [0.0, 0.5, 0.5]  # the replan: from the odometry at 0.5
    assert [m for m in infos(log) if "replanned" in m] == ["replanned from the current state at t = 0.600 s"]


def test_cold_replans_in_flight_are_cycles_and_their_overruns_deadline_misses(monkeypatch) -> None:
    # Every solve stays cold (as after a resume, a long gap or a refused late plan) and the three
    # in flight take 0.5 s, five cycle periods: three more cycles, three deadline misses.
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    solves = iter([0.0, 0.5, 0.5, 0.5])
    monkeypatch.setattr(VhMpc, "cycle", lambda self, t_s, x: solved(next(solves)))
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at(z=2.0))
    rt.submit_mission(SHORT)
    start = rt.run_cycle(0.0).status.values
    assert (start["cycle"], start["deadline_misses"]) == (1, 0)
    seen = [rt.run_cycle(0.1 * k).status.values for k in (1, 2, 3)]
    assert [(v["cycle"], v["deadline_misses"]) for v in seen] == [(2, 1), (3, 2), (4, 3)]


# ---- The runtime's door edges, its start and receipt lines, its deadline count and its threads' names.
#
# What test_mutation_runtime.py left open (survivors of `make mutate`, runtime group), pinned by
# what the operator and the diagnostics see: a mission exactly at ``max_waypoints`` or exactly at
# ``max_mission_time_s`` passes the door; a copy re-sent with its waypoints in another shape is a
# copy, and one of a mission built but not started yet names that mission; the bound on the flight
# time takes a start point in any shape; the receipt line gives the rest point to the millimetre and
# the start line the start point to the centimetre, the time after the epoch and the seconds the
# NLPs took (also in ``mission_build_s``); a cycle's solve over the cycle period is a deadline miss
# and one of exactly the period is not; a setpoint for the odometry's own stamp is the law's command
# for the measured state; ``setpoint`` sends nothing ahead of the one it returns; restarted threads
# keep their names, and a restarted builder builds the mission that waits. No NLP is built or
# solved: the controller's ``prepare`` and ``cycle`` are replaced by ones that return at once.


def no_nlps(monkeypatch: pytest.MonkeyPatch) -> None:
    """Missions build no NLP and their controller's cycles solve nothing (a report with no status)."""
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", _unsolved)


def perf_counter_ticking(monkeypatch: pytest.MonkeyPatch, step_s: float) -> None:
    """The runtime's wall stopwatch reads 10 s, then step_s more at each reading."""
    readings = iter(10.0 + step_s * k for k in range(1000))
    fake = types.SimpleNamespace(perf_counter=lambda: next(readings), monotonic=time.monotonic)
    monkeypatch.setattr(runtime_module, "time", fake)


# ---- the door and its copies


def test_a_mission_of_exactly_max_waypoints_poses_passes_the_door() -> None:
    rt, _, _ = runtime(max_waypoints=2)
    answer = rt.submit_mission(SHORT)  # one waypoint and the final point: 2 poses
    assert (answer.verdict, answer.mission_id) == (Verdict.ACCEPTED, 1)
    assert rt.counters["missions_rejected"] == 0


def test_a_mission_needing_exactly_max_mission_time_s_passes_the_door() -> None:
    t_min = 2 * math.sqrt(9.5 / A_MAX)  # 9.5 m straight up from the origin (no odometry yet)
    rt, _, _ = runtime(max_mission_time_s=t_min)
    answer = rt.submit_mission(Mission(np.zeros((0, 3)), np.array([0.0, 0.0, 9.5])))
    assert (answer.verdict, answer.reason) == (Verdict.ACCEPTED, "")


def test_the_time_bound_takes_a_start_point_as_a_column() -> None:
    mission = Mission(np.zeros((0, 3)), np.zeros(3))
    start = np.array([[3.0], [4.0], [12.0]])
    assert minimum_mission_time_s(start, mission, CFG) == pytest.approx(2 * math.sqrt(13.0 / A_MAX))


@pytest.mark.parametrize(
    "first, again",
    [
        (np.zeros((0, 3)), np.zeros(0)),  # no waypoints: (0, 3) then flat
        (np.array([[2.0, 0.0, 2.0]]), np.array([2.0, 0.0, 2.0])),  # one waypoint: a row then flat
    ],
)
def test_a_copy_with_its_waypoints_in_another_shape_is_a_copy(first: np.ndarray, again: np.ndarray) -> None:
    rt, log, _ = runtime()
    final = np.array([1.0, 1.0, 2.0])
    assert rt.submit_mission(Mission(first, final)).mission_id == 1
    copy = rt.submit_mission(Mission(again, final.copy()))
    assert (copy.verdict, copy.mission_id) == (Verdict.DUPLICATE, 1)
    assert rt.counters["missions_accepted"] == 1 and rt.counters["missions_duplicate"] == 1
    assert infos(log)[-1].startswith("waypoint list identical to mission 1: ignored")


def test_a_copy_of_a_mission_built_but_not_started_names_that_mission(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    no_nlps(monkeypatch)
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: 0.0, log=log, wall=Wall())
    rt.submit_mission(SHORT)
    assert rt.build_pending()  # as the builder thread: mission 1 waits for the next cycle
    assert rt.mission_id == 0
    copy = rt.submit_mission(Mission(SHORT.waypoints_m.copy(), SHORT.final_position_m.copy()))
    assert (copy.verdict, copy.mission_id) == (Verdict.DUPLICATE, 1)
    assert infos(log)[-1] == (
        "waypoint list identical to mission 1: ignored (further copies are ignored without a log line)"
    )


def test_the_receipt_line_gives_the_rest_point_to_the_millimetre() -> None:
    rt, log, _ = runtime()
    rt.submit_mission(Mission(np.zeros((0, 3)), np.array([1.23456, -2.0, 3.5])))
    assert infos(log) == ["mission 1 received: 0 waypoints, final rest point [1.235, -2.0, 3.5] m"]


# ---- the start of a mission


def started_at(monkeypatch: pytest.MonkeyPatch, x: np.ndarray, t_s: float, epoch_s: float):
    """A lockstep runtime whose mission 1 started from odometry (t, x), its NLPs ready in 0.25 s."""
    no_nlps(monkeypatch)
    perf_counter_ticking(monkeypatch, 0.25)
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=log, wall=Wall(), epoch_s=epoch_s)
    rt.on_odometry(t_s, x)
    rt.submit_mission(SHORT)
    out = rt.run_cycle(t_s)
    assert rt.mission_id == 1
    return rt, log, out


def test_the_start_line_gives_where_when_and_how_long_the_nlps_took(monkeypatch: pytest.MonkeyPatch) -> None:
    _, log, _ = started_at(monkeypatch, at(1.2371, -2.3449, 3.4567), t_s=0.5, epoch_s=1000.0)
    assert [m for m in infos(log) if "started from" in m] == [
        "mission 1 started from [1.24, -2.34, 3.46] m at t = 1000.500 s "
        "(NLPs ready in 0.25 s, first solve 0 ms, T* = nan s)"
    ]


def test_the_diagnostics_give_the_seconds_the_flying_missions_nlps_took(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _, _, out = started_at(monkeypatch, at(z=2.0), t_s=0.0, epoch_s=0.0)
    assert out.status.values["mission_build_s"] == pytest.approx(0.25)


def test_a_solve_over_the_cycle_period_is_a_deadline_miss_one_of_exactly_the_period_is_not(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    solves = iter([0.0, PERIOD_S, 1.5 * PERIOD_S, 0.2 * PERIOD_S])  # the start, then three cycles
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", lambda self, t_s, x: solved(next(solves)))
    monkeypatch.setattr(VhMpc, "solves_cold", property(lambda self: False))  # warm after the start
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at(z=2.0))
    rt.submit_mission(SHORT)
    assert rt.run_cycle(0.0).status.values["deadline_misses"] == 0
    values = [rt.run_cycle(0.1 * k).status.values for k in (1, 2, 3)]
    assert [v["deadline_misses"] for v in values] == [0, 1, 1]
    assert [v["cycle"] for v in values] == [2, 3, 4]


# ---- setpoints


def test_a_setpoint_for_the_odometrys_own_stamp_is_the_laws_command_for_the_measured_state() -> None:
    rt, _, _ = runtime(lockstep=True)
    x = moving()  # moving and rotating: a prediction over any time would change it
    rt.on_odometry(1.0, x)
    t_s = 1.0 + STAMP_EPS_S  # the same stamp, to the stamp resolution
    assert np.array_equal(rt.setpoint(t_s), rt.law.command(t_s, x))


def test_a_setpoint_sends_nothing_ahead_of_itself() -> None:
    """``setpoint`` (one setpoint, command_ahead_s 50 ms) must not count as sent the setpoints it did not
    return: the next setpoint is predicted from the next odometry under the law, not under those."""
    clock = [1.0]
    rt = realtime(clock, ahead_s=0.05)
    twin = realtime(clock, ahead_s=0.05)  # the same odometry, no setpoint asked at 1.0
    x = moving()
    rt.on_odometry(1.0, x)
    twin.on_odometry(1.0, x)
    u0 = rt.setpoint(1.0)
    assert np.array_equal(u0, rt.law.command(1.0, x))
    later = rk4_step(x, u0, 0.01, CFG.vehicle)  # the rates flown as sent: the setpoints stay
    later[0] += 0.5  # half a metre off where the nominal model put it
    clock[0] = 1.01
    rt.on_odometry(1.01, later)
    twin.on_odometry(1.01, later)
    assert rt.counters["unflown_setpoints"] == 0
    clock[0] = 1.03
    u = rt.setpoint(1.03)
    np.testing.assert_array_equal(u, twin.setpoint(1.03))


# ---- threads


def dead_thread() -> threading.Thread:
    dead = threading.Thread(target=lambda: None)
    dead.start()
    dead.join()
    return dead


def test_restarted_threads_keep_their_names() -> None:
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: 0.0, log=ListLog(), wall=Wall())
    rt.on_odometry(0.0, at(z=2.0))
    rt._solver_thread = rt._builder_thread = dead_thread()  # as threads that died would be
    before = set(threading.enumerate())
    try:
        rt.setpoint(0.0)  # the watchdog runs with every setpoint
        new = [t for t in threading.enumerate() if t not in before]
        assert sorted((t.name, t.daemon) for t in new) == [("vhmpc_builder", True), ("vhmpc_solver", True)]
    finally:
        rt.close(5.0)


def test_a_restarted_builder_alone_builds_the_mission_that_waits(monkeypatch: pytest.MonkeyPatch) -> None:
    no_nlps(monkeypatch)
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: 0.0, log=log, wall=Wall())
    rt.on_odometry(0.0, at(z=2.0))
    rt.submit_mission(SHORT)  # waits: no builder thread runs yet
    rt._build_due.clear()  # as a builder that took the request and died would have left it
    rt._builder_thread = dead_thread()  # the solver thread is fine (none here)
    try:
        rt.setpoint(0.0)
        assert rt.counters["thread_restarts"] == 1
        deadline = time.monotonic() + 10.0
        while rt.mission_id != 1 and time.monotonic() < deadline:
            rt.run_cycle(0.0)  # starts the mission once the restarted builder has built it
            time.sleep(0.01)
        assert rt.mission_id == 1, "the restarted builder never built the waiting mission"
    finally:
        rt.close(5.0)


# ---- The runtime's cycle and setpoint stream at their edges, exactly (survivors of `make mutate`, group w4).
#
# What test_mutation_runtime.py left open, pinned by what the operator and the diagnostics see: a
# plan that is not finite is braked in place, counted, said in the report and logged once a second,
# whatever phase the controller's law was in, and a captured law keeps its own rest point; an idle
# cycle compensates no latency; a flying planner with bad odometry counts an odometry fallback; a
# hold plans nothing; odometry lost during a cycle ends it braking; a mission superseded while it was
# built inline (lockstep) never starts; a realtime mission waits for the graph to settle, and starts
# once it has; realtime replans start after the expected latency of their kind (cold: the first
# solves', warm: the warm ones'), a gap of exactly ``plan_max_age_s`` keeps the warm start and only
# the replan after a longer one is cold; lockstep sends no setpoint ahead; the stall warning is past
# 100 ms and gives its milliseconds; a law that raises is braked in place with the exception said,
# and the brake it sent is what later setpoints are predicted under; a link found too slow says so
# when fast enough again, and one slow only while odometry was stale is not judged then. No NLP
# is built or solved: the controller's ``prepare`` and ``cycle`` are replaced by ones that return
# at once.

NOT_FINITE = "the controller returned a plan that is not finite: braking in place"


def law_from_controller(rt: PlannerRuntime, **changes) -> None:
    """Make the controller's law the runtime's idle law with these changes (read by every cycle)."""
    law = dataclasses.replace(rt.law, **changes)
    rt.controller.command_law = lambda: law


def broken_plan(rt: PlannerRuntime, phase: Phase = Phase.FLYING) -> None:
    law_from_controller(rt, phase=phase, source=CommandSource.SOLVED, plan=ramp(0.0, at(), broken_from=0))


# ---- a plan that is not finite


def test_a_plan_not_finite_brakes_in_place_is_counted_reported_and_logged_once_a_second() -> None:
    rt, log, wall = runtime(latency_compensation=False)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    broken_plan(rt)
    out = rt.run_cycle(0.0)
    v = out.status.values
    assert (v["nonfinite_plans"], v["cycle_exceptions"], v["command_source"]) == (1, 0, "brake")
    assert out.status.message.split("; ")[0] == "the new plan is not finite: braking in place"
    assert errors(log) == [NOT_FINITE]
    np.testing.assert_allclose(rt.setpoint(0.0), HOVER_U, atol=1e-9)  # braking where it is: at rest
    assert rt.counters["command_fallbacks"] == 0
    assert rt.run_cycle(0.1).status.values["nonfinite_plans"] == 2
    assert errors(log) == [NOT_FINITE]  # within the second: counted, not logged
    wall.t_s += 1.0
    assert rt.run_cycle(0.2).status.values["nonfinite_plans"] == 3
    assert errors(log) == [NOT_FINITE, NOT_FINITE]


def test_an_idle_law_with_a_plan_not_finite_brakes_where_the_vehicle_is_not_toward_the_hold() -> None:
    rt, _, _ = runtime(latency_compensation=False)
    rt.on_odometry(0.0, at(1.0, 0.0, 1.0))  # the idle hold point
    rt.on_odometry(0.01, at(1.5, 0.0, 1.0))  # at rest half a metre on
    broken_plan(rt, Phase.IDLE)
    rt.run_cycle(0.01)
    np.testing.assert_allclose(rt.setpoint(0.01), HOVER_U, atol=1e-9)  # braking in place, not pulled back


def test_a_captured_law_holds_its_rest_point_not_the_idle_one() -> None:
    rt, _, _ = runtime(latency_compensation=False)
    rt.on_odometry(0.0, at(1.0, 0.0, 1.0))  # the idle hold point
    rest = at(2.0, 2.0, 2.0)
    rt.on_odometry(0.01, rest)
    captured = dict(phase=Phase.CAPTURED, source=CommandSource.REGULATOR, hold_state=brake_state(rest))
    law_from_controller(rt, **captured)
    rt.run_cycle(0.01)
    np.testing.assert_allclose(rt.setpoint(0.01), HOVER_U, atol=1e-9)  # holding at the final state


# ---- what a cycle reports and does


def test_an_idle_cycle_compensates_no_latency() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at())
    assert rt.run_cycle(0.0).status.values["latency_compensation_ms"] == 0.0


def lockstep_started(monkeypatch: pytest.MonkeyPatch, cycle=_unsolved, **settings):
    """A lockstep runtime flying SHORT as mission 1 from (1, 2, 3), no NLP built."""
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", cycle)
    rt, log, wall = runtime(lockstep=True, **settings)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.submit_mission(SHORT)
    rt.run_cycle(0.0)
    assert rt.mission_id == 1 and rt.controller.phase is Phase.FLYING
    return rt, log, wall


def test_flying_with_invalid_odometry_counts_an_odometry_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, _ = lockstep_started(monkeypatch)
    rt.on_odometry_invalid(0.1, "covariance not finite")
    v = rt.run_cycle(0.1).status.values
    assert (v["odom_fallbacks"], v["cycle_exceptions"]) == (1, 0)


def test_a_hold_plans_nothing_until_resumed(monkeypatch: pytest.MonkeyPatch) -> None:
    asked = []

    def cycle(self: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
        asked.append(t_s)
        return solved(0.01)

    rt, _, _ = lockstep_started(monkeypatch, cycle)
    rt.on_odometry(0.1, at(1.0, 2.0, 3.0))
    assert rt.run_cycle(0.1).status.values["status"] == "optimal"
    rt.hold()
    for t in (0.2, 0.3):
        rt.on_odometry(t, at(1.0, 2.0, 3.0))
        assert rt.run_cycle(t).status.values["status"] == "none"
    assert asked == [0.0, 0.1]  # nothing planned while held


def test_odometry_lost_during_a_cycle_ends_it_braking(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def cycle(self: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
        calls.append(t_s)
        if len(calls) == 2:  # odometry comes back from a 0.5 s gap while this cycle solves
            rt.on_odometry(t_s + 0.5, at(1.0, 2.0, 3.0))
        return solved(0.01)

    rt, _, _ = lockstep_started(monkeypatch, cycle, odom_timeout_s=0.3)
    v = rt.run_cycle(0.1).status.values
    assert (v["odom_losses"], v["command_source"], v["cycle_exceptions"]) == (1, "brake", 0)


def test_a_mission_superseded_while_built_inline_never_starts(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(VhMpc, "cycle", _unsolved)
    rt, log, _ = runtime(lockstep=True)
    superseded = []

    def prepare(self: VhMpc) -> None:
        if not superseded:  # OTHER arrives while SHORT is built
            superseded.append(rt.submit_mission(OTHER).mission_id)

    monkeypatch.setattr(VhMpc, "prepare", prepare)
    rt.on_odometry(0.0, at())
    assert rt.submit_mission(SHORT).mission_id == 1
    rt.run_cycle(0.0)
    assert superseded == [2] and rt.mission_id == 0
    rt.run_cycle(0.1)
    assert rt.mission_id == 2
    assert not [m for m in infos(log) if m.startswith("mission 1 started")]


def test_a_realtime_mission_waits_for_the_graph_and_starts_once_it_settled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", _unsolved)
    clock = [0.0]
    rt, _, _ = realtime_verbs(clock, await_graph=True)
    rt.on_odometry(0.0, at())
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED
    assert rt.build_pending()
    rt.run_cycle(0.0)
    assert rt.mission_id == 0  # not while the graph was not watched
    rt.set_conflict(None, settled=True)
    rt.run_cycle(0.1)
    assert rt.mission_id == 1


# ---- realtime replans: when they start


class Planner:
    """VhMpc with no NLP: each cycle 'solves' in the scripted time and leaves a plan and a warm start."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, solves_s: list[float]) -> None:
        self.solves_s = list(solves_s)
        monkeypatch.setattr(VhMpc, "prepare", lambda ctrl: None)
        monkeypatch.setattr(VhMpc, "cycle", lambda ctrl, t_s, x: self._cycle(ctrl, t_s, x))

    def _cycle(self, ctrl: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
        solve_s = self.solves_s.pop(0) if self.solves_s else 0.01
        ctrl.plan = ramp(t_s, np.array(x, dtype=float))
        ctrl.source = CommandSource.SOLVED
        ctrl._seed = "warm"  # the next solve is warm (what solves_cold reads)
        return CycleReport(t_s, SolveStatus.OPTIMAL, CommandSource.SOLVED, solve_s, 5, 1.0, 2.0, 0, 1, False)


def realtime_flying(monkeypatch, solves_s, **settings):
    """Realtime, latency compensated: SHORT started at 0 with a first solve of solves_s[0]."""
    Planner(monkeypatch, solves_s)
    clock = [0.0]
    rt, log, wall = realtime_verbs(clock, latency_compensation=True, **settings)
    rt.on_odometry(0.0, at(z=2.0))  # arrives at once: the lead is the 10 ms margin
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED
    assert rt.build_pending()
    rt.run_cycle(0.0)
    assert rt.mission_id == 1
    return rt, clock, log, wall


def replan(rt: PlannerRuntime, clock: list[float], t_s: float) -> dict:
    odometry(rt, clock, t_s)
    return rt.run_cycle(t_s).status.values


def test_cold_and_warm_replans_allow_for_their_own_kind_of_solve(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, clock, _, _ = realtime_flying(monkeypatch, [0.2, 0.01, 0.3, 0.01])
    warm = replan(rt, clock, 0.1)  # no warm solve timed yet: the initial 50 ms + the 10 ms lead
    assert warm["latency_compensation_ms"] == pytest.approx(60.0)
    assert (warm["cycle_exceptions"], warm["late_plans"], warm["command_source"]) == (0, 0, "solved")
    rt.controller.abandon_plan()  # as a refused late plan: the next solve is cold
    cold = replan(rt, clock, 0.2)  # the first solves' median (200 ms) + the lead
    assert cold["latency_compensation_ms"] == pytest.approx(210.0)
    assert cold["expected_latency_ms"] == pytest.approx(10.0)  # the cold 300 ms is no warm solve
    assert cold["cycle_exceptions"] == 0


@pytest.mark.parametrize("gap_s, replan_ms, next_ms", [(0.5, 60.0, 20.0), (0.75, 210.0, 60.0)])
def test_only_a_gap_longer_than_the_plan_age_makes_the_replan_and_only_it_cold(
    monkeypatch: pytest.MonkeyPatch, gap_s: float, replan_ms: float, next_ms: float
) -> None:
    rt, clock, _, _ = realtime_flying(monkeypatch, [0.2], odom_timeout_s=0.3)
    assert rt.cfg.mpc.plan_max_age_s == 0.5
    clock[0] = 1.0
    assert rt.setpoint(1.0) is None  # stale since 0.0: the gap starts at 1.0
    back_s = 1.0 + gap_s
    odometry(rt, clock, back_s)
    assert rt.setpoint(back_s) is not None  # back: the gap ends, braking until the replan
    after = rt.run_cycle(back_s).status.values
    # 0.5 s: warm (the initial 50 ms + the 10 ms lead); 0.75 s: cold (the first solve's 200 ms + the lead)
    assert after["latency_compensation_ms"] == pytest.approx(replan_ms)
    # The next is warm either way: its own 10 ms after a warm replan, the initial 50 ms after a cold one.
    assert replan(rt, clock, back_s + 0.5)["latency_compensation_ms"] == pytest.approx(next_ms)


# ---- the setpoint stream


def test_lockstep_sends_no_setpoint_ahead_whatever_command_ahead_s_says() -> None:
    for lockstep, n in ((True, 1), (False, 11)):
        rt, _, _ = runtime(lockstep=lockstep, command_ahead_s=0.1, latency_compensation=False)
        rt.on_odometry(0.0, at())
        assert len(rt.setpoint_schedule(0.0)) == n


def test_the_stall_warning_is_past_100_ms_and_gives_the_milliseconds() -> None:
    rt, log, wall = runtime()
    rt.on_odometry(0.0, at())
    wall.t_s = 0.0
    rt.setpoint(0.0)
    wall.t_s = 0.1  # exactly 100 ms
    rt.setpoint(0.0)
    assert warnings(log) == []
    wall.t_s = 1.1
    rt.setpoint(0.0)
    assert warnings(log) == ["setpoint stream stalled for 1000 ms"]


def test_a_law_that_raises_brakes_in_place_says_why() -> None:
    rt, log, _ = runtime(latency_compensation=False)
    x = at(1.0, 2.0, 3.0)
    rt.on_odometry(0.0, x)
    fly(rt, BreaksAt(ramp(0.0, x), 0.0))
    schedule = rt.setpoint_schedule(0.0)
    assert len(schedule) == 1 and schedule[0][0] == 0.0
    np.testing.assert_allclose(schedule[0][1], HOVER_U, atol=1e-9)
    assert errors(log) == [
        "command raised FloatingPointError('plan evaluated past its end') at t = 0.000 s: "
        "braking in place (hover LQR) until the next plan"
    ]
    assert rt.counters["command_fallbacks"] == 1


def test_after_a_fallback_the_next_setpoint_is_predicted_under_the_brake_sent() -> None:
    rt, _, _ = runtime(latency_compensation=False)
    x = moving()
    rt.on_odometry(0.0, x)
    fly(rt, BreaksAt(ramp(0.0, x), 0.0))
    [(_, u0)] = rt.setpoint_schedule(0.0)  # the brake, sent for 0.0
    brake = rt.law

    def flown(t_s: float, x_t: np.ndarray) -> np.ndarray:
        return u0 if t_s < 0.01 - 1e-9 else brake.command(t_s, x_t)

    x_then = predict_state(flown, DET.vehicle, x, 0.0, 0.02)  # u0 held 10 ms, the brake after
    u = rt.setpoint(0.02)
    np.testing.assert_allclose(u, brake.command(0.02, x_then), atol=1e-9)
    assert np.linalg.norm(u - brake.command(0.02, x)) > 1e-6  # not the brake at the measured state
    assert rt.counters["command_fallbacks"] == 1


# ---- the link


def test_a_link_found_too_slow_says_so_when_fast_enough_again() -> None:
    clock = [0.25]
    rt, log, _ = realtime_verbs(clock, link_delay_max_s=0.2, odom_timeout_s=1.0, latency_compensation=False)
    rt.on_odometry(0.0, at())  # 250 ms old on arrival
    assert rt.setpoint(0.25) is None
    assert rt.counters["link_too_slow"] == 1
    for t_s in (0.5, 0.6):  # two on time: the median is 0
        clock[0] = t_s
        rt.on_odometry(t_s, at())
    assert rt.setpoint(0.6) is not None
    assert infos(log)[-1] == "link fast enough again after 0.35 s: holding"


def test_a_link_slow_only_while_odometry_was_stale_is_not_found_too_slow() -> None:
    # Odometry 250 ms then 180 ms old on arrival is stale (timeout 100 ms): the link is not judged
    # then. Fresh again, the median (180 ms) is under the 200 ms limit: it commands at once.
    clock = [0.25]
    rt, log, _ = realtime_verbs(clock, link_delay_max_s=0.2, odom_timeout_s=0.1, latency_compensation=False)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.25) is None  # stale
    for stamp_s, arrival_s in ((0.3, 0.48), (0.4, 0.58), (0.6, 0.6)):
        clock[0] = arrival_s
        rt.on_odometry(stamp_s, at())
    assert rt.setpoint(0.6) is not None
    assert rt.counters["link_too_slow"] == 0 and rt.counters["odom_losses"] == 1
    assert infos(log)[-1] == "odometry back after 0.35 s: holding"


# ---- The planner runtime's diagnostics values, word for word and number for number (`make mutate`).
#
# What each cycle's status carries: the solve's own figures (its status, source, time, iterations,
# cost, solve time), whether the command is a fallback (with and without a cycle), the counters
# (odometry fallbacks and errors, refusals, late plans, stream stalls) also before they first count,
# the link's delay and the setpoints' lead in milliseconds, the stalled stream named in the status,
# the plan published only when the cycle solved one, and the capture: its time after the epoch and
# its line logged once. No mission is solved: the controller's cycle is replaced by a hand-made report.

AT_REST = Mission(np.zeros((0, 3)), np.array([1.0, 2.0, 3.0]))  # no waypoint, its rest point where it starts


def reporting(source: CommandSource = CommandSource.SOLVED, solve_s: float = 0.0123, fallback: bool = False):
    """A controller cycle that solves nothing and reports these figures (a SOLVED one hands over a plan)."""

    def cycle(self: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
        if source is CommandSource.SOLVED:
            self.plan = ramp(t_s, x)
        self.source = source
        return CycleReport(
            t_s, SolveStatus.OPTIMAL, source, solve_s, 7, 3.25, 1.5, 0, 2, fallback, "fell back"
        )

    return cycle


def lockstep_flying(
    monkeypatch: pytest.MonkeyPatch, cycle, mission: Mission = SHORT, t_s: float = 0.0, epoch_s: float = 0.0
):
    """A lockstep runtime that started mission 1 from (1, 2, 3) at t with this controller cycle."""
    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", cycle)
    log = ListLog()
    rt = PlannerRuntime(DET, RuntimeSettings(lockstep=True), log=log, wall=Wall(), epoch_s=epoch_s)
    rt.on_odometry(t_s, at(1.0, 2.0, 3.0))
    assert rt.submit_mission(mission).verdict is Verdict.ACCEPTED
    out = rt.run_cycle(t_s)
    assert rt.mission_id == 1
    return rt, log, out


# ---- a cycle's own figures


def test_a_solved_cycle_reports_its_solves_figures_and_publishes_its_plan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, reporting())
    rt.on_odometry(0.02, at(1.0, 2.0, 3.0))
    out = rt.run_cycle(0.05)  # lockstep: the plan is for the odometry's stamp, not the cycle's time
    v = out.status.values
    assert (v["status"], v["source"], v["iterations"], v["cost_J"]) == ("optimal", "solved", 7, 3.25)
    assert v["solve_ms"] == pytest.approx(12.3, abs=1e-9)
    assert v["time_s"] == "0.020000"
    assert v["fallback"] is False
    assert out.status.level is Level.OK and out.status.message == "solved (optimal)"
    assert out.plan is not None and out.plan is rt.controller.plan


def test_a_fallback_to_the_previous_plan_says_so_and_publishes_no_plan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, reporting())
    monkeypatch.setattr(VhMpc, "cycle", reporting(CommandSource.PREVIOUS_PLAN, fallback=True))
    out = rt.run_cycle(0.1)
    assert rt.controller.plan is not None  # the previous plan is flown on
    v = out.status.values
    assert v["fallback"] is True and v["source"] == "previous_plan"
    assert out.status.level is Level.WARN and out.status.message == "fell back"
    assert out.plan is None  # nothing new to publish


def test_an_unsolved_cycle_is_a_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, _unsolved)
    v = rt.run_cycle(0.1).status.values
    assert v["fallback"] is True and v["source"] == "hover" and v["status"] == "none"


def test_a_late_plan_still_reports_its_solve_the_command_brakes_and_no_plan_is_published(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = [0.0]
    solve = reporting()

    def starved(self: VhMpc, t_s: float, x: np.ndarray) -> CycleReport:
        report = solve(self, t_s, x)
        clock[0] += 1.0  # the process was starved during the solve
        return report

    monkeypatch.setattr(VhMpc, "prepare", lambda self: None)
    monkeypatch.setattr(VhMpc, "cycle", starved)
    rt, _, _ = realtime_verbs(clock)
    rt.on_odometry(0.0, at(z=2.0))
    rt.set_conflict(None, settled=True)
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED
    assert rt.build_pending()
    rt.run_cycle(0.0)  # the start: a late first plan is no late plan
    assert rt.mission_id == 1
    rt.on_odometry(clock[0], at(z=2.0))
    out = rt.run_cycle(clock[0])
    v = out.status.values
    assert (v["source"], v["status"], v["command_source"], v["late_plans"]) == (
        "solved",
        "optimal",
        "brake",
        1,
    )
    assert out.plan is None


# ---- whether the command is a fallback when no cycle ran


def test_flying_on_invalid_odometry_is_a_fallback_counted_with_the_odometry_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, _unsolved)
    rt.on_odometry_invalid(0.05, "nan in pose")
    v = rt.run_cycle(0.05).status.values
    assert v["phase"] == "flying" and v["fallback"] is True
    assert (v["odom_fallbacks"], v["odom_errors"]) == (1, 1)


def test_a_held_mission_is_no_fallback_and_publishes_no_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, reporting())
    assert rt.controller.plan is not None
    rt.hold()
    out = rt.run_cycle(0.1)
    v = out.status.values
    assert (v["phase"], v["held"], v["fallback"]) == ("flying", True, False)
    assert out.plan is None


def test_idle_on_invalid_odometry_is_no_fallback() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    rt.on_odometry_invalid(0.01, "nan in pose")
    v = rt.run_cycle(0.01).status.values
    assert (v["phase"], v["fallback"], v["odom_fallbacks"], v["odom_errors"]) == ("idle", False, 0, 1)


# ---- counters


def test_late_plans_and_stream_stalls_read_zero_before_any() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at())
    v = rt.run_cycle(0.0).status.values
    assert (v["late_plans"], v["stream_stalls"]) == (0, 0)
    assert type(v["late_plans"]) is int and type(v["stream_stalls"]) is int


def test_a_refused_waypoint_message_is_counted_in_the_cycles_diagnostics() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    rt.reject_waypoints("waypoints: the pose list is empty")
    assert rt.run_cycle(0.0).status.values["missions_rejected"] == 1


# ---- the stream, the link


def test_a_stalled_stream_is_an_error_naming_its_gap_until_resumed() -> None:
    rt, _, wall = runtime(command_stall_s=0.05, command_resume_s=1.0)
    rt.on_odometry(0.0, at())
    rt.setpoint(0.0)
    wall.t_s += 0.9
    assert rt.setpoint(0.0) is None
    out = rt.run_cycle(0.0)
    assert out.status.level is Level.ERROR
    assert out.status.message == "setpoint stream stalled (900 ms): not commanding"
    assert (out.status.values["commanding"], out.status.values["stream_stalls"]) == (False, 1)


def test_the_links_delay_and_the_setpoints_lead_are_reported_in_milliseconds() -> None:
    clock = [0.02]
    rt, _, _ = realtime_verbs(clock)
    rt.on_odometry(0.0, at())  # measured at 0, here 20 ms later
    v = rt.run_cycle(0.02).status.values
    assert v["odom_age_ms"] == pytest.approx(20.0)
    assert v["setpoint_lead_ms"] == pytest.approx(30.0)  # the delay and the 10 ms margin


# ---- the capture


def test_the_capture_is_said_once_and_timed_after_the_epoch(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, log, _ = lockstep_flying(monkeypatch, _unsolved, AT_REST, t_s=0.5, epoch_s=1000.0)
    rt.run_cycle(0.6)
    out = rt.run_cycle(0.7)
    assert out.status.values["phase"] == "captured"
    assert out.status.values["capture_time_s"] == "1000.500000"
    assert [m for m in infos(log) if "complete" in m] == [
        "mission 1 complete: final state captured, holding hover"
    ]
