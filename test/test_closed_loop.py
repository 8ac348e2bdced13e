"""Closed-loop VH-MPC against the simulated plant, in process (thesis Chapter 4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from oracle import (
    assert_commands_within_bounds,
    assert_flown_within_tilt,
    audit_plans,
    judge,
)
from sim_plant import make_disturbance
from sim_plant.plant import Plant
from vhmpc_ros.core.controller import FAST_PROFILE, CommandSource, Phase, VhMpc, segment_closest_approach
from vhmpc_ros.core.feedback import TrackingFeedback
from vhmpc_ros.core.model import hover_input
from vhmpc_ros.core.ocp import OcpSolution, SolveStatus, WaypointOcp
from vhmpc_ros.core.params import Mission, load_config
from vhmpc_ros.core.trajectory import Trajectory
from vhmpc_ros.tools.simulation import run_closed_loop

# An admissible disturbance for our parameters: the thesis mission succeeded for
# every seed tried at this level (README, "Closed loop"), all 12 components.
ADMISSIBLE_W = 1.0
CFG = load_config()
RHO_M = CFG.mpc.waypoint_tolerance_m
DURATIONS_S = (CFG.mpc.phase_duration_min_s, CFG.mpc.phase_duration_max_s)
# The thesis mission flies at the tilt bound; the bound holds at the plan's nodes, and
# the flown attitude overshoots it between them: measured 1.2249 rad (+0.025) on the
# nominal flight. Margin: twice that.
NOMINAL_TILT_MARGIN_RAD = 0.05


def deterministic_config(**mpc):
    """Return the default config with the wall-time budget off (results independent of load)."""
    cfg = load_config()
    return dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0, **mpc))


@pytest.fixture(autouse=True)
def _every_plan_within_bounds():
    """Hold every plan any test here produces to the bounds at its nodes.

    A test that replaces the solver with a fake sees its fake, not this check.
    """
    with audit_plans(CFG.limits, DURATIONS_S) as audit:
        yield audit


def _audited_flight(disturbance):
    """Fly the thesis mission with every plan checked against the bounds at its nodes."""
    cfg = deterministic_config()
    with audit_plans(cfg.limits, DURATIONS_S) as audit:
        result = run_closed_loop(cfg, cfg.mission, disturbance, max_time_s=20.0)
    verdict = judge(result.times_s, result.states, cfg.mission, RHO_M, cfg.mpc.capture_speed_mps)
    return result, audit, verdict


@pytest.fixture(scope="module")
def nominal_flight():
    return _audited_flight(make_disturbance("none", 0.0))


@pytest.fixture(scope="module")
def nominal_run(nominal_flight):
    return nominal_flight[0]


@pytest.fixture(scope="module")
def disturbed_flight():
    return _audited_flight(make_disturbance("random", ADMISSIBLE_W, "all", seed=1, resample_period_s=0.5))


@pytest.fixture(scope="module")
def disturbed_run(disturbed_flight):
    return disturbed_flight[0]


def test_thesis_mission_succeeds_without_disturbance(nominal_flight):
    result, audit, verdict = nominal_flight
    s = result.summary()
    assert s["success"], s
    # The oracle's reading of the plant's path, not the controller's own.
    assert verdict.success, verdict
    # Measured closest approaches 0.1 / 5.4 / 1.7 / 0.6 mm: the plan goes through each
    # waypoint and the flight follows it; 5 cm is ten times the worst.
    assert max(verdict.closest_m) < 0.05, verdict.closest_m
    # The oracle's capture is the controller's (both the first sample near and slow).
    assert verdict.capture_time_s == pytest.approx(s["flight_time_s"], abs=1e-9)
    entries = [p.entry_time_s for p in verdict.passages]
    assert entries == sorted(entries)
    assert s["final_error_m"] <= RHO_M and s["final_speed_mps"] <= CFG.mpc.capture_speed_mps
    # Measured 9.895 s (the offline optimum of the same OCP is 9.93 s at N = 8; passing
    # within rho is a bit quicker); 3 % either side.
    assert 9.6 < s["flight_time_s"] < 10.2
    assert s["max_disturbance_norm"] == 0.0
    assert s["fallbacks"] == 0  # measured: none


def test_every_plan_and_the_flight_respect_the_bounds_without_disturbance(nominal_flight):
    result, audit, _ = nominal_flight
    assert audit.checked >= 90  # measured 99 solves, each plan checked at every node
    assert audit.max_tilt_rad > CFG.limits.tilt_max_rad - 0.01  # the bound is active: it is tested
    assert_commands_within_bounds(result.commands, CFG.limits)
    assert_flown_within_tilt(result.states, CFG.limits, NOMINAL_TILT_MARGIN_RAD)


def test_thesis_mission_succeeds_under_admissible_random_disturbance(disturbed_flight):
    result, audit, verdict = disturbed_flight
    s = result.summary()
    assert s["success"], s
    assert verdict.success, verdict
    # Measured closest approaches 1.5 / 7.4 / 13.2 / 2.0 cm.
    assert max(verdict.closest_m) < 0.3, verdict.closest_m
    # Measured 10.07 s, 0.18 s longer than without the disturbance (11.415 s before a plan
    # leaving the tilt box between its nodes was re-solved with a tighter node bound); 3 %.
    assert 9.7 < s["flight_time_s"] < 10.35
    assert 0.5 * ADMISSIBLE_W < s["max_disturbance_norm"] <= ADMISSIBLE_W * (1 + 1e-12)
    assert audit.checked >= 100  # measured 115
    assert_commands_within_bounds(result.commands, CFG.limits)


def _angle_step_response_rad() -> float:
    """Return the peak tilt of the hover LQR after a unit step (1 rad/s) of w on one Euler-angle row."""
    w = np.zeros(12)
    w[7] = 1.0
    plant = Plant(CFG.vehicle, CFG.limits, disturbance=lambda t, x=None, target=None: w)
    feedback, hover = TrackingFeedback(CFG.vehicle, CFG.limits), hover_input(CFG.vehicle)
    peak = 0.0
    for _ in range(300):  # 3 s: the peak comes within 0.5 s
        plant.advance(feedback.command(hover, np.zeros(12), plant.state), 0.01)
        peak = max(peak, float(np.max(np.abs(plant.state[6:8]))))
    return peak


def test_the_flown_tilt_stays_near_its_bound_under_the_admissible_disturbance(disturbed_flight):
    """W = 1 on all 12 components: on the Euler-angle rows w moves the attitude itself.

    The plan does not know w; the tracking LQR answers a step of w on an angle row with a
    transient (measured 0.104 rad per rad/s; no steady offset), and the random profile steps
    w every 0.5 s. On the rate rows w is 1 rad/s^2 against 62 rad/s^2 of torque authority
    (0.004 rad per unit step): not the cause. So the bound is the nominal margin plus that
    transient for the largest angle-row step of this sequence (0.62 rad/s: 1.314 rad);
    measured 1.293 rad (2.26 rad before a plan leaving the tilt box between its nodes was
    re-solved), past tilt_max + 0.05 five times, for 0.25 s at most (1.6 s before).
    """
    result, _, _ = disturbed_flight
    disturbance = make_disturbance("random", ADMISSIBLE_W, "all", seed=1, resample_period_s=0.5)
    n_intervals = int(result.times_s[-1] / 0.5) + 1
    w = np.array([ADMISSIBLE_W * disturbance.interval_value(k) for k in range(n_intervals)])
    largest_step = float(np.max(np.abs(np.diff(w[:, 6:8], axis=0))))
    response = _angle_step_response_rad()
    assert 0.09 < response < 0.12, response  # the LQR's own figure (0.104 rad), checked here
    assert_flown_within_tilt(result.states, CFG.limits, NOMINAL_TILT_MARGIN_RAD + response * largest_step)
    tilt = np.max(np.abs(np.asarray(result.states)[:, 6:8]), axis=1)
    step_s = float(np.median(np.diff(result.times_s)))
    above = np.concatenate([[0], (tilt > CFG.limits.tilt_max_rad + NOMINAL_TILT_MARGIN_RAD).astype(int), [0]])
    edges = np.flatnonzero(np.diff(above))
    longest_s = float(np.max(edges[1::2] - edges[0::2], initial=0)) * step_s
    assert longest_s <= 0.5, longest_s  # back within the nominal margin inside one resampling period


def test_a_limited_look_ahead_flies_the_thesis_mission(monkeypatch, _every_plan_within_bounds):
    """K = 2 phases at a time: each passage slides the window onto a phase the last plan lacks."""
    cfg = deterministic_config(lookahead_phases=2)
    extended = []
    original = VhMpc._extended_plan

    def counted(self, *args, **kwargs):
        extended.append(self.active)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(VhMpc, "_extended_plan", counted)
    result = run_closed_loop(cfg, cfg.mission, make_disturbance("none", 0.0), max_time_s=20.0)
    verdict = judge(result.times_s, result.states, cfg.mission, RHO_M, cfg.mpc.capture_speed_mps)
    assert verdict.success, verdict
    # Measured: the window slid on at 3 passages (waypoints 1-3), the last one ends at rest.
    assert extended == [1, 2, 3]
    assert max(verdict.closest_m) < 0.05, verdict.closest_m  # measured 27 mm at most
    assert 9.6 < result.summary()["flight_time_s"] < 10.3  # measured 9.975 s
    assert _every_plan_within_bounds.checked >= 90  # measured 100
    assert_commands_within_bounds(result.commands, CFG.limits)
    assert_flown_within_tilt(result.states, CFG.limits, NOMINAL_TILT_MARGIN_RAD)  # measured 1.2297 rad


def test_fixed_horizon_mpc_does_not_reach_first_waypoint_in_vhmpc_mission_time(nominal_run):
    """Case A: VH-MPC finishes the whole mission before fixed-horizon MPC reaches waypoint 1."""
    vh_time = nominal_run.summary()["flight_time_s"]
    cfg = deterministic_config(horizon_mode="fixed", fixed_horizon_s=3.0)
    fixed = run_closed_loop(cfg, cfg.mission, make_disturbance("none", 0.0), max_time_s=vh_time)
    first = fixed.summary()["waypoints"][0]
    assert not first["passed"]
    assert first["min_distance_m"] > cfg.mpc.waypoint_tolerance_m
    # It is not stuck: it made most of the way and slows down near the target (Fig. 4.2).
    assert first["min_distance_m"] < 5.0


def test_optimal_cost_decreases_every_cycle_on_first_segment(disturbed_run):
    """Theorem 2's Lyapunov argument, gamma = 1e-4 under the admissible disturbance."""
    first = [r for r in disturbed_run.reports if r.active_waypoint == 0 and not r.fallback]
    costs = np.array([r.cost for r in first])
    assert len(costs) >= 15
    steps = np.diff(costs)
    # Measured: every step negative, mean -0.10 (= -delta t: time-to-go shrinks by one cycle).
    assert np.all(steps < 0), steps
    assert -0.13 < steps.mean() < -0.07


