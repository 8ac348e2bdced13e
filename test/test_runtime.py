"""The planner runtime without ROS: command laws, missions at the door, odometry loss, faults, threads.

Flights here close the loop with the in-process plant in lockstep (the runtime
answers each 10 ms step; solves have no wall-time budget), so outcomes do not
depend on the machine's speed.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from sim_plant.plant import Plant
from vhmpc_ros.core.controller import (
    TILT_EXCESS_TOL_RAD,
    TILT_JUDGED_CYCLES,
    CommandSource,
    Phase,
    VhMpc,
    plan_tilt_excess_rad,
)
from vhmpc_ros.core.delay import predict_state
from vhmpc_ros.core.params import Mission, load_config
from vhmpc_ros.core.runtime import (
    Level,
    PlannerRuntime,
    RuntimeSettings,
    Verdict,
    minimum_mission_time_s,
)

STEP_S = 0.01  # the plant's odometry period
CFG = load_config()
DET = dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, solve_budget_s=0.0))
SHORT = Mission(np.array([[2.0, 0.0, 2.0]]), np.array([2.0, 2.0, 2.0]), 0.0)
OTHER = Mission(np.array([[0.0, 2.0, 1.0]]), np.array([-1.0, 2.0, 1.0]), 0.0)
LOWER, UPPER = CFG.limits.input_bounds()
HOVER_N = CFG.vehicle.hover_thrust_n


class ListLog:
    """A log that keeps its lines, by level."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, message: str) -> None:
        self.lines.append(("info", message))

    def warning(self, message: str) -> None:
        self.lines.append(("warning", message))

    def error(self, message: str) -> None:
        self.lines.append(("error", message))

    def count(self, level: str, text: str) -> int:
        return sum(1 for lvl, m in self.lines if lvl == level and text in m)


def lockstep_runtime(**settings) -> tuple[PlannerRuntime, ListLog]:
    log = ListLog()
    return PlannerRuntime(DET, RuntimeSettings(lockstep=True, **settings), log=log), log


def realtime_runtime(clock=None, publish=None, **settings) -> tuple[PlannerRuntime, ListLog]:
    log = ListLog()
    rt = PlannerRuntime(
        DET, RuntimeSettings(lockstep=False, **settings), clock=clock, publish=publish, log=log
    )
    return rt, log


@dataclasses.dataclass
class Flight:
    """A lockstep flight of the runtime against the in-process plant."""

    rt: PlannerRuntime
    plant: Plant
    outputs: list = dataclasses.field(default_factory=list)
    setpoints: list = dataclasses.field(default_factory=list)
    states: list = dataclasses.field(default_factory=list)

    def step(self, answer_required: bool = True) -> np.ndarray | None:
        t, x = self.plant.time_s, self.plant.state
        self.rt.on_odometry(t, x)
        answer = self.rt.answer_step(t)
        if answer.output is not None:
            self.outputs.append(answer.output)
        u = answer.setpoint
        if answer_required:
            assert u is not None, (
                f"no answer at t = {t:.2f} s: {self.outputs[-1].status if self.outputs else ''}"
            )
        self.setpoints.append(u)
        self.plant.advance(u, STEP_S)  # None: the plant holds its last input
        self.states.append(self.plant.state)
        return u

    def steps(self, n: int) -> None:
        for _ in range(n):
            self.step()

    def fly_until(self, done, max_s: float) -> None:
        t_end = self.plant.time_s + max_s
        while not done() and self.plant.time_s < t_end:
            self.step()

    def last(self):
        return self.outputs[-1].status


def flight(rt: PlannerRuntime) -> Flight:
    return Flight(rt, Plant(CFG.vehicle, CFG.limits))


def flying_short(steps: int, **settings) -> tuple[PlannerRuntime, ListLog, Flight]:
    """Return a lockstep runtime flying SHORT (mission 1) for ``steps`` plant steps already."""
    rt, log = lockstep_runtime(**settings)
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    rt.submit_mission(SHORT)
    f.steps(steps)
    return rt, log, f


# ---- the command law


