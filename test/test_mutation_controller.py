"""The controller's decisions with a scripted solver (found by `make mutate`).

The closed-loop tests fly IPOPT's plans and judge where the vehicle goes; which plan
is flown after which solver outcome, how old a plan may get, what a passage is stamped
with and which NLP settings a window asks for are left free there. Here the backend
returns scripted solutions (no NLP is built or solved), so each rule of VhMpc is
checked exactly and fast.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vhmpc_ros.core.backends import SolverBackend
from vhmpc_ros.core.controller import (
    BUDGET_MARGIN_S,
    FAST_PROFILE,
    REFERENCE_PROFILE,
    TILT_EXCESS_TOL_RAD,
    CommandSource,
    Phase,
    VhMpc,
    _continuable,
    brake_state,
    segment_closest_approach,
    thesis_cost,
)
from vhmpc_ros.core.model import hover_input
from vhmpc_ros.core.ocp import OcpSettings, OcpSolution, SolveStatus
from vhmpc_ros.core.params import Mission, load_config
from vhmpc_ros.core.trajectory import Trajectory

CFG = load_config()
N = CFG.mpc.nodes_per_phase
MISSION = Mission(np.array([[3.0, 0.0, 2.0], [3.0, 3.0, 2.0]]), np.array([0.0, 3.0, 2.0]), 0.5)


def cfg(**mpc):
    return dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, **mpc))


def plan(t0_s: float = 0.0, k: int = 3, duration_s: float = 1.0, u0: float = 5.0) -> Trajectory:
    states = np.zeros((k, N + 1, 12))
    controls = np.zeros((k, N + 1, 4))
    controls[..., 0] = u0
    return Trajectory(t0_s, np.full(k, duration_s), states, controls)


def solution(status: SolveStatus, traj: Trajectory | None = None, violation: float = 0.0, cost: float = 1.0):
    finite = np.zeros(3)
    return OcpSolution(
        status, f"ipopt says {status.value}", traj, cost, 7, 0.001, finite, finite, finite, violation
    )


class ScriptedOcp:
    """An NLP whose solves return the next scripted solution, recording what they were asked."""

    def __init__(self, settings: OcpSettings, script: list) -> None:
        self.settings = settings
        self.script = script
        self.calls: list[dict] = []

    def solve(
        self, x0, interior, final, gamma, guess=None, multipliers=None, t0_s=0.0, tilt_max_rad=None,
        deadline_s=None,
    ):  # fmt: skip
        self.calls.append(
            {
                "x0": x0,
                "interior": interior,
                "final": final,
                "gamma": gamma,
                "t0_s": t0_s,
                "tilt": tilt_max_rad,
                "guess": guess,
                "multipliers": multipliers,
                "deadline_s": deadline_s,
            }
        )
        return self.script.pop(0)(t0_s, self.settings.n_phases) if self.script else None


class ScriptedBackend(SolverBackend):
    name = "scripted"
    uses_warm_start = False

    def __init__(self, script: list) -> None:
        self.script = script  # shared by every NLP, in solve order
        self.built: list[OcpSettings] = []

    def build(self, cfg_, settings):
        self.built.append(settings)
        return ScriptedOcp(settings, self.script)


def ctrl_with(script: list, mission: Mission | None = MISSION, profile=FAST_PROFILE, **mpc) -> VhMpc:
    return VhMpc(cfg(solve_budget_s=0.0, **mpc), mission, profile=profile, backend=ScriptedBackend(script))


def solved(status: SolveStatus = SolveStatus.OPTIMAL, violation: float = 0.0):
    return lambda t0, k: solution(status, plan(t0, k), violation)


def failed(status: SolveStatus = SolveStatus.FAILED, with_plan: bool = False, violation: float = 0.0):
    return lambda t0, k: solution(status, plan(t0, k) if with_plan else None, violation, cost=math.nan)


# ---- geometry of a passage


def test_closest_approach_of_a_segment() -> None:
    p0, p1 = np.zeros(3), np.array([2.0, 0.0, 0.0])
    assert segment_closest_approach(p0, p1, np.array([0.5, 1.0, 0.0])) == (1.0, 0.25)
    assert segment_closest_approach(p0, p1, np.array([-1.0, 0.0, 0.0])) == (1.0, 0.0)
    assert segment_closest_approach(p0, p1, np.array([3.0, 0.0, 4.0])) == (math.sqrt(17.0), 1.0)
    assert segment_closest_approach(p0, p0, np.array([0.0, 3.0, 4.0])) == (5.0, 0.0)


def test_passages_are_stamped_where_the_segment_came_closest_and_taken_in_order() -> None:
    ctrl = ctrl_with([])
    x = np.zeros(12)
    x[2] = 2.0
    ctrl.observe(0.0, x)
    x = x.copy()
    x[0:3] = [4.0, 0.0, 2.0]  # past waypoint 0 (on the segment at 3/4 of the way) in one step
    ctrl.observe(1.0, x)
    rec = ctrl.records[0]
    assert rec.passed and rec.time_s == pytest.approx(0.75) and rec.min_distance_m == pytest.approx(0.0)
    assert ctrl.active == 1 and not ctrl.records[1].passed
    # the next target is judged from the passage on: closest at (3, 0, 2), 3 m away
    assert ctrl.records[1].min_distance_m == pytest.approx(3.0)
    # both remaining interior points in one segment: 0 -> (3, 3.2) passes (3, 3) but the final is far
    x2 = x.copy()
    x2[0:3] = [3.0, 3.2, 2.0]
    ctrl.observe(2.0, x2)
    assert ctrl.active == 2 and ctrl.records[1].passed and 1.0 < ctrl.records[1].time_s < 2.0
    assert ctrl.phase is Phase.FLYING and ctrl.active_target.tolist() == [0.0, 3.0, 2.0]


def test_a_waypoint_at_exactly_the_tolerance_is_passed_and_beyond_is_not() -> None:
    rho = CFG.mpc.waypoint_tolerance_m
    for offset, passed in [(rho, True), (rho + 1e-6, False)]:
        ctrl = ctrl_with([])
        x = np.zeros(12)
        x[0:3] = [3.0, offset, 2.0]
        ctrl.observe(0.0, x)
        assert ctrl.records[0].passed is passed
        assert ctrl.records[0].min_distance_m == pytest.approx(offset)


@pytest.mark.parametrize(
    "offset_m, speed_mps, captured",
    [(0.5, 0.5, True), (0.5, 0.51, False), (0.51, 0.0, False), (0.0, 0.0, True)],
)
def test_the_final_point_is_captured_within_rho_and_below_the_capture_speed(
    offset_m: float, speed_mps: float, captured: bool
) -> None:
    ctrl = ctrl_with([], Mission(np.zeros((0, 3)), np.array([1.0, 1.0, 1.0]), 0.7))
    x = np.zeros(12)
    x[0:3] = [1.0 + offset_m, 1.0, 1.0]
    x[4] = speed_mps
    ctrl.observe(3.0, x)
    assert ctrl.done is captured
    if captured:
        assert ctrl.capture_time_s == 3.0 and ctrl.records[0].time_s == 3.0
        assert ctrl.source is CommandSource.REGULATOR and ctrl.active_target is None
        np.testing.assert_array_equal(ctrl.hold_state, ctrl.mission.final_state())
        report = ctrl.cycle(4.0, x)
        assert (report.source, report.message, report.n_phases) == (CommandSource.REGULATOR, "captured", 0)
    else:
        assert ctrl.phase is Phase.FLYING and ctrl.capture_time_s is None


def test_a_non_finite_observation_is_ignored_and_nothing_is_tracked_without_a_mission() -> None:
    ctrl = ctrl_with([])
    x = np.zeros(12)
    x[0:3] = [3.0, 0.0, 2.0]
    x[5] = math.nan
    ctrl.observe(0.0, x)
    assert not ctrl.records[0].passed and math.isinf(ctrl.records[0].min_distance_m)
    idle = ctrl_with([], None)
    idle.observe(0.0, np.zeros(12))
    assert idle.records == [] and idle.active_target is None and idle.n_targets == 0
    report = idle.cycle(0.0, np.zeros(12))
    assert (report.source, report.message, report.fallback) == (CommandSource.HOVER, "idle", False)


# ---- windows and NLP settings


def test_the_window_covers_what_is_left_up_to_the_look_ahead() -> None:
    many = Mission(np.array([[float(i), 0.0, 1.0] for i in range(1, 9)]), np.array([9.0, 0.0, 1.0]))
    ctrl = ctrl_with([], many)
    assert ctrl._window() == (6, "position")
    assert ctrl.windows() == [
        (6, "position"),
        (6, "rest"),
        (5, "rest"),
        (4, "rest"),
        (3, "rest"),
        (2, "rest"),
        (1, "rest"),
    ]
    assert ctrl.active == 0  # windows() leaves the active target as it was
    ctrl.active = 3
    assert ctrl._window() == (6, "rest")
    assert ctrl_with([], many, lookahead_phases=2)._window() == (2, "position")
    assert ctrl_with([], MISSION, lookahead_phases=3)._window() == (3, "rest")
    assert ctrl_with([], many, horizon_mode="fixed")._window() == (1, "rest")
    assert ctrl_with([], None).windows() == []


def test_targets_of_a_window_end_at_the_final_state_or_a_position() -> None:
    ctrl = ctrl_with([])
    interior, final = ctrl._targets(3, "rest")
    np.testing.assert_array_equal(interior, [[3, 0, 2], [3, 3, 2]])
    np.testing.assert_array_equal(final, MISSION.final_state())
    interior, final = ctrl._targets(2, "position")
    np.testing.assert_array_equal(interior, [[3, 0, 2]])
    assert final[0:3].tolist() == [3.0, 3.0, 2.0] and final[8] == 0.5 and not final[3:8].any()
    ctrl.active = 2
    interior, final = ctrl._targets(1, "rest")
    assert interior.shape == (0, 3)
    np.testing.assert_array_equal(final, MISSION.final_state())


def test_prepare_builds_the_first_window_cold_and_warm_then_the_rest_warm() -> None:
    ctrl = ctrl_with([])
    ctrl.prepare()
    built = [(s.n_phases, s.terminal, s.warm_start) for s in ctrl.backend.built]
    assert built == [(3, "rest", True), (3, "rest", False), (2, "rest", True), (1, "rest", True)]
    ctrl.prepare()
    assert len(ctrl.backend.built) == 4  # built once
    assert len(ctrl.problems) == 4


@pytest.mark.parametrize(
    "budget_s, warm, expected_s",
    [
        (0.03, True, 0.03 - BUDGET_MARGIN_S),
        (0.004, True, 0.25 * 0.004),  # never below a quarter of the budget
        (0.03, False, 0.8 * 0.1),  # cold: the profile's fraction of the cycle
        (0.0, True, None),  # no budget at all
        (0.0, False, None),
    ],
)
def test_the_nlp_wall_time_limits(budget_s: float, warm: bool, expected_s: float | None) -> None:
    ctrl = VhMpc(cfg(solve_budget_s=budget_s), MISSION, backend=ScriptedBackend([]))
    limit = ctrl.solver(3, "rest", warm=warm).settings.max_wall_time_s
    assert limit == (pytest.approx(expected_s) if expected_s is not None else None)


def test_the_profile_reaches_the_warm_and_the_cold_nlp() -> None:
    ctrl = VhMpc(cfg(solve_budget_s=0.03), MISSION, backend=ScriptedBackend([]))
    warm = ctrl.solver(3, "rest", warm=True).settings
    cold = ctrl.solver(3, "rest", warm=False).settings
    p = FAST_PROFILE
    assert (warm.tol, warm.acceptable_iter, warm.max_iter) == (p.tol, p.acceptable_iter, p.max_iter)
    assert warm.acceptable_constr_viol_tol == p.acceptable_constr_viol_tol
    assert (cold.tol, cold.acceptable_iter, cold.max_iter) == (p.cold_tol, 5, p.cold_max_iter)
    assert cold.acceptable_constr_viol_tol == 1e-2 and warm.acceptable_tol == cold.acceptable_tol
    assert warm.nodes_later_phases == min(p.nodes_later_phases, CFG.mpc.nodes_per_phase)
    assert tuple(cold.extra_options) == p.cold_options and tuple(warm.extra_options) == ()
    assert (warm.warm_start, cold.warm_start) == (True, False)
    assert warm.fixed_duration_s is None
    ref = VhMpc(cfg(solve_budget_s=0.03), MISSION, profile=REFERENCE_PROFILE, backend=ScriptedBackend([]))
    assert ref.solver(3, "rest").settings.max_wall_time_s is None  # the reference profile has no budget
    assert ref.solver(3, "rest").settings.nodes_later_phases is None
    few = VhMpc(cfg(nodes_per_phase=4), MISSION, backend=ScriptedBackend([]))
    assert few.solver(3, "rest").settings.nodes_later_phases == 4  # never more than N
    fixed = VhMpc(cfg(horizon_mode="fixed"), MISSION, backend=ScriptedBackend([]))
    assert fixed.solver(1, "rest").settings.fixed_duration_s == CFG.mpc.fixed_horizon_s


def test_solvers_are_shared_only_with_the_same_settings() -> None:
    a = ctrl_with([])
    a.prepare()
    b = ctrl_with([], Mission(np.zeros((0, 3)), np.ones(3)))
    b.backend = a.backend
    assert b.reuse_solvers(a) and b.problems == a.problems
    c = VhMpc(cfg(solve_budget_s=0.0, gamma=1.0), MISSION, backend=a.backend)
    assert not c.reuse_solvers(a) and c.problems == ()
    d = ctrl_with([], profile=REFERENCE_PROFILE)
    d.backend = a.backend
    assert not d.reuse_solvers(a)
    e = ctrl_with([])  # its own backend instance of the same type: shared
    assert e.reuse_solvers(a) and e.backend is a.backend


# ---- which plan is flown


def test_a_solved_cycle_reports_the_plan_it_made() -> None:
    ctrl = ctrl_with([solved(), solved()])
    x = np.zeros(12)
    report = ctrl.cycle(2.0, x)
    assert report.source is CommandSource.SOLVED and report.status is SolveStatus.OPTIMAL
    assert (report.time_s, report.n_phases, report.active_waypoint, report.fallback) == (2.0, 3, 0, False)
    assert report.cold and report.iterations == 7 and report.horizon_s == 3.0
    assert report.cost == pytest.approx(thesis_cost(solution(SolveStatus.OPTIMAL, ctrl.plan), CFG.mpc.gamma))
    assert ctrl.plan.t0_s == 2.0 and ctrl.plan_time_s == 2.0 and ctrl.source is CommandSource.SOLVED
    call = ctrl.backend.built[0]
    assert (call.n_phases, call.warm_start) == (3, False)  # a mission's first solve is cold
    ocp = ctrl.solver(3, "rest", warm=False)
    np.testing.assert_array_equal(ocp.calls[0]["interior"], MISSION.waypoints_m)
    assert ocp.calls[0]["t0_s"] == 2.0
    assert not ctrl.cycle(2.1, x).cold  # then warm


def test_the_thesis_cost_is_the_quadrature_of_one_plus_gamma_norm_u() -> None:
    traj = plan(k=2, duration_s=1.5, u0=3.0)
    # constant ||u|| = 3 on 3 s: J = 3 (1 + gamma 3) (the smoothing eps is far below)
    assert thesis_cost(solution(SolveStatus.OPTIMAL, traj), 0.1) == pytest.approx(3.0 * 1.3, rel=1e-6)
    assert thesis_cost(solution(SolveStatus.OPTIMAL, traj), 0.0) == pytest.approx(3.0)


def test_a_failed_solve_flies_the_young_plan_then_hovers_once_it_is_too_old() -> None:
    age_s = CFG.mpc.plan_max_age_s
    ctrl = ctrl_with([solved(), failed(), failed(), failed()])
    x = np.zeros(12)
    ctrl.cycle(0.0, x)
    first = ctrl.plan
    report = ctrl.cycle(age_s, x)  # exactly the age limit: still young
    assert report.source is CommandSource.PREVIOUS_PLAN and ctrl.plan is first and report.fallback
    assert report.message == "solver: ipopt says failed; using previous_plan"
    assert report.status is SolveStatus.FAILED and math.isnan(report.cost) and math.isnan(report.horizon_s)
    assert (ctrl.fallbacks, ctrl.solver_failures) == (1, 1)
    report = ctrl.cycle(age_s + 0.01, x)
    assert report.source is CommandSource.HOVER and ctrl.plan is None
    assert report.message == "solver: ipopt says failed; using hover"
    assert (ctrl.fallbacks, ctrl.solver_failures) == (2, 2)
    assert ctrl.command_law().source is CommandSource.HOVER


def test_a_plan_past_its_end_is_not_flown_after_a_failure() -> None:
    short = [lambda t0, k: solution(SolveStatus.OPTIMAL, plan(t0, k, duration_s=0.25)), failed(), failed()]
    ctrl = ctrl_with(short, plan_max_age_s=5.0)
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.plan.end_time_s == 0.75
    assert ctrl.cycle(0.74, np.zeros(12)).source is CommandSource.PREVIOUS_PLAN
    assert ctrl.cycle(0.75, np.zeros(12)).source is CommandSource.HOVER  # young, but over


def test_a_limited_iterate_is_used_when_feasible_enough() -> None:
    limit = FAST_PROFILE.early_stop_violation
    ctrl = ctrl_with([solved(SolveStatus.ITERATION_LIMIT, violation=limit)])
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
    ctrl = ctrl_with([solved(SolveStatus.TIME_LIMIT, violation=limit * 0.5)])
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
    ctrl = ctrl_with([solved(), solved(SolveStatus.ITERATION_LIMIT, violation=limit * 1.01)])
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.cycle(0.1, np.zeros(12)).source is CommandSource.PREVIOUS_PLAN  # a young plan beats it
    ctrl = ctrl_with([solved(SolveStatus.INFEASIBLE, violation=0.0)])
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.HOVER  # infeasible is never flown
    no_early = dataclasses.replace(FAST_PROFILE, early_stop_violation=0.0, rescue_violation=0.0)
    ctrl = ctrl_with([solved(SolveStatus.ITERATION_LIMIT, violation=0.0)], profile=no_early)
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.HOVER


def test_with_no_plan_to_fly_a_rougher_iterate_rescues_the_flight() -> None:
    rescue = FAST_PROFILE.rescue_violation
    ctrl = ctrl_with([solved(SolveStatus.TIME_LIMIT, violation=rescue)])
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
    ctrl = ctrl_with([solved(SolveStatus.TIME_LIMIT, violation=rescue * 1.01)])
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.HOVER
    ctrl = ctrl_with([lambda t0, k: solution(SolveStatus.TIME_LIMIT, plan(t0, k), 0.5, cost=math.nan)])
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.HOVER  # a non-finite cost is not rescued

    def nonfinite(t0, k):
        traj = plan(t0, k)
        traj.states[0, 1, 0] = math.nan
        return solution(SolveStatus.TIME_LIMIT, traj, 0.5)

    assert ctrl_with([nonfinite]).cycle(0.0, np.zeros(12)).source is CommandSource.HOVER


def test_a_long_hover_restarts_cold() -> None:
    n = FAST_PROFILE.cold_restart_cycles
    ctrl = ctrl_with([solved()] + [failed()] * (n + 1) + [solved()])
    x = np.zeros(12)
    ctrl.cycle(0.0, x)
    colds = [ctrl.cycle(1.0 + 0.1 * i, x).cold for i in range(n + 1)]
    assert colds == [False] * n + [True]  # n hovering cycles in a row, then cold
    assert len(ctrl.solver(3, "rest", warm=False).calls) == 2  # the first solve and the restart


def test_a_non_finite_state_makes_no_plan() -> None:
    ctrl = ctrl_with([solved()])
    x = np.zeros(12)
    x[3] = math.inf
    report = ctrl.cycle(0.0, x)
    assert (
        report.source is CommandSource.HOVER
        and report.message == "non-finite state: no new plan; using hover"
    )
    assert ctrl.backend.built == [] and ctrl.fallbacks == 1 and ctrl.solver_failures == 0


def test_restart_forgets_the_warm_start_and_set_mission_resets_everything() -> None:
    ctrl = ctrl_with([solved(), solved(), solved()])
    ctrl.cycle(0.0, np.zeros(12))
    ctrl.restart()
    assert ctrl.cycle(0.1, np.zeros(12)).cold
    assert ctrl.plan is not None  # the plan in use was kept meanwhile
    ctrl.set_mission(Mission(np.zeros((0, 3)), np.ones(3)))
    assert ctrl.plan is None and ctrl.active == 0 and ctrl.phase is Phase.FLYING and ctrl.n_targets == 1
    assert ctrl.capture_time_s is None and ctrl.hold_state is None
    assert ctrl.cycle(0.2, np.zeros(12)).cold


# ---- the command law


def test_the_law_tracks_a_plan_and_otherwise_holds_or_brakes() -> None:
    ctrl = ctrl_with([solved()])
    hover = hover_input(CFG.vehicle)
    law = ctrl.command_law()
    assert not law.tracking and law.phase is Phase.FLYING
    x = np.zeros(12)
    x[0:3] = [1.0, 2.0, 3.0]
    x[8] = 0.3
    np.testing.assert_array_equal(law.reference(x), brake_state(x))
    np.testing.assert_allclose(law.command(0.0, brake_state(x)), hover, atol=1e-9)
    ctrl.cycle(0.0, np.zeros(12))
    law = ctrl.command_law()
    assert law.tracking
    np.testing.assert_allclose(law.command(0.5, np.zeros(12)), [5.0, 0, 0, 0], atol=1e-9)  # on the plan
    open_loop = dataclasses.replace(law, feedback=None)
    x_off = np.zeros(12)
    x_off[0] = 1.0
    np.testing.assert_allclose(open_loop.command(0.5, x_off), [5.0, 0, 0, 0])  # feed-forward only
    assert law.command(0.5, x_off)[0] != 5.0 or law.command(0.5, x_off)[2] != 0.0  # feedback acts
    big = dataclasses.replace(open_loop, plan=plan(u0=1e3))
    assert big.command(0.5, x_off)[0] == CFG.limits.thrust_max_n  # clipped to the box
    braking = dataclasses.replace(law, source=CommandSource.HOVER)
    assert not braking.tracking
    held = dataclasses.replace(law, phase=Phase.IDLE, hold_state=brake_state(x))
    np.testing.assert_array_equal(held.reference(np.zeros(12)), brake_state(x))
    flying_hold = dataclasses.replace(law, hold_state=brake_state(x), source=CommandSource.HOVER)
    np.testing.assert_array_equal(flying_hold.reference(np.zeros(12)), np.zeros(12))  # flying: brakes


def test_the_command_is_never_non_finite_and_the_law_is_a_copy() -> None:
    ctrl = ctrl_with([])
    x = np.zeros(12)
    x[0] = math.nan
    np.testing.assert_array_equal(ctrl.command(0.0, x), hover_input(CFG.vehicle))
    ctrl.hold_state = np.ones(12)
    law = ctrl.command_law()
    law.hold_state[0] = 5.0
    assert ctrl.hold_state[0] == 1.0


def test_continuable_needs_a_limit_and_finite_iterates() -> None:
    good = solution(SolveStatus.ITERATION_LIMIT, plan())
    assert _continuable(good)
    assert _continuable(dataclasses.replace(good, status=SolveStatus.TIME_LIMIT))
    assert not _continuable(dataclasses.replace(good, status=SolveStatus.OPTIMAL))
    assert not _continuable(dataclasses.replace(good, trajectory=None))
    assert not _continuable(dataclasses.replace(good, lam_x=None))
    assert not _continuable(dataclasses.replace(good, lam_g=np.array([math.nan])))
    assert not _continuable(dataclasses.replace(good, primal=np.array([math.inf])))


# ---- survivors of `make mutate` (controller group), each killed by its outcome


def test_a_fallback_report_is_stamped_with_its_cycle_time() -> None:
    ctrl = ctrl_with([failed()])
    assert ctrl.cycle(1.25, np.zeros(12)).time_s == 1.25


def test_a_path_with_more_times_than_states_is_refused() -> None:
    with pytest.raises(ValueError):
        ctrl_with([]).observe_path(np.array([0.0, 0.1, 0.2]), np.zeros((2, 12)))


def test_any_windows_covers_every_mission_length_and_prepare_any_builds_them_warm_and_cold() -> None:
    ctrl = ctrl_with([], None)
    expected = [(k, "rest") for k in range(1, 7)] + [(6, "position")]
    assert ctrl.any_windows() == expected
    assert ctrl.prepare_any() == 2 * len(expected)
    built = {(s.n_phases, s.terminal, s.warm_start) for s in ctrl.backend.built}
    assert built == {(k, t, warm) for k, t in expected for warm in (True, False)}
    assert ctrl.prepare_any() == 0
    assert ctrl_with([], None, lookahead_phases=2).any_windows() == [
        (1, "rest"),
        (2, "rest"),
        (2, "position"),
    ]


def real_ocp(k: int) -> object:
    from vhmpc_ros.core.ocp import WaypointOcp

    return WaypointOcp(CFG.vehicle, CFG.limits, OcpSettings.from_mpc(CFG.mpc, k))


def seeded(ctrl: VhMpc, traj: Trajectory, first_target: int = 0) -> None:
    from vhmpc_ros.core.controller import Seed

    ctrl._seed = Seed(traj, first_target, (np.zeros(1), np.zeros(1)), None)


def moving_plan(k: int) -> Trajectory:
    """A plan along MISSION's targets: phase p ends at target p (states only; zero controls)."""
    tau = np.linspace(0.0, 1.0, N + 1)
    targets = np.vstack([np.zeros(3), MISSION.targets()])
    states = np.zeros((k, N + 1, 12))
    for p in range(k):
        states[p, :, 0:3] = targets[p] + tau[:, None] * (targets[p + 1] - targets[p])
    return Trajectory(0.0, np.full(k, 1.0), states, np.zeros((k, N + 1, 4)))