def test_passage_is_detected_between_samples():
    cfg = deterministic_config()
    ctrl = VhMpc(cfg, Mission(np.array([[5.0, 0.0, 0.0]]), np.array([10.0, 0.0, 0.0])))
    x0, x1 = np.zeros(12), np.zeros(12)
    x0[1] = 0.3
    x1[0], x1[1] = 8.0, 0.3  # samples 5 m and 3 m from the waypoint; the segment passes 0.3 m away
    ctrl.observe(0.0, x0)
    ctrl.observe(0.1, x1)
    rec = ctrl.records[0]
    assert rec.passed and rec.min_distance_m == pytest.approx(0.3)
    assert rec.time_s == pytest.approx(0.1 * 5.0 / 8.0)
    assert ctrl.active == 1


def test_missed_waypoint_is_pursued_not_skipped():
    cfg = deterministic_config()
    ctrl = VhMpc(cfg, Mission(np.array([[5.0, 0.0, 0.0]]), np.array([10.0, 0.0, 0.0])))
    x0, x1 = np.zeros(12), np.zeros(12)
    x0[1] = x1[1] = 0.6
    x1[0] = 10.0  # flies past the waypoint 0.6 m beside it
    ctrl.observe(0.0, x0)
    ctrl.observe(0.1, x1)
    assert not ctrl.records[0].passed and ctrl.active == 0
    assert ctrl.records[0].min_distance_m == pytest.approx(0.6)
    assert np.allclose(ctrl.active_target, [5.0, 0.0, 0.0])