def test_command_changes_nothing_in_the_controller() -> None:
    ctrl = VhMpc(CFG)
    x = np.zeros(12)
    x[0:3] = [1.0, 2.0, 3.0]
    u = ctrl.command(0.0, x)
    assert ctrl.hold_state is None and ctrl.phase is Phase.IDLE  # no brake reference written
    assert u == pytest.approx([HOVER_N, 0, 0, 0])
    moved = x.copy()
    moved[0] += 0.5
    # With no hold point given, the law brakes where the vehicle is: hover thrust, no pull back ...
    assert ctrl.command(0.1, moved) == pytest.approx([HOVER_N, 0, 0, 0])
    assert ctrl.hold_state is None
    # ... with one (the runtime's idle hold), it pulls back toward it.
    law = dataclasses.replace(ctrl.command_law(), hold_state=np.r_[x[0:3], np.zeros(9)])
    assert np.linalg.norm(law.command(0.1, moved)[1:]) > 1e-3


def test_latency_prediction_follows_the_plan_it_flies() -> None:
    ctrl = VhMpc(DET, SHORT)  # no wall-time budget: the same plan on a loaded machine
    ctrl.prepare()
    report = ctrl.cycle(0.0, np.zeros(12))
    assert report.source is CommandSource.SOLVED
    plan = ctrl.plan
    law = ctrl.command_law()

    predicted = predict_state(law.command, CFG.vehicle, plan.state_at(0.5), 0.5, 0.6)

    assert np.linalg.norm(predicted[0:3] - plan.state_at(0.6)[0:3]) < 5e-3
    assert np.linalg.norm(predicted[3:6] - plan.state_at(0.6)[3:6]) < 0.1  # the plan's own collocation error
    assert np.linalg.norm(predicted[0:3] - plan.state_at(0.5)[0:3]) > 0.05  # it did move
    at_rest = np.zeros(12)
    assert np.allclose(
        predict_state(VhMpc(CFG).command_law().command, CFG.vehicle, at_rest, 0.0, 0.2), at_rest, atol=1e-9
    )
    assert np.array_equal(predict_state(law.command, CFG.vehicle, at_rest, 0.3, 0.3), at_rest)
    bad = np.full(12, np.nan)
    assert np.isnan(predict_state(law.command, CFG.vehicle, bad, 0.0, 0.1)).all()  # never invents a state


# ---- flights in lockstep


def test_a_lockstep_flight_through_the_runtime_captures_the_final_state() -> None:
    rt, log = lockstep_runtime()
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    assert rt.answer_step(0.0).setpoint is None  # no answer before the first mission

    answer = rt.submit_mission(SHORT)
    assert answer.verdict is Verdict.ACCEPTED and answer.mission_id == 1
    f.fly_until(lambda: rt.controller.done, 15.0)

    assert rt.controller.done and rt.mission_id == 1
    x = f.plant.state
    assert np.linalg.norm(x[0:3] - SHORT.final_position_m) <= CFG.mpc.waypoint_tolerance_m
    tilt = np.max(np.abs(np.array(f.states)[:, 6:8]))
    assert tilt <= CFG.limits.tilt_max_rad + 0.05  # bound at the collocation nodes; 1.22 rad flown
    assert all(np.all(np.isfinite(u)) and np.all(u >= LOWER - 1e-9) and np.all(u <= UPPER + 1e-9)
               for u in f.setpoints)  # fmt: skip
    assert log.count("info", "mission 1 complete") == 1
    assert f.last().level is Level.OK and f.last().values["phase"] == "captured"


def test_identical_missions_are_ignored_and_numbers_increase() -> None:
    rt, log = lockstep_runtime()
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    assert rt.submit_mission(SHORT).mission_id == 1
    f.steps(30)
    t_before = f.plant.time_s
    copies = [
        rt.submit_mission(Mission(SHORT.waypoints_m.copy(), SHORT.final_position_m.copy())) for _ in range(50)
    ]
    f.steps(20)

    assert all(a.verdict is Verdict.DUPLICATE and a.mission_id == 1 for a in copies)
    assert log.count("info", "identical to mission 1") == 1  # logged once
    assert rt.mission_id == 1 and rt.controller.mission is not None
    assert f.last().values["mission_start_s"] == "0.000000"  # not restarted
    assert f.plant.time_s > t_before
    ids = [rt.submit_mission(m).mission_id for m in (OTHER, SHORT, OTHER)]
    assert ids == [2, 3, 4]
    f.step()
    assert rt.mission_id == 4  # the latest request flies; the ones it superseded never start
    assert f.last().values["missions_duplicate"] == 50