def test_a_short_window_extends_the_last_plan_with_a_straight_line_to_the_new_target() -> None:
    ctrl = VhMpc(cfg(solve_budget_s=0.0, lookahead_phases=2), MISSION)
    ctrl.active = 1  # waypoint 0 passed: the window is now waypoint 1 and the final point
    plan2 = moving_plan(2)
    ocp = real_ocp(2)
    out = ctrl._extended_plan(ocp, plan2, 1, 2)
    assert out.n_phases == 3 and out.t0_s == plan2.t0_s
    np.testing.assert_array_equal(out.states[:2], plan2.states)
    np.testing.assert_array_equal(out.durations_s[:2], plan2.durations_s)
    np.testing.assert_array_equal(out.states[2, 0], plan2.states[1, -1])  # joined where the plan ended
    np.testing.assert_array_equal(out.states[2, -1], MISSION.final_state())  # on to the final state
    d = np.linalg.norm(MISSION.final_position_m - MISSION.waypoints_m[1])
    assert out.durations_s[2] == pytest.approx(np.clip(2 * np.sqrt(d / 4.0), 0.5, 30.0))
    seeded(ctrl, plan2)
    guess = ctrl._guess(0.0, ocp, plan2.states[1, 0])
    assert guess.n_phases == 2  # the seed's phase 1 (j = active - first target), then the straight line
    np.testing.assert_allclose(guess.states[0, -1], plan2.states[1, -1], atol=1e-12)
    np.testing.assert_allclose(guess.states[1, -1], MISSION.final_state(), atol=1e-12)


