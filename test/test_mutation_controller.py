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

    def solve(self, x0, interior, final, gamma, guess=None, multipliers=None, t0_s=0.0, tilt_max_rad=None):
        self.calls.append(
            {
                "x0": x0,
                "interior": interior,
                "final": final,
                "t0_s": t0_s,
                "tilt": tilt_max_rad,
                "guess": guess,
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