@pytest.mark.parametrize(
    ("mission", "reason"),
    [
        (Mission(np.zeros((0, 3)), np.array([1e9, 1e9, 1e9])), "outside the workspace"),
        (Mission(np.array([[0.0, 0.0, 1.0], [0.0, 1200.0, 1.0]]), np.array([0.0, 0.0, 2.0])), "poses[1]"),
        (Mission(np.tile([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]], (300, 1)), np.array([3.0, 3.0, 3.0])),
         "601 poses, more than max_waypoints = 500"),
    ],
    ids=["far", "far-waypoint", "too-many"],
)  # fmt: skip
def test_the_door_refuses_with_a_reason_and_keeps_the_flying_mission(mission: Mission, reason: str) -> None:
    rt, log, f = flying_short(20)

    answer = rt.submit_mission(mission)
    f.steps(20)

    assert answer.verdict is Verdict.REJECTED and reason in answer.reason
    assert answer.status.level is Level.ERROR and "mission 1 keeps flying" in answer.status.message
    assert rt.mission_id == 1 and rt.controller.phase is Phase.FLYING
    assert log.count("error", reason) == 1
    assert f.last().values["last_rejection"] == answer.reason


def test_the_planned_time_limit_refuses_a_long_mission() -> None:
    rt, _ = lockstep_runtime(max_mission_time_s=2.0)
    far = Mission(np.zeros((0, 3)), np.array([400.0, 0.0, 0.0]))
    assert minimum_mission_time_s(np.zeros(3), far, CFG) > 2.0
    assert "needs at least" in rt.submit_mission(far).reason
    # Within the lower bound but planned longer: refused after the first solve, nothing flown.
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    longer = Mission(np.zeros((0, 3)), np.array([30.0, 0.0, 0.0]))
    assert minimum_mission_time_s(np.zeros(3), longer, CFG) < 2.0
    assert rt.submit_mission(longer).verdict is Verdict.ACCEPTED
    answer = rt.answer_step(0.0)
    assert rt.mission_id == 0 and rt.controller.phase is Phase.IDLE
    assert "exceeds max_mission_time_s" in answer.output.mission_status.message
    assert answer.setpoint is not None and answer.setpoint[0] == pytest.approx(HOVER_N)