def test_no_guess_from_a_seed_that_ends_before_the_active_target() -> None:
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION)
    seeded(ctrl, moving_plan(1))
    ctrl.active = 1
    assert ctrl._guess(0.0, real_ocp(2), np.zeros(12)) is None


def test_a_waypoint_not_reached_at_its_knot_time_keeps_a_short_phase() -> None:
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, profile=REFERENCE_PROFILE)  # no smoothing of node 0
    plan3 = moving_plan(3)
    seeded(ctrl, plan3)
    guess = ctrl._guess(1.5, real_ocp(3), np.zeros(12))  # half a second past the first knot
    assert guess.t0_s == 1.5
    assert guess.durations_s[0] == pytest.approx(0.5 * CFG.mpc.cycle_period_s)
    np.testing.assert_allclose(guess.states[0, -1], plan3.states[0, -1], atol=1e-9)  # still ends there
    np.testing.assert_array_equal(guess.durations_s[1:], plan3.durations_s[1:])


def tilted_plan(phi_rad: float, k: int = 3, t0_s: float = 0.0, psi_rad: float = 0.0) -> Trajectory:
    traj = plan(t0_s, k)
    traj.states[..., 6] = phi_rad
    traj.states[..., 8] = psi_rad
    return traj


def test_the_tilt_excess_is_judged_on_roll_and_pitch_over_the_horizon() -> None:
    from vhmpc_ros.core.controller import plan_tilt_excess_rad

    x0 = np.zeros(12)
    assert plan_tilt_excess_rad(tilted_plan(0.3), x0, 0.5, 0.3) == pytest.approx(-0.2)
    pitched = plan(0.0, 3)
    pitched.states[..., 7] = -0.7
    assert plan_tilt_excess_rad(pitched, x0, 0.5, 0.3) == pytest.approx(0.2)
    assert plan_tilt_excess_rad(tilted_plan(0.0, psi_rad=2.0), x0, 0.5, 0.3) == pytest.approx(
        -0.5
    )  # yaw free
    late = plan(0.0, 3)
    late.states[2, :, 6] = 1.0  # tilted only in the last phase, 2 s on: outside the judged 0.3 s
    assert plan_tilt_excess_rad(late, x0, 0.5, 0.3) == pytest.approx(-0.5)
    start = np.zeros(12)
    start[6] = 0.9  # a tilted start widens the box for recover_s only
    assert plan_tilt_excess_rad(tilted_plan(0.6), start, 0.5, 0.3, recover_s=0.1) == pytest.approx(0.1)
    assert plan_tilt_excess_rad(tilted_plan(0.6), start, 0.5, 0.05, recover_s=0.1) == pytest.approx(-0.3)


