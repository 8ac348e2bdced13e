"""The planner runtime's bookkeeping, exactly, without a solve (found by `make mutate`).

test_runtime.py flies missions and judges where the vehicle goes; those flights tolerate
a wrong word in a refusal, a counter off by one or a rate limit that never waits. Here the
runtime is driven by hand (a fake wall clock, hand-made states, no mission solved) and
what the operator and the diagnostics see is checked word for word and number for number.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from test_runtime import ListLog, flying_short
from vhmpc_ros.core.controller import Phase, brake_state
from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.params import Mission, PlannerSettings, load_config
from vhmpc_ros.core.runtime import (
    Level,
    PlannerRuntime,
    RuntimeSettings,
    Verdict,
    _Throttle,
    minimum_mission_time_s,
    same_mission,
    seconds_text,
)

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

    rt._record(dataclasses.replace(report(0.5), status=SolveStatus.OPTIMAL), first=True)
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