def test_segment_closest_approach_endpoints():
    d, s = segment_closest_approach(np.zeros(3), np.array([1.0, 0, 0]), np.array([2.0, 0, 0]))
    assert (d, s) == (pytest.approx(1.0), 1.0)
    d, s = segment_closest_approach(np.zeros(3), np.zeros(3), np.array([0.0, 3.0, 4.0]))
    assert (d, s) == (pytest.approx(5.0), 0.0)


def test_collapsing_phase_is_never_evaluated_outside_its_interval():
    n = 4
    tau = np.linspace(-1, 1, n + 1)
    states = np.zeros((2, n + 1, 12))
    states[0, :, 0] = 1.0 + tau  # phase 0: x from 0 to 2 over 0.05 s
    states[1, :, 0] = 2.0
    controls = np.zeros((2, n + 1, 4))
    traj = Trajectory(0.0, np.array([0.05, 1.0]), states, controls)
    shifted = traj.shifted(0.04)  # active phase has 0.01 s left: shorter than a cycle
    assert shifted.durations_s[0] == pytest.approx(0.01)
    # Past every phase: clamp to the last node instead of extrapolating the polynomial.
    assert traj.state_at(5.0)[0] == pytest.approx(2.0)
    assert traj.state_at(-1.0)[0] == pytest.approx(0.0)