class TiltBackend(ScriptedBackend):
    takes_tilt_bound = True


def test_a_plan_leaving_the_tilt_box_is_re_solved_with_a_tighter_node_bound() -> None:
    bound = CFG.limits.tilt_max_rad
    # 0.3 rad past the box, then 0.2, then 0.1: two re-solves, each from the plan just found
    script = [
        lambda t0, k, e=e: solution(SolveStatus.OPTIMAL, tilted_plan(bound + e, k, t0))
        for e in (0.3, 0.2, 0.1)
    ]
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(script))
    report = ctrl.cycle(0.0, np.zeros(12))
    assert report.source is CommandSource.SOLVED and ctrl.tilt_resolves == 2
    calls = ctrl.solver(3, "rest", warm=False).calls
    assert [c["tilt"] for c in calls] == [None, pytest.approx(bound - 0.3), pytest.approx(bound - 0.3 - 0.2)]
    assert all(np.array_equal(c["final"], MISSION.final_state()) for c in calls)
    assert np.max(np.abs(ctrl.plan.states[..., 6])) == pytest.approx(bound + 0.1)  # the best one is flown
    inside = [lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(bound - 0.1, k, t0))]
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(inside))
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves == 0
    untilted = ctrl_with([lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(bound + 0.3, k, t0))])
    untilted.cycle(0.0, np.zeros(12))
    assert untilted.tilt_resolves == 0  # a backend without the bound is not re-solved


def test_a_slow_link_tightens_the_node_tilt_bound_by_the_round_trip_at_the_attitude_rate() -> None:
    limit = CFG.limits.tilt_max_rad
    rate = CFG.mpc.delay_tilt_rate_radps
    inside = [lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(0.5 * limit, k, t0))] * 3
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(inside))
    ctrl.set_link_delay(0.03)  # up to 30 ms: the bound as it is
    assert ctrl.tilt_limit_rad() == limit
    ctrl.set_link_delay(0.1)
    assert ctrl.tilt_limit_rad() == pytest.approx(limit - 2 * rate * 0.07)  # 0.85 rad
    ctrl.cycle(0.0, np.zeros(12))
    ctrl.set_link_delay(5.0)  # never below half the limit
    assert ctrl.tilt_limit_rad() == pytest.approx(0.5 * limit)
    ctrl.set_link_delay(float("nan"))  # no estimate: none
    assert ctrl.tilt_limit_rad() == limit
    calls = ctrl.solver(3, "rest", warm=False).calls
    assert [c["tilt"] for c in calls] == [pytest.approx(limit - 2 * rate * 0.07)]
    # The plan is judged against the tightened box: 0.95 rad at the nodes is past 0.85, so re-solved.
    past = [lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(0.95, k, t0))] * 3
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(past))
    ctrl.set_link_delay(0.1)
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves >= 1


def test_without_cold_first_only_a_solve_is_cold_until_there_is_a_seed_and_after_a_new_mission() -> None:
    ctrl = ctrl_with([solved(), solved(), failed(), solved()], profile=REFERENCE_PROFILE)
    assert ctrl.mission is not None and ctrl_with([], None).mission is None
    assert ctrl.cycle(0.0, np.zeros(12)).cold
    assert not ctrl.cycle(0.1, np.zeros(12)).cold
    ctrl.set_mission(Mission(np.zeros((0, 3)), np.ones(3)))
    report = ctrl.cycle(0.2, np.zeros(12))
    assert report.cold and report.iterations == 7  # a failed solve reports its iterations too
    assert ctrl.cycle(0.3, np.zeros(12)).cold  # no seed after a failure without warm_after_failure