def test_a_mission_the_controller_cannot_build_is_refused_and_the_flying_one_kept(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rt, log, f = flying_short(20)
    real_prepare = VhMpc.prepare

    def failing_prepare(self):
        if self.mission is not None and np.array_equal(self.mission.final_position_m, OTHER.final_position_m):
            raise ValueError("n_phases must be in [1, 50], got 51")  # the NLP check before windows
        real_prepare(self)

    monkeypatch.setattr(VhMpc, "prepare", failing_prepare)
    answer = rt.submit_mission(OTHER)
    f.steps(20)

    assert answer.verdict is Verdict.ACCEPTED  # passes the door; the build decides
    statuses = [o.mission_status for o in f.outputs if o.mission_status is not None]
    assert statuses and "mission 2 rejected: cannot be prepared: n_phases" in statuses[-1].message
    assert rt.mission_id == 1 and rt.controller.phase is Phase.FLYING
    assert log.count("error", "mission 2 rejected") == 1
    assert rt.submit_mission(SHORT).verdict is Verdict.DUPLICATE  # compared with the one flying again


# ---- odometry loss


def test_stale_odometry_stops_commanding_then_replans_from_the_current_state() -> None:
    # No latency compensation: the prediction horizon would follow the wall time of the solves.
    rt, log = realtime_runtime(odom_timeout_s=0.3, latency_compensation=False)
    plant = Plant(CFG.vehicle, CFG.limits)
    t = 0.0
    rt.on_odometry(t, plant.state)
    assert rt.setpoint(t) == pytest.approx([HOVER_N, 0, 0, 0])  # idle: holds where it is
    rt.submit_mission(SHORT)
    assert rt.build_pending()  # realtime without threads: build in this thread
    rt.run_cycle(t)
    assert rt.mission_id == 1
    outputs = []
    for k in range(1, 101):  # 1 s of flight, a cycle every 0.1 s
        t = k * STEP_S
        rt.on_odometry(t, plant.state)
        if k % 10 == 0:
            outputs.append(rt.run_cycle(t))
        plant.advance(rt.setpoint(t), STEP_S)
    assert outputs[-1].status.values["phase"] == "flying" and outputs[-1].status.level is not Level.ERROR

    # Odometry stops: after the timeout, no setpoint at all and ERROR diagnostics.
    t_lost = t
    silent = [rt.setpoint(t_lost + 0.31 + 0.01 * k) for k in range(50)]
    blind = rt.run_cycle(t_lost + 0.5)
    assert all(u is None for u in silent)
    assert blind.status.level is Level.ERROR and "odometry stale" in blind.status.message
    assert blind.status.values["commanding"] is False
    assert log.count("error", "not commanding") == 1  # rate-limited

    # It comes back somewhere else (the autopilot held the vehicle meanwhile).
    x_back = plant.state
    x_back[0:3] += [0.3, -0.2, 0.1]
    x_back[3:6] = 0.0
    t_back = t_lost + 1.0
    rt.on_odometry(t_back, x_back)
    braking = rt.setpoint(t_back)  # closed loop again at once: braking in place until the replan
    assert braking is not None and rt.law.source is CommandSource.HOVER
    assert braking == pytest.approx(rt.law.command(t_back, x_back))
    out = rt.run_cycle(t_back)
    for k in range(1, 5):  # a warm start from before the gap may need a few cycles' iterations
        if out.status.values["source"] == "solved":
            break
        assert rt.setpoint(t_back + 0.1 * k - 0.01) is not None  # braking meanwhile
        rt.on_odometry(t_back + 0.1 * k, x_back)
        out = rt.run_cycle(t_back + 0.1 * k)
    assert out.status.level is Level.OK and out.status.values["source"] == "solved"
    assert rt.controller.plan.t0_s >= t_back
    assert np.linalg.norm(rt.controller.plan.state_at(rt.controller.plan.t0_s)[0:3] - x_back[0:3]) < 0.2
    u = rt.setpoint(out.time_s + 0.01)
    assert u is not None and np.all(np.isfinite(u))
    assert log.count("info", "odometry back after") == 1
    assert log.count("info", "replanned from the current state") == 1


def test_a_link_too_slow_to_fly_over_stops_commanding_and_says_why_until_it_is_fast_again() -> None:
    # Odometry arriving 200 ms old each time (a slow link: every sample is inside odom_timeout_s):
    # the planner neither commands nor starts the mission; at 20 ms it does, and when the link
    # slows down in flight it stops again within the median's window, then brakes and replans.
    clock = {"t": 0.0}
    rt, log = realtime_runtime(clock=lambda: clock["t"], latency_compensation=False)
    assert rt.settings.link_delay_max_s == pytest.approx(0.18)  # the default
    plant = Plant(CFG.vehicle, CFG.limits)

    def sample(t_s: float, delay_s: float) -> None:
        clock["t"] = t_s + delay_s
        rt.on_odometry(t_s, plant.state)

    rt.submit_mission(SHORT)
    assert rt.build_pending()
    for k in range(30):
        sample(k * STEP_S, 0.2)
    now = clock["t"]
    assert rt.setpoint(now) is None
    out = rt.run_cycle(now)
    assert rt.mission_id == 0 and out.status.level is Level.ERROR  # not started over that link
    assert "link too slow (odometry arrives 200 ms old" in out.status.message
    assert out.status.values["commanding"] is False and out.status.values["link_too_slow"] == 1
    assert log.count("error", "link too slow") == 1 and log.count("error", "not commanding") == 1

    # The link gets fast: once the median of the last 50 is back under the limit it flies.
    t = 30 * STEP_S
    for _ in range(26):
        t += STEP_S
        sample(t, 0.02)
    assert rt.link_delay_s() == pytest.approx(0.02)
    assert rt.setpoint(clock["t"]) is not None
    assert log.count("info", "link fast enough again") == 1
    out = rt.run_cycle(clock["t"])
    assert rt.mission_id == 1 and out.status.values["phase"] == "flying"
    for k in range(1, 31):  # 0.3 s of flight over the fast link
        t += STEP_S
        sample(t, 0.02)
        if k % 10 == 0:
            rt.run_cycle(clock["t"])
        plant.advance(rt.setpoint(clock["t"]), STEP_S)

    # It slows down in flight: commanding stops as soon as the median passes the limit.
    stopped_after = None
    for k in range(1, 41):
        t += STEP_S
        sample(t, 0.2)
        if rt.setpoint(clock["t"]) is None:
            stopped_after = k
            break
    assert stopped_after == 26  # the first sample that tips the median of the last 50 over it
    out = rt.run_cycle(clock["t"])
    assert out.status.level is Level.ERROR and out.status.values["link_too_slow"] == 2
    assert out.status.values["commanding"] is False

    # Under the limit but not well under it (0.8 of it): still not commanding, no flapping.
    for _ in range(50):
        t += STEP_S
        sample(t, 0.16)
        assert rt.setpoint(clock["t"]) is None
    assert rt.link_delay_s() == pytest.approx(0.16)

    # Fast again: braking in place at once, then a plan from where the vehicle is.
    for _ in range(26):
        t += STEP_S
        sample(t, 0.02)
    assert rt.setpoint(clock["t"]) is not None and rt.law.source is CommandSource.HOVER
    assert log.count("info", "link fast enough again") == 2
    out = rt.run_cycle(clock["t"])
    assert out.status.values["phase"] == "flying" and out.status.values["commanding"] is True


def test_stale_odometry_is_an_error_while_idle_and_after_capture() -> None:
    rt, _ = realtime_runtime()
    rt.on_odometry(0.0, np.zeros(12))
    out = rt.run_cycle(1.0)
    assert out.status.level is Level.ERROR and "odometry stale" in out.status.message
    assert rt.setpoint(1.0) is None
    rt.on_odometry_invalid(1.1, "odometry: non-finite value nan at twist.linear.x")
    out = rt.run_cycle(1.1)
    assert out.status.level is Level.ERROR and "odometry invalid" in out.status.message
    assert rt.setpoint(1.1) is None


# ---- faults inside the planner


def test_a_cycle_that_raises_is_counted_and_the_vehicle_brakes(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, log, f = flying_short(50)

    def broken(self, t_s, x):
        raise RuntimeError("injected cycle fault")

    monkeypatch.setattr(VhMpc, "cycle", broken)
    f.steps(50)
    faulty = [o.status for o in f.outputs[-5:]]
    monkeypatch.undo()
    f.fly_until(lambda: rt.controller.done, 15.0)

    assert all(s.level is Level.ERROR and "injected cycle fault" in s.message for s in faulty)
    assert faulty[-1].values["command_source"] == "brake"
    assert int(faulty[-1].values["cycle_exceptions"]) == 5
    assert all(u is not None and np.all(np.isfinite(u)) for u in f.setpoints)
    assert 1 <= log.count("error", "Traceback") <= 5  # each with its traceback, rate-limited
    assert rt.controller.done  # the mission completes once cycles work again


def test_a_plan_that_is_not_finite_is_never_flown(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, log, f = flying_short(30)
    real_cycle = VhMpc.cycle

    def poisoned(self, t_s, x):
        report = real_cycle(self, t_s, x)
        if self.plan is not None:
            self.plan = dataclasses.replace(self.plan, controls=self.plan.controls * np.nan)
        return report

    monkeypatch.setattr(VhMpc, "cycle", poisoned)
    f.steps(30)
    status = f.last()

    assert status.level is Level.ERROR and "not finite" in status.message
    assert int(status.values["nonfinite_plans"]) >= 1
    assert all(u is not None and np.all(np.isfinite(u)) for u in f.setpoints)
    assert np.max(np.abs(np.array(f.states)[-30:, 6:8])) < CFG.limits.tilt_max_rad


def test_a_command_that_raises_or_is_not_finite_falls_back_to_braking(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rt, log, f = flying_short(30)
    from vhmpc_ros.core import controller

    real = controller.CommandLaw.command

    def nan_while_tracking(self, t_s, x):
        return real(self, t_s, x) * (np.nan if self.tracking else 1.0)

    monkeypatch.setattr(controller.CommandLaw, "command", nan_while_tracking)
    f.steps(30)
    assert all(np.all(np.isfinite(u)) for u in f.setpoints)
    assert int(f.last().values["command_fallbacks"]) >= 1
    assert log.count("error", "command not finite") >= 1


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the injected death
def test_a_dead_solver_thread_is_restarted_and_said(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = {"t": 0.0}
    outputs = []
    rt, log = realtime_runtime(clock=lambda: clock["t"], publish=outputs.append)
    rt.on_odometry(0.0, np.zeros(12))

    class Die(BaseException):
        pass

    def die(self, now_s):
        raise Die()

    monkeypatch.setattr(PlannerRuntime, "_cycle", die)
    rt.start()
    try:
        rt.request_cycle()
        deadline = time.monotonic() + 10.0
        while rt._solver_thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not rt._solver_thread.is_alive()
        monkeypatch.undo()
        u = rt.setpoint(0.0)  # the watchdog runs with every setpoint
        assert rt._solver_thread.is_alive()
        assert u is not None and np.all(np.isfinite(u))
        rt.request_cycle()
        deadline = time.monotonic() + 10.0
        while not outputs and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        rt.close(5.0)
    assert outputs and outputs[0].status.level is Level.ERROR
    assert "vhmpc_solver thread died" in outputs[0].status.message
    assert outputs[0].status.values["thread_restarts"] == 1
    assert log.count("error", "vhmpc_solver thread died") == 1


# ---- another commander


def test_an_idle_planner_yields_to_another_commander_and_a_flying_one_keeps_flying() -> None:
    idle, _ = realtime_runtime()
    idle.on_odometry(0.0, np.zeros(12))
    idle.set_conflict("another publisher on /cmd_wrench (2 in all)")
    assert idle.setpoint(0.01) is None
    out = idle.run_cycle(0.01)
    assert out.status.level is Level.ERROR and "not commanding" in out.status.message
    idle.set_conflict(None)
    assert idle.setpoint(0.02) == pytest.approx([HOVER_N, 0, 0, 0])

    rt, log, f = flying_short(20)
    rt.set_conflict("another node named /planner on the graph")
    f.steps(20)
    assert f.last().level is Level.ERROR and "mission 1 keeps flying" in f.last().message
    assert log.count("error", "keeping mission 1 flying") == 1


# ---- threads


def test_setpoints_hammered_while_cycles_run_are_finite_and_follow_one_law() -> None:
    """One thread asks for setpoints as fast as it can while another runs the cycles of a flight."""
    rt, _ = lockstep_runtime()
    plan_states = {"x": np.zeros(12), "t": 0.0}
    rt.on_odometry(0.0, np.zeros(12))
    rt.submit_mission(SHORT)
    stop = threading.Event()
    answers: list[tuple[np.ndarray | None, bool, bool]] = []  # (setpoint, nothing changed, it matched)
    errors: list[BaseException] = []

    def hammer() -> None:
        try:
            while not stop.is_set():
                t = plan_states["t"]
                law0, meas0 = rt.law, rt.latest
                u = rt.setpoint(t)
                unchanged = rt.law is law0 and rt.latest is meas0
                matched = unchanged and u is not None and np.array_equal(u, law0.command(t, meas0.x))
                answers.append((u, unchanged, matched))
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    thread = threading.Thread(target=hammer)
    thread.start()
    try:
        for k in range(30):  # 3 s of cycles, fed the plan's own states as odometry
            t = 0.1 * k
            plan = rt.controller.plan
            x = plan.state_at(t) if plan is not None else np.zeros(12)
            rt.on_odometry(t, x)
            plan_states["t"] = t
            out = rt.run_cycle(t)
            assert out is not None
    finally:
        stop.set()
        thread.join(timeout=30.0)
    assert not errors, errors
    assert len(answers) > 100
    assert all(u is not None and np.all(np.isfinite(u)) for u, _, _ in answers)
    assert all(np.all(u >= LOWER - 1e-9) and np.all(u <= UPPER + 1e-9) for u, _, _ in answers)
    unchanged = [matched for _, same, matched in answers if same]
    assert len(unchanged) > 0.5 * len(answers)
    assert all(unchanged)  # a call that saw one law and one state answered exactly that law's command
    assert rt.counters["command_fallbacks"] == 0 and rt.counters["cycle_exceptions"] == 0
    assert rt.controller.active >= 1  # the flight went on meanwhile


def test_replanning_goes_on_while_a_new_mission_is_built(monkeypatch: pytest.MonkeyPatch) -> None:
    """The builder thread prepares mission 2 (held up here on purpose) while mission 1 is re-planned."""
    clock = {"t": 0.0}
    outputs = []
    rt, log = realtime_runtime(clock=lambda: clock["t"], publish=outputs.append, latency_compensation=False)
    release = threading.Event()
    real_prepare = VhMpc.prepare

    def slow_prepare(self):
        if self.mission is not None and np.array_equal(self.mission.final_position_m, OTHER.final_position_m):
            assert release.wait(timeout=60.0)
        real_prepare(self)

    monkeypatch.setattr(VhMpc, "prepare", slow_prepare)

    def cycle_at(t: float) -> object:
        plan = rt.controller.plan
        rt.on_odometry(t, plan.state_at(t) if plan is not None else np.zeros(12))
        clock["t"] = t
        n = len(outputs)
        rt.request_cycle()
        deadline = time.monotonic() + 60.0
        while len(outputs) == n and time.monotonic() < deadline:
            time.sleep(0.002)
        assert len(outputs) > n, "no cycle output"
        return outputs[-1]

    rt.start()
    try:
        rt.on_odometry(0.0, np.zeros(12))
        rt.submit_mission(SHORT)
        deadline = time.monotonic() + 60.0
        while rt._ready is None and time.monotonic() < deadline:
            time.sleep(0.01)
        k = 0
        while rt.mission_id != 1:
            k += 1
            cycle_at(0.1 * k)
        rt.submit_mission(OTHER)
        during = [cycle_at(0.1 * (k + i)) for i in range(1, 8)]
        release.set()
        deadline = time.monotonic() + 60.0
        while rt._ready is None and time.monotonic() < deadline:
            time.sleep(0.01)
        after = cycle_at(0.1 * (k + 8))
    finally:
        release.set()
        rt.close(10.0)
    assert all(o.status.values["mission_id"] == 1 and o.status.values["mission_pending"] == 2 for o in during)
    assert all(o.status.values["source"] == "solved" for o in during)  # every cycle re-planned
    assert after.status.values["mission_id"] == 2
    assert log.count("info", "mission 2 started") == 1


def test_a_lockstep_odometry_gap_brakes_then_replans_and_the_mission_completes() -> None:
    rt, log, f = flying_short(40)
    # 0.5 s of simulated time without odometry; the autopilot levels and holds the vehicle.
    held = f.plant.state
    held[3:12] = 0.0
    f.plant.reset(held, f.plant.time_s + 0.5)
    u = f.step()
    out = f.outputs[-1]

    assert out.time_s == pytest.approx(f.plant.time_s - STEP_S)  # the cycle ran at once
    assert np.all(np.isfinite(u))
    assert log.count("error", "no odometry for 0.5") == 1
    assert out.status.values["odom_losses"] == 1
    f.fly_until(lambda: rt.controller.done, 15.0)
    assert rt.controller.done and rt.mission_id == 1


def test_nothing_is_commanded_before_the_graph_was_watched() -> None:
    rt, _ = realtime_runtime(await_graph=True)
    rt.on_odometry(0.0, np.zeros(12))
    assert rt.setpoint(0.0) is None
    rt.set_conflict(None, settled=False)
    assert rt.setpoint(0.01) is None
    rt.set_conflict(None, settled=True)
    assert rt.setpoint(0.02) == pytest.approx([HOVER_N, 0, 0, 0])


# ---- a mission replaced mid-manoeuvre
AWAY = Mission(np.array([[6.0, 0.0, 4.0]]), np.array([6.0, 6.0, 4.0]), 0.0)
BACK = Mission(np.array([[0.0, 3.0, 3.0]]), np.array([-1.0, 3.0, 1.0]), 0.0)
# The state in which the planner over DDS received BACK (test_nodes_flight): 8.4 m/s, pitched
# 0.79 rad and pitching at -3.5 rad/s. From it, the plan of BACK pitched to 1.38 rad between its
# nodes 0.3 s ahead; flown, it reached 1.47 rad and rolled over (3.29 rad here, in process;
# the outcome without the fix is sensitive to the last digits of this state).
REPLACED_AT = np.array([1.29126315, -0.75142121, 1.44845494, 6.35197487, -3.57352971, 4.14919733,
                        -0.4572174, 0.7915115, -0.86351212,
                        -3.28937026, -3.49073802, -2.30833946])  # fmt: skip


def _assert_upright_to_capture(f: Flight, mission: Mission, from_step: int, speed0_mps: float) -> None:
    rt = f.rt
    assert rt.controller.done and rt.controller.mission is mission
    flown = np.array(f.states[from_step:])
    tilt, speed = float(np.max(np.abs(flown[:, 6:8]))), float(np.max(np.linalg.norm(flown[:, 3:6], axis=1)))
    assert tilt <= CFG.limits.tilt_max_rad + 0.05, tilt  # the nominal flights' margin
    assert speed < speed0_mps + 2.0, (speed0_mps, speed)
    low = float(np.min(flown[:, 2]))
    assert low > mission.final_position_m[2] - CFG.mpc.waypoint_tolerance_m, low
    rates = float(np.max(np.abs(flown[:, 9:12])))
    assert rates < 12.0, rates  # body rates [rad/s]


def test_a_mission_replaced_mid_manoeuvre_is_flown_upright() -> None:
    rt, log = lockstep_runtime()
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    rt.submit_mission(AWAY)
    f.fly_until(lambda: np.linalg.norm(f.plant.state[0:3]) > 2.0, 10.0)
    switch, speed0 = len(f.states), float(np.linalg.norm(f.plant.state[3:6]))
    assert speed0 > 5.0  # mid-manoeuvre

    assert rt.submit_mission(BACK).mission_id == 2
    f.step()
    built = len(rt.controller.problems)  # the mission's NLPs, prepared before its first solve
    f.fly_until(lambda: rt.controller.done, 10.0)

    # Before the node tilt bound was tightened on such plans: 1.41 rad.
    _assert_upright_to_capture(f, BACK, switch, speed0)
    assert rt.controller.tilt_resolves >= 1
    assert len(rt.controller.problems) == built  # the re-solves built no NLP in flight
    assert log.count("info", "mission 2 complete") == 1


def test_a_mission_received_in_a_fast_pitching_state_is_flown_upright() -> None:
    rt, _ = lockstep_runtime()
    f = flight(rt)
    f.plant.reset(REPLACED_AT, 0.0)
    rt.on_odometry(0.0, REPLACED_AT)
    rt.submit_mission(BACK)
    f.fly_until(lambda: rt.controller.done, 10.0)

    _assert_upright_to_capture(f, BACK, 0, float(np.linalg.norm(REPLACED_AT[3:6])))
    assert rt.controller.tilt_resolves >= 1  # the first plan left the box between its nodes
    first = next(o.plan for o in f.outputs if o.plan is not None)
    judged_s = TILT_JUDGED_CYCLES * CFG.mpc.cycle_period_s
    assert plan_tilt_excess_rad(first, REPLACED_AT, CFG.limits.tilt_max_rad, judged_s) <= TILT_EXCESS_TOL_RAD