def _failed(*_args, **_kwargs) -> OcpSolution:
    return OcpSolution(SolveStatus.INFEASIBLE, "Infeasible_Problem_Detected", None, float("nan"), 7, 0.001)


def test_solver_failure_falls_back_to_previous_plan_then_hover(monkeypatch):
    cfg = deterministic_config(plan_max_age_s=0.25)
    mission = Mission(np.zeros((0, 3)), np.array([3.0, 0.0, 2.0]))
    ctrl = VhMpc(cfg, mission)
    x = np.zeros(12)
    ok = ctrl.cycle(0.0, x)
    assert ok.source is CommandSource.SOLVED and ok.status.usable
    monkeypatch.setattr(WaypointOcp, "solve", _failed)
    lower, upper = cfg.limits.input_bounds()
    sources = []
    for k in range(1, 5):
        report = ctrl.cycle(0.1 * k, x)
        assert report.fallback and "Infeasible" in report.message
        sources.append(report.source)
        u = ctrl.command(0.1 * k, x)
        assert np.all(np.isfinite(u)) and np.all(u >= lower) and np.all(u <= upper)
    assert sources == [CommandSource.PREVIOUS_PLAN] * 2 + [CommandSource.HOVER] * 2
    assert ctrl.fallbacks == 4 and ctrl.solver_failures == 4
    # Hover holds the current position with hover thrust at rest.
    assert ctrl.command(0.5, x) == pytest.approx([cfg.vehicle.hover_thrust_n, 0, 0, 0])


def test_limited_iterate_is_flown_instead_of_hovering_once_the_plan_is_too_old(monkeypatch):
    cfg = deterministic_config(plan_max_age_s=0.25)
    mission = Mission(np.zeros((0, 3)), np.array([3.0, 0.0, 2.0]))
    ctrl = VhMpc(cfg, mission)
    x = np.zeros(12)
    ok = ctrl.cycle(0.0, x)
    assert ok.source is CommandSource.SOLVED
    limit = ctrl.profile.rescue_violation
    assert limit > ctrl.profile.early_stop_violation
    defect = {"value": 0.5 * (limit + ctrl.profile.early_stop_violation)}

    def _timed_out(self, x0, *_args, t0_s=0.0, **_kwargs):
        traj = ok_plan.shifted(t0_s)
        return OcpSolution(
            SolveStatus.TIME_LIMIT, "Maximum_WallTime_Exceeded", traj, 1.0, 9, 0.03,
            constraint_violation=defect["value"],
        )  # fmt: skip

    ok_plan = ctrl.plan
    monkeypatch.setattr(WaypointOcp, "solve", _timed_out)
    sources = [ctrl.cycle(0.1 * k, x).source for k in range(1, 4)]
    # Too rough to replace a young plan, flown once the alternative is a hover.
    assert sources == [CommandSource.PREVIOUS_PLAN] * 2 + [CommandSource.SOLVED]
    assert ctrl.plan_time_s == pytest.approx(0.3)
    # An iterate beyond the rescue limit is not flown: previous plan, then hover.
    defect["value"] = 2.0 * limit
    sources = [ctrl.cycle(0.3 + 0.1 * k, x).source for k in range(1, 5)]
    assert sources == [CommandSource.PREVIOUS_PLAN] * 2 + [CommandSource.HOVER] * 2


def test_non_finite_state_yields_no_plan_and_a_finite_command():
    cfg = deterministic_config()
    ctrl = VhMpc(cfg, Mission(np.zeros((0, 3)), np.array([1.0, 0.0, 1.0])))
    x = np.zeros(12)
    x[4] = np.nan
    report = ctrl.cycle(0.0, x)
    assert report.fallback and report.source is CommandSource.HOVER
    assert np.all(np.isfinite(ctrl.command(0.0, np.zeros(12))))


def test_capture_then_regulator_holds_final_state():
    cfg = deterministic_config(capture_hold_s=2.0)
    mission = Mission(np.zeros((0, 3)), np.array([2.0, -1.0, 1.5]))
    result = run_closed_loop(cfg, mission, make_disturbance("none", 0.0), max_time_s=15.0)
    s = result.summary()
    assert s["success"] and result.captured
    after = result.times_s >= result.capture_time_s + 1.0
    err = np.linalg.norm(result.states[after, 0:3] - mission.final_position_m, axis=1)
    assert err.max() < 0.2
    assert result.reports[-1].source is CommandSource.REGULATOR