def test_the_tilted_start_is_forgiven_for_one_cycle_and_re_solves_start_from_the_plan() -> None:
    bound = CFG.limits.tilt_max_rad
    x0 = np.zeros(12)
    x0[6] = bound + 0.1

    def ramp(t0, k):  # from the start's tilt back inside the box within the first 0.1 s phase
        traj = plan(t0, k)
        traj.durations_s[0] = CFG.mpc.cycle_period_s
        tau = traj.tau
        traj.states[0, :, 6] = bound + 0.09 - (0.29) * 0.5 * (tau + 1.0)
        traj.states[1:, :, 6] = bound - 0.2
        return solution(SolveStatus.OPTIMAL, traj)

    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend([ramp]))
    ctrl.cycle(0.0, x0)
    assert ctrl.tilt_resolves == 0
    script = [lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(bound + 0.3, k, t0)), solved()]
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(script))
    ctrl.cycle(0.0, np.zeros(12))
    first, retry = ctrl.solver(3, "rest", warm=False).calls
    assert first["guess"] is None and np.max(retry["guess"].states[..., 6]) == pytest.approx(bound + 0.3)


# ---- survivors of the whole controller group (all 1197 mutants), each killed by its outcome


def test_a_second_solve_may_start_with_exactly_the_minimum_left(monkeypatch: pytest.MonkeyPatch) -> None:
    from vhmpc_ros.core import controller

    monkeypatch.setattr(controller.time, "perf_counter", lambda: 0.0)
    assert controller._time_left(None)
    assert controller._time_left(controller.RESOLVE_MIN_S)  # exactly the minimum left: it runs
    assert not controller._time_left(math.nextafter(controller.RESOLVE_MIN_S, 0.0))


def test_prepare_any_covers_every_window_of_every_mission_with_a_long_look_ahead() -> None:
    """A look-ahead longer than the sliding window: no mission may need an NLP built in flight."""
    ctrl = ctrl_with([], None, lookahead_phases=8)
    anywhere = set(ctrl.any_windows())
    for n in range(1, 13):
        targets = Mission(np.array([[float(i), 0.0, 1.0] for i in range(1, n)]).reshape(-1, 3), np.ones(3))
        ctrl.set_mission(targets)
        assert set(ctrl.windows()) <= anywhere, n
    assert (8, "position") in anywhere and (8, "rest") in anywhere


def test_a_long_window_extends_its_guess_from_where_the_last_plan_ended() -> None:
    """Four targets, look-ahead 3: after the first passage the new last phase joins the old plan's end."""
    four = Mission(np.array([[1.0, 0.0, 1.0], [2.0, 0.0, 1.0], [3.0, 0.0, 1.0]]), np.array([4.0, 0.0, 1.0]))
    ctrl = VhMpc(cfg(solve_budget_s=0.0, lookahead_phases=3), four)
    tau = np.linspace(0.0, 1.0, N + 1)
    targets = np.vstack([np.zeros(3), four.targets()])
    states = np.zeros((3, N + 1, 12))
    for p in range(3):  # phase p from target p - 1 to target p
        states[p, :, 0:3] = targets[p] + tau[:, None] * (targets[p + 1] - targets[p])
    plan3 = Trajectory(0.0, np.ones(3), states, np.zeros((3, N + 1, 4)))
    ctrl.active = 1
    out = ctrl._extended_plan(real_ocp(3), plan3, 1, 3)
    assert out.n_phases == 4
    np.testing.assert_array_equal(out.states[3, 0], plan3.states[2, -1])  # at target 2, not target 1
    np.testing.assert_array_equal(out.states[3, -1], four.final_state())


def test_a_failure_after_a_restart_does_not_bring_back_the_forgotten_plan() -> None:
    ctrl = ctrl_with([solved(), failed(), solved()])
    x = np.zeros(12)
    ctrl.cycle(0.0, x)
    ctrl.restart()
    assert ctrl.cycle(0.1, x).source is CommandSource.PREVIOUS_PLAN  # the plan in use still flies
    assert ctrl.solves_cold  # but it is no warm start any more
    report = ctrl.cycle(0.2, x)
    assert report.source is CommandSource.SOLVED and ctrl.plan.t0_s == 0.2


def test_a_restart_solves_with_the_cold_nlp_already_built() -> None:
    ctrl = ctrl_with([solved(), solved(), solved()])
    ctrl.prepare()
    built = len(ctrl.backend.built)
    x = np.zeros(12)
    ctrl.cycle(0.0, x)
    ctrl.cycle(0.1, x)
    ctrl.restart()
    assert ctrl.cycle(0.2, x).cold
    assert len(ctrl.backend.built) == built  # nothing built in flight
    assert len(ctrl.solver(3, "rest", warm=False).calls) == 2  # the first solve and the restart


def test_the_brake_never_shows_the_lqr_more_than_the_capped_speed_error() -> None:
    """Braking from 10 m/s commands what braking from 2 m/s (the cap) does in the same direction.

    The attitude, rolled and pitched 0.4 rad into the braking, keeps the torques inside the
    box (0.075 and 0.039 N m at 2 m/s), so a larger velocity error would show in the command.
    """
    law = ctrl_with([], None).command_law()
    fast, capped, still = np.zeros(12), np.zeros(12), np.zeros(12)
    fast[3:6] = [6.0, 8.0, 0.0]  # 10 m/s
    capped[3:6] = [1.2, 1.6, 0.0]  # 2 m/s, the cap
    for x in (fast, capped, still):
        x[2], x[6], x[7] = 5.0, 0.4, -0.4
    u_fast, u_capped = law.command(0.0, fast), law.command(0.0, capped)
    _, upper = CFG.limits.input_bounds()
    assert np.all(np.abs(u_capped[1:3]) < 0.5 * upper[1:3])  # inside the box: nothing clipped
    np.testing.assert_allclose(u_fast, u_capped, atol=1e-9)
    assert np.max(np.abs(u_capped - law.command(0.0, still))) > 0.01  # the velocity error does act
    half = capped.copy()
    half[3:6] *= 0.5  # below the cap the whole velocity is the error
    ref = brake_state(half)
    np.testing.assert_allclose(law.command(0.0, half), law.hover_feedback.command(law.hover_u, ref, half))


def test_the_brake_holds_the_heading_it_has() -> None:
    """At rest at heading 0.3 rad the brake asks for hover thrust and no torque: it does not turn."""
    law = ctrl_with([], None).command_law()
    x = np.zeros(12)
    x[0:3] = [1.0, 2.0, 3.0]
    x[8] = 0.3
    np.testing.assert_allclose(law.command(0.0, x), hover_input(CFG.vehicle), atol=1e-12)


def small_ocp(k: int) -> object:
    from vhmpc_ros.core.ocp import WaypointOcp

    return WaypointOcp(CFG.vehicle, CFG.limits, OcpSettings(n_phases=k, nodes_per_phase=3))


def test_multipliers_move_to_another_nlp_by_the_targets_passed_since() -> None:
    """Cold NLP to warm NLP with no passage: as they are; after passages: the phases still ahead."""
    from vhmpc_ros.core.controller import Seed

    source, dest = small_ocp(3), small_ocp(3)
    rng = np.random.default_rng(3)
    lam_g, lam_x = rng.normal(size=source._n_g), rng.normal(size=source.n_vars)
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION)
    ctrl._seed = Seed(plan(), 0, (lam_g, lam_x), source)
    g, x = ctrl._warm_multipliers(dest)  # no target passed since the seed (j = 0)
    np.testing.assert_array_equal(g, lam_g)
    np.testing.assert_array_equal(x, lam_x)
    ctrl._seed = Seed(plan(), 1, (lam_g, lam_x), source)
    ctrl.active = 2  # one passed since the seed's first target
    g, _ = ctrl._warm_multipliers(dest)
    rows, out = source._phase_rows(lam_g), dest._phase_rows(g)
    np.testing.assert_array_equal(out[0], rows[1])
    np.testing.assert_array_equal(out[2], np.zeros_like(rows[2]))
    ctrl.active = 0  # a seed from a later target than the active one: none
    assert ctrl._warm_multipliers(dest) is None
    fixed = VhMpc(cfg(solve_budget_s=0.0, horizon_mode="fixed"), MISSION)
    one_a, one_b = small_ocp(1), small_ocp(1)
    lam_g1, lam_x1 = rng.normal(size=one_a._n_g), rng.normal(size=one_a.n_vars)
    fixed._seed = Seed(plan(k=1), 0, (lam_g1, lam_x1), one_a)
    fixed.active = 1  # fixed horizon: the one phase carries over whatever was passed
    g, x = fixed._warm_multipliers(one_b)
    np.testing.assert_array_equal(g, lam_g1)
    np.testing.assert_array_equal(x, lam_x1)


def test_a_fallback_reports_the_target_it_heads_for_and_no_phases() -> None:
    ctrl = ctrl_with([failed()])
    x = np.zeros(12)
    x[0:3] = [3.0, 0.0, 2.0]  # at waypoint 0
    ctrl.observe(0.0, x)
    report = ctrl.cycle(0.5, x)
    assert (report.active_waypoint, report.n_phases, report.fallback) == (1, 0, True)
    x[0] = math.nan
    assert not ctrl.cycle(0.6, x).cold  # no solve ran: not a cold solve


def test_abandoning_the_plan_brakes_and_a_failure_then_does_not_fly_it() -> None:
    ctrl = ctrl_with([solved(), failed()])
    ctrl.cycle(0.0, np.zeros(12))
    ctrl.abandon_plan()
    law = ctrl.command_law()
    assert not law.tracking and law.source is CommandSource.HOVER and ctrl.solves_cold
    report = ctrl.cycle(0.1, np.zeros(12))  # the plan would still be young: it is gone
    assert report.source is CommandSource.HOVER and ctrl.plan is None


def test_a_waypoint_flown_by_before_the_previous_one_is_not_counted_as_passed() -> None:
    """In order: after the passage of waypoint 0 only the rest of the segment can pass waypoint 1."""
    out_and_back = Mission(np.array([[3.0, 0.0, 2.0], [1.0, 0.4, 2.0]]), np.array([0.0, 3.0, 2.0]))
    ctrl = ctrl_with([], out_and_back)
    x = np.zeros(12)
    x[2] = 2.0
    ctrl.observe(0.0, x)
    x = x.copy()
    x[0] = 4.0  # by waypoint 1 at 0.4 m, then through waypoint 0
    ctrl.observe(1.0, x)
    assert ctrl.records[0].passed and not ctrl.records[1].passed and ctrl.active == 1


def test_three_waypoints_passed_in_one_segment_are_stamped_in_turn() -> None:
    row = Mission(np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]]), np.array([9.0, 0.0, 0.0]))
    ctrl = ctrl_with([], row)
    x = np.zeros(12)
    ctrl.observe(0.0, x)
    x = x.copy()
    x[0] = 4.0
    ctrl.observe(1.0, x)
    assert [r.time_s for r in ctrl.records[:3]] == pytest.approx([0.25, 0.5, 0.75])
    assert ctrl.active == 3


@pytest.mark.parametrize(
    "velocity, attitude, captured",
    [((0.51, 0.0, 0.0), (0.0, 0.0), False), ((0.0, 0.0, 0.0), (0.6, 0.6), True)],
)
def test_capture_reads_the_speed_along_every_axis_and_not_the_attitude(velocity, attitude, captured) -> None:
    ctrl = ctrl_with([], Mission(np.zeros((0, 3)), np.array([1.0, 1.0, 1.0])))
    x = np.zeros(12)
    x[0:3] = [1.0, 1.0, 1.0]
    x[3:6] = velocity
    x[6:8] = attitude
    ctrl.observe(2.0, x)
    assert ctrl.done is captured and ctrl.records[0].passed is captured


def test_the_tilt_excess_is_judged_between_the_ends_and_from_the_plan_start() -> None:
    from vhmpc_ros.core.controller import plan_tilt_excess_rad

    bump = plan(0.0, 1)
    tau = bump.tau
    bump.states[0, :, 6] = 1.0 - tau**2  # level at both ends, 1 rad in the middle
    assert plan_tilt_excess_rad(bump, np.zeros(12), 0.5, 1.0) == pytest.approx(0.5, abs=1e-3)
    start = np.zeros(12)
    start[6] = 0.9
    tilted = tilted_plan(0.6, k=1)
    # no recover_s given: a tilted start is not forgiven
    assert plan_tilt_excess_rad(tilted, start, 0.5, 0.3) == pytest.approx(0.1)
    # a plan shorter than recover_s, later in time: judged against the start's tilt to its end
    short = Trajectory(5.0, np.array([0.05]), tilted.states, tilted.controls)
    assert plan_tilt_excess_rad(short, start, 0.5, 1.0, recover_s=0.1) == pytest.approx(-0.3)


def test_the_tilt_box_is_judged_on_the_start_tilt_not_its_heading_and_until_recover_s_ends() -> None:
    from vhmpc_ros.core.controller import plan_tilt_excess_rad

    yawed = np.zeros(12)
    yawed[8] = 2.0  # a heading of 2 rad is no tilt: the start box stays 0.5
    assert plan_tilt_excess_rad(tilted_plan(0.6), yawed, 0.5, 0.05, recover_s=0.1) == pytest.approx(0.1)
    start = np.zeros(12)
    start[6] = 0.9
    # judged up to exactly recover_s: at its end the plan must be inside the bound itself
    assert plan_tilt_excess_rad(tilted_plan(0.6), start, 0.5, 0.1, recover_s=0.1) == pytest.approx(0.1)


class DeadlineTiltBackend(TiltBackend):
    takes_deadline = True


def kept(store: list, traj_of) -> object:
    """A scripted solve that also keeps the solution it returns (to check what a re-solve is given)."""

    def solve(t0, k):
        store.append(solution(SolveStatus.OPTIMAL, traj_of(t0, k)))
        return store[-1]

    return solve


def test_in_flight_a_tilt_re_solve_on_the_warm_nlp_gets_the_cycle_and_its_deadline(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """After a passage the window's cold NLP is not built: the warm one re-solves from the plan found."""
    from vhmpc_ros.core import controller

    monkeypatch.setattr(controller.time, "perf_counter", lambda: 0.0)  # a cycle that takes no time
    bound = CFG.limits.tilt_max_rad
    found: list = []
    script = [
        solved(),
        kept(found, lambda t0, k: tilted_plan(bound + 0.3, k, t0)),
        kept(found, lambda t0, k: tilted_plan(bound + 0.02, k, t0)),
    ]
    ctrl = VhMpc(cfg(solve_budget_s=0.03), MISSION, backend=DeadlineTiltBackend(script))
    x = np.zeros(12)
    x[0:3] = [3.0, 0.0, 2.0]
    ctrl.cycle(0.0, np.zeros(12))
    ctrl.observe(0.4, x)  # waypoint 0 passed: the window is now (2, "rest")
    report = ctrl.cycle(0.5, x)
    assert (2, "rest", False) not in {(s.n_phases, s.terminal, s.warm_start) for s in ctrl.backend.built}
    first, retry = ctrl.solver(2, "rest", warm=True).calls
    np.testing.assert_array_equal(retry["x0"], x)
    np.testing.assert_array_equal(retry["interior"], [[3.0, 3.0, 2.0]])
    np.testing.assert_array_equal(retry["final"], MISSION.final_state())
    assert retry["gamma"] == CFG.mpc.gamma and retry["t0_s"] == 0.5
    assert retry["tilt"] == pytest.approx(bound - 0.3)
    assert retry["guess"] is found[0].trajectory
    assert retry["multipliers"][0] is found[0].lam_g and retry["multipliers"][1] is found[0].lam_x
    assert retry["deadline_s"] == pytest.approx(0.03 - BUDGET_MARGIN_S) and first["deadline_s"] is None
    assert report.source is CommandSource.SOLVED and ctrl.plan is found[1].trajectory
    assert ctrl.plan.t0_s == 0.5 and ctrl.tilt_resolves == 1


def test_a_warm_plan_leaving_the_tilt_box_is_re_solved_by_the_cold_nlp_when_it_is_built() -> None:
    bound = CFG.limits.tilt_max_rad
    script = [
        solved(),
        lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(bound + 0.3, k, t0)),
        lambda t0, k: solution(SolveStatus.OPTIMAL, tilted_plan(bound, k, t0)),
    ]
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(script))
    ctrl.cycle(0.0, np.zeros(12))
    ctrl.cycle(0.1, np.zeros(12))
    cold, warm = ctrl.solver(3, "rest", warm=False), ctrl.solver(3, "rest", warm=True)
    assert len(warm.calls) == 1 and len(cold.calls) == 2  # the re-solve ran on the cold NLP
    retry = cold.calls[1]
    assert retry["t0_s"] == 0.1 and retry["gamma"] == CFG.mpc.gamma
    assert retry["tilt"] == pytest.approx(bound - 0.3) and ctrl.plan.t0_s == 0.1