def test_new_mission_replans_from_current_state():
    cfg = deterministic_config()
    ctrl = VhMpc(cfg, Mission(np.zeros((0, 3)), np.array([5.0, 0.0, 2.0])))
    x = np.zeros(12)
    x[0:3] = [1.0, 1.0, 1.0]
    ctrl.cycle(0.0, x)
    ctrl.set_mission(Mission(np.array([[0.0, 4.0, 3.0]]), np.array([0.0, 6.0, 1.0])))
    assert ctrl.phase is Phase.FLYING and ctrl.active == 0
    report = ctrl.cycle(0.1, x)
    assert report.status.usable and report.n_phases == 2
    assert ctrl.plan.states[0, 0, 0:3] == pytest.approx([1.0, 1.0, 1.0])
    assert ctrl.plan.states[0, -1, 0:3] == pytest.approx([0.0, 4.0, 3.0], abs=1e-6)


def test_solver_failures_are_counted_by_status():
    cfg = deterministic_config()
    # Three iterations a cycle: the first segment's warm solves stop at the limit.
    profile = dataclasses.replace(FAST_PROFILE, max_iter=3, early_stop_violation=0.0, rescue_violation=0.0)
    ctrl = VhMpc(cfg, profile=profile)
    mission = Mission(np.zeros((0, 3)), np.array([4.0, 0.0, 2.0]))
    summary = run_closed_loop(cfg, mission, max_time_s=1.0, controller=ctrl).summary()
    statuses = summary["solver_failure_statuses"]
    assert summary["solver_failures"] > 0
    assert sum(statuses.values()) == summary["solver_failures"]
    assert set(statuses) <= {s.value for s in SolveStatus if not s.usable}
    assert statuses.get(SolveStatus.ITERATION_LIMIT.value, 0) > 0


def test_a_flown_controller_is_freed_without_the_cyclic_garbage_collector():
    """No reference cycles: its NLPs go when it does, not later, inside someone's solve."""
    import gc
    import weakref

    cfg = deterministic_config()
    ctrl = VhMpc(cfg)
    mission = Mission(np.array([[2.0, 0.0, 1.0]]), np.array([3.0, 1.0, 1.0]))
    result = run_closed_loop(cfg, mission, max_time_s=0.5, controller=ctrl)
    assert result.reports and ctrl.problems
    refs = [weakref.ref(ctrl)] + [weakref.ref(ocp) for ocp in ctrl.problems]
    gc.disable()
    try:
        del ctrl, result
        assert all(r() is None for r in refs)
    finally:
        gc.enable()


def _stopped_cycles(result) -> int:
    """Warm cycles whose solve ended without a converged plan (the iteration cap or a failure)."""
    warm = [r for r in result.reports if r.status is not None and not r.cold]
    return sum(r.fallback or not r.status.usable for r in warm)


def test_a_next_target_box_flies_the_mission_through_every_waypoint_with_fewer_stopped_cycles(
    disturbed_flight,
):
    """``mpc.next_target_box_m``: each plan may reach the next target anywhere in a small box.

    The cycles just before a passage, whose plan must still reach the waypoint's centre, are the
    ones that end at the iteration cap; a box of 0.1 m (corners 0.17 m off, within rho / 2)
    makes them converge. Same disturbed flight as above (budget off, so it is deterministic).
    """
    exact = disturbed_flight[0]
    cfg = deterministic_config(next_target_box_m=0.1)
    disturbance = make_disturbance("random", ADMISSIBLE_W, "all", seed=1, resample_period_s=0.5)
    with audit_plans(cfg.limits, DURATIONS_S) as audit:
        boxed = run_closed_loop(cfg, cfg.mission, disturbance, max_time_s=20.0)
    verdict = judge(boxed.times_s, boxed.states, cfg.mission, RHO_M, cfg.mpc.capture_speed_mps)
    assert verdict.success, verdict
    # Measured closest approaches 15.9 / 12.2 / 9.7 / 11.4 cm (the box's corners: 17.3 cm).
    assert max(verdict.closest_m) < 0.5 * RHO_M, verdict.closest_m
    # Measured 13 stopped cycles exactly, 2 with the box.
    assert _stopped_cycles(exact) >= 10 and _stopped_cycles(boxed) <= 4
    # Measured 10.025 s against 10.070 s: within 1 %.
    flight_s, exact_s = boxed.summary()["flight_time_s"], exact.summary()["flight_time_s"]
    assert abs(flight_s - exact_s) <= 0.01 * exact_s, (flight_s, exact_s)
    assert audit.checked >= 100  # measured 104 plans, each within the bounds at its nodes
    assert_commands_within_bounds(boxed.commands, CFG.limits)