def tilt_ctrl(*excesses: float | None, **kw) -> VhMpc:
    """A controller whose solves return plans this far past the tilt bound (None: a failed solve)."""
    bound = CFG.limits.tilt_max_rad
    script = [
        failed()
        if e is None
        else (lambda t0, k, e=e: solution(SolveStatus.OPTIMAL, tilted_plan(bound + e, k, t0)))
        for e in excesses
    ]
    return VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend(script), **kw)


def test_tilt_re_solves_stop_at_the_tolerance_floor_the_bound_and_keep_the_flatter_plan() -> None:
    bound = CFG.limits.tilt_max_rad
    # Exactly the tolerance past the bound: no re-solve. With a 0.05 rad bound the plan's 0.1 rad
    # at node 0 (where it is exact; it falls off after) is 0.05 past it in floating point too.
    narrow = dataclasses.replace(
        cfg(solve_budget_s=0.0), limits=dataclasses.replace(CFG.limits, tilt_max_rad=0.05)
    )

    def at_the_tolerance(t0, k):
        traj = plan(t0, k)
        traj.states[0, :, 6] = 0.1 - 0.02 * (traj.tau + 1.0)
        return solution(SolveStatus.OPTIMAL, traj)

    assert 0.1 - 0.05 == TILT_EXCESS_TOL_RAD
    ctrl = VhMpc(narrow, MISSION, backend=TiltBackend([at_the_tolerance]))
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves == 0
    ctrl = tilt_ctrl(0.9, 0.0)  # far past: the node bound is never tightened below half the limit
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.solver(3, "rest", warm=False).calls[1]["tilt"] == pytest.approx(0.5 * bound)
    ctrl = tilt_ctrl(0.3, None)  # the re-solve fails: the plan found is flown
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
    assert ctrl.tilt_resolves == 1 and np.max(ctrl.plan.states[..., 6]) == pytest.approx(bound + 0.3)
    ctrl = tilt_ctrl(0.3, 0.3)  # no flatter: the first is kept and the re-solves stop
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves == 1 and len(ctrl.solver(3, "rest", warm=False).calls) == 2


def test_only_the_first_cycles_of_a_plan_are_judged_for_tilt() -> None:
    late = plan(0.0, 3)
    late.states[1:, :, 6] = CFG.limits.tilt_max_rad + 0.3  # from 1 s on: past the judged 0.3 s
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TiltBackend([lambda t0, k: solution(
        SolveStatus.OPTIMAL, late)]))  # fmt: skip
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves == 0


def test_a_cold_solve_with_no_cold_budget_is_re_solved_without_a_deadline(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from vhmpc_ros.core import controller

    monkeypatch.setattr(controller.time, "perf_counter", lambda: 0.0)
    bound = CFG.limits.tilt_max_rad
    script = [
        lambda t0, k, e=e: solution(SolveStatus.OPTIMAL, tilted_plan(bound + e, k, t0)) for e in (0.3, 0.0)
    ]
    unbudgeted_cold = dataclasses.replace(FAST_PROFILE, cold_budget_fraction=0.0)
    ctrl = VhMpc(
        cfg(solve_budget_s=0.03), MISSION, profile=unbudgeted_cold, backend=DeadlineTiltBackend(script)
    )
    assert ctrl.cycle(0.0, np.zeros(12)).cold
    assert ctrl.tilt_resolves == 1 and ctrl.solver(3, "rest", warm=False).calls[1]["deadline_s"] is None


def test_the_guess_of_a_fixed_length_horizon_keeps_its_one_phase_across_a_passage() -> None:
    fixed = VhMpc(cfg(solve_budget_s=0.0, horizon_mode="fixed"), MISSION, profile=REFERENCE_PROFILE)
    seeded(fixed, moving_plan(1))
    fixed.active = 1  # the seed headed for waypoint 0, now passed
    guess = fixed._guess(0.0, real_ocp(1), np.zeros(12))
    assert guess is not None
    np.testing.assert_array_equal(guess.durations_s, [CFG.mpc.fixed_horizon_s])
    np.testing.assert_allclose(guess.states[0, -1], moving_plan(1).states[0, -1], atol=1e-12)
    ahead = VhMpc(cfg(solve_budget_s=0.0), MISSION, profile=REFERENCE_PROFILE)
    seeded(ahead, moving_plan(3), first_target=1)  # its phase 1 heads for target 2
    ahead.active = 2
    guess = ahead._guess(0.0, real_ocp(1), np.zeros(12))
    np.testing.assert_allclose(guess.states[0, -1], moving_plan(3).states[1, -1], atol=1e-12)


def test_after_passages_only_the_windows_still_ahead_are_prepared() -> None:
    many = Mission(np.array([[float(i), 0.0, 1.0] for i in range(1, 9)]), np.array([9.0, 0.0, 1.0]))
    ctrl = ctrl_with([], many)
    ctrl.active = 3  # six targets left: no sliding window any more
    assert ctrl.windows() == [(6, "rest"), (5, "rest"), (4, "rest"), (3, "rest"), (2, "rest"), (1, "rest")]


def test_a_cycle_with_nothing_to_solve_reports_no_solve_and_no_plan() -> None:
    from vhmpc_ros.core.controller import CycleReport

    ctrl = ctrl_with([], Mission(np.zeros((0, 3)), np.array([1.0, 1.0, 1.0])))
    x = np.zeros(12)
    x[0:3] = 1.0
    ctrl.observe(3.0, x)  # captured
    held = CycleReport(4.0, None, CommandSource.REGULATOR, 0.0, 0, 0.0, 0.0, 0, 0, False, "captured")
    assert ctrl.cycle(4.0, x) == held
    x[3] = math.nan
    report = ctrl_with([solved()]).cycle(5.0, x)
    assert (report.time_s, report.solve_time_s, report.iterations, report.status) == (5.0, 0.0, 0, None)


def test_a_limited_iterate_exactly_at_the_early_stop_violation_replaces_a_young_plan() -> None:
    limit = FAST_PROFILE.early_stop_violation
    ctrl = ctrl_with([solved(), solved(SolveStatus.ITERATION_LIMIT, violation=limit)])
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.cycle(0.1, np.zeros(12)).source is CommandSource.SOLVED


class WarmScriptedOcp(ScriptedOcp):
    def carry_multipliers(self, source, lam_g, lam_x, first_phase):
        return lam_g, lam_x  # the scripted windows all have the same shape


class WarmScriptedBackend(ScriptedBackend):
    uses_warm_start = True

    def build(self, cfg_, settings):
        self.built.append(settings)
        return WarmScriptedOcp(settings, self.script)


def test_a_warm_solve_gets_the_last_plan_and_its_multipliers() -> None:
    kept_solutions: list = []
    ctrl = ctrl_with([kept(kept_solutions, plan) for _ in range(3)])
    ctrl.backend = WarmScriptedBackend(ctrl.backend.script)
    for t_s in (0.0, 0.1, 0.2):
        ctrl.cycle(t_s, np.zeros(12))
    third = ctrl.solver(3, "rest", warm=True).calls[-1]  # the second warm solve, on the same NLP
    assert third["guess"] is not None and third["guess"].t0_s == 0.2
    lam_g, lam_x = third["multipliers"]
    assert lam_g is kept_solutions[1].lam_g and lam_x is kept_solutions[1].lam_x


def test_an_idle_controller_has_no_plan_and_reports_from_the_first_target() -> None:
    idle = ctrl_with([], None)
    law = idle.command_law()
    assert law.plan is None and law.source is CommandSource.NONE and idle.plan is None
    assert idle.solves_cold and idle.capture_time_s is None
    assert idle.cycle(0.0, np.zeros(12)).active_waypoint == 0


def test_without_tracking_feedback_the_plan_is_flown_open_loop() -> None:
    ctrl = ctrl_with([solved()], tracking_feedback=False)
    assert ctrl.feedback is None
    ctrl.cycle(0.0, np.zeros(12))
    x_off = np.zeros(12)
    x_off[0] = 1.0  # 1 m off the plan: no correction
    np.testing.assert_allclose(ctrl.command(0.5, x_off), [5.0, 0.0, 0.0, 0.0])


def test_windows_end_at_their_own_last_target_short_of_the_mission_end() -> None:
    many = Mission(np.array([[float(i), 0.0, 1.0] for i in range(1, 9)]), np.array([9.0, 0.0, 1.0]))
    _, final = ctrl_with([], many)._targets(3, "position")
    assert final[0:3].tolist() == [3.0, 0.0, 1.0]
    fixed = ctrl_with([], MISSION, horizon_mode="fixed")  # one phase at rest at each target in turn
    _, final = fixed._targets(1, "rest")
    assert final[0:3].tolist() == [3.0, 0.0, 2.0] and not final[3:8].any() and final[8] == 0.5
    assert ctrl_with([], many, lookahead_phases=1)._window() == (1, "position")
    ints = ctrl_with([], Mission(np.array([[3, 0, 2]]), np.array([0, 3, 2])))
    assert ints.active_target.dtype == np.float64  # integer targets are kept as float positions


class FakeClock:
    """time.perf_counter for the controller: moves only when told (a scripted solve's duration)."""

    def __init__(self, start_s: float = 10.0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s


class TimedDeadlineBackend(DeadlineTiltBackend):
    uses_warm_start = True

    def __init__(self, script: list, clock: FakeClock, solve_s: float) -> None:
        super().__init__(script)
        self.clock, self.solve_s = clock, solve_s

    def build(self, cfg_, settings):
        self.built.append(settings)
        ocp = WarmScriptedOcp(settings, self.script)
        solve = ocp.solve

        def timed(*args, **kw):
            self.clock.now_s += self.solve_s
            return solve(*args, **kw)

        ocp.solve = timed
        return ocp


def passage_ctrl(script: list, monkeypatch: pytest.MonkeyPatch, solve_s: float = 0.0) -> tuple:
    """A controller past waypoint 0 after one solved cycle, with the cold NLP of the new window built."""
    from vhmpc_ros.core import controller

    clock = FakeClock()
    monkeypatch.setattr(controller.time, "perf_counter", clock)
    ctrl = VhMpc(cfg(solve_budget_s=0.03), MISSION, backend=TimedDeadlineBackend(script, clock, solve_s))
    ctrl.solver(2, "rest", warm=False)
    ctrl.cycle(0.0, np.zeros(12))
    x = np.zeros(12)
    x[0:3] = [3.0, 0.0, 2.0]
    ctrl.observe(0.4, x)
    return ctrl, x


def test_after_a_passage_a_failed_warm_solve_is_retried_by_the_cold_nlp_in_the_cycle_budget(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ctrl, x = passage_ctrl([solved(), failed(), solved()], monkeypatch)
    ctrl.set_link_delay(0.1)
    report = ctrl.cycle(0.5, x)
    (warm,) = ctrl.solver(2, "rest", warm=True).calls
    (retry,) = ctrl.solver(2, "rest", warm=False).calls
    np.testing.assert_array_equal(retry["x0"], x)
    np.testing.assert_array_equal(retry["interior"], [[3.0, 3.0, 2.0]])
    np.testing.assert_array_equal(retry["final"], MISSION.final_state())
    assert retry["gamma"] == CFG.mpc.gamma and retry["t0_s"] == 0.5
    assert warm["guess"] is not None and retry["guess"] is warm["guess"]
    assert retry["tilt"] == pytest.approx(ctrl.tilt_limit_rad())
    assert retry["deadline_s"] == pytest.approx(10.0 + 0.03 - BUDGET_MARGIN_S)
    assert report.source is CommandSource.SOLVED and ctrl.plan.t0_s == 0.5


def test_the_passage_retry_needs_time_left_and_a_failed_retry_leaves_the_warm_failure(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ctrl, x = passage_ctrl([solved(), failed(), solved()], monkeypatch, solve_s=0.025)
    ctrl.cycle(0.5, x)  # the warm solve used 25 of the 26 ms: no retry
    assert ctrl.solver(2, "rest", warm=False).calls == []
    stopped = failed(SolveStatus.ITERATION_LIMIT, with_plan=True, violation=5.0)
    ctrl, x = passage_ctrl([solved(), stopped, failed()], monkeypatch)
    report = ctrl.cycle(0.5, x)
    assert len(ctrl.solver(2, "rest", warm=False).calls) == 1
    assert report.status is SolveStatus.ITERATION_LIMIT and report.source is CommandSource.PREVIOUS_PLAN


def test_a_cycle_reports_the_time_its_solves_took(monkeypatch: pytest.MonkeyPatch) -> None:
    from vhmpc_ros.core import controller

    clock = FakeClock()
    monkeypatch.setattr(controller.time, "perf_counter", clock)
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=TimedDeadlineBackend([solved()], clock, 0.25))
    assert ctrl.cycle(0.0, np.zeros(12)).solve_time_s == pytest.approx(0.25)


def test_warm_starts_after_failures_come_from_the_stopped_iterate_or_the_plan_still_flown() -> None:
    stopped = failed(SolveStatus.ITERATION_LIMIT, with_plan=True, violation=5.0)
    ctrl = ctrl_with([solved(), stopped, solved()])
    ctrl.backend = WarmScriptedBackend(ctrl.backend.script)
    ctrl.cycle(0.0, np.zeros(12))
    ctrl.cycle(0.1, np.zeros(12))  # stopped by its limit: carried on next cycle, multipliers too
    ctrl.cycle(0.2, np.zeros(12))
    calls = ctrl.solver(3, "rest", warm=True).calls
    assert calls[1]["multipliers"] is not None and calls[1]["multipliers"][0] is not None
    ctrl = ctrl_with([solved(), failed(), solved()])
    ctrl.backend = WarmScriptedBackend(ctrl.backend.script)
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.cycle(0.1, np.zeros(12)).source is CommandSource.PREVIOUS_PLAN
    assert not ctrl.solves_cold  # the plan still flown is the next warm start
    ctrl.cycle(0.2, np.zeros(12))
    assert ctrl.solver(3, "rest", warm=True).calls[1]["guess"] is not None
    ctrl = ctrl_with([solved(), failed()])
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.cycle(CFG.mpc.plan_max_age_s + 0.1, np.zeros(12)).source is CommandSource.HOVER
    assert ctrl.solves_cold  # no plan left: no warm start from it either


def test_hover_cycles_are_counted_from_the_first_warm_failure() -> None:
    n = FAST_PROFILE.cold_restart_cycles
    ctrl = ctrl_with([failed()] * (n + 2))
    colds = [ctrl.cycle(0.1 * i, np.zeros(12)).cold for i in range(n + 2)]
    assert colds == [True] + [False] * n + [True]  # the cold failure counts no hover cycle


def test_the_cold_and_warm_nlps_get_their_own_tolerances_and_limits() -> None:
    profile = dataclasses.replace(FAST_PROFILE, tol=1e-3, cold_tol=1e-7, acceptable_tol=3e-3)
    ctrl = VhMpc(cfg(solve_budget_s=0.03), MISSION, profile=profile, backend=ScriptedBackend([]))
    warm, cold = ctrl.solver(3, "rest", warm=True).settings, ctrl.solver(3, "rest", warm=False).settings
    assert (warm.tol, cold.tol) == (1e-3, 1e-7)
    assert warm.acceptable_tol == cold.acceptable_tol == 3e-3
    assert ctrl.solver(3, "rest") is ctrl.solver(3, "rest", warm=True)  # warm unless told
    no_cold_budget = dataclasses.replace(FAST_PROFILE, cold_budget_fraction=0.0)
    ctrl = VhMpc(cfg(solve_budget_s=0.03), MISSION, profile=no_cold_budget, backend=ScriptedBackend([]))
    assert ctrl.solver(3, "rest", warm=False).settings.max_wall_time_s is None  # none, not zero


class PlainOcp(ScriptedOcp):
    """A problem of a backend without deadlines: its solve takes no ``deadline_s`` (OcpProblem allows it)."""

    def solve(self, x0, interior, final, gamma, guess=None, multipliers=None, t0_s=0.0, tilt_max_rad=None):
        return super().solve(x0, interior, final, gamma, guess, multipliers, t0_s, tilt_max_rad)


class PlainBackend(ScriptedBackend):
    def build(self, cfg_, settings):
        self.built.append(settings)
        return PlainOcp(settings, self.script)


def test_a_backend_without_deadlines_gets_its_passage_retry_without_one() -> None:
    ctrl = VhMpc(cfg(solve_budget_s=0.0), MISSION, backend=PlainBackend([solved(), failed(), solved()]))
    ctrl.solver(2, "rest", warm=False)
    ctrl.cycle(0.0, np.zeros(12))
    x = np.zeros(12)
    x[0:3] = [3.0, 0.0, 2.0]
    ctrl.observe(0.4, x)
    assert ctrl.cycle(0.5, x).source is CommandSource.SOLVED
    assert len(ctrl.solver(2, "rest", warm=False).calls) == 1
