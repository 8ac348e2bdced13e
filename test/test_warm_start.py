"""Warm starts of the fast path: the decayed deviation, iterates carried across cycles, cold solves.

No timing is asserted; budgets are off (mpc.solve_budget_s = 0) and iteration
caps stand in for them, so every outcome here is deterministic.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from vhmpc_ros.core.controller import BUDGET_MARGIN_S, FAST_PROFILE, CommandSource, VhMpc
from vhmpc_ros.core.lgl import lgl_diff_matrix
from vhmpc_ros.core.model import dynamics_numpy
from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.params import Mission, load_config

MISSION = Mission(np.array([[6.0, 0.0, 2.0]]), np.array([10.0, 4.0, 2.0]))


def _config(**mpc):
    cfg = load_config()
    return dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, **{"solve_budget_s": 0.0, **mpc}))


def _controller(cfg, **profile) -> VhMpc:
    return VhMpc(cfg, MISSION, profile=dataclasses.replace(FAST_PROFILE, **profile))


def _knocked(x: np.ndarray) -> np.ndarray:
    """Return x with a gust's worth of velocity, attitude and rate error."""
    out = x.copy()
    out[3:6] += [0.8, -0.6, 0.4]
    out[6:8] += [0.08, -0.06]
    out[9:12] += [0.5, -0.4, 0.2]
    return out


def _first_phase_defect(cfg, traj) -> float:
    """Return max |D X - (T/2) f(X, U)| over the first phase: the collocation residual."""
    n = traj.nodes_per_phase
    x, u = traj.states[0], traj.controls[0]
    f = np.array([dynamics_numpy(x[i], u[i], cfg.vehicle) for i in range(n + 1)])
    return float(np.max(np.abs(lgl_diff_matrix(n) @ x - 0.5 * traj.durations_s[0] * f)))


def test_the_deviation_decays_along_the_first_phase_instead_of_jumping_at_node_0():
    cfg = _config()
    ctrl = _controller(cfg)
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
    t = 0.5
    x = _knocked(ctrl.plan.state_at(t))
    ocp = ctrl.solver(*ctrl._window(), warm=True)
    smooth = ctrl._guess(t, ocp, x)
    ctrl._profile = dataclasses.replace(ctrl.profile, smooth_guess=False)  # the same NLP, no decay
    pinned = ctrl._guess(t, ocp, x)
    # Both start at the measured state and keep the plan's knots and durations.
    np.testing.assert_array_equal(smooth.states[0, 0], x)
    np.testing.assert_array_equal(pinned.states[0, 0], x)
    np.testing.assert_array_equal(smooth.durations_s, pinned.durations_s)
    np.testing.assert_array_equal(smooth.states[1:], pinned.states[1:])
    # The LGL derivative of a jump at node 0 alone is a large residual.
    d_smooth, d_pinned = _first_phase_defect(cfg, smooth), _first_phase_defect(cfg, pinned)
    assert d_smooth < 0.25 * d_pinned, (d_smooth, d_pinned)
    # The feedback inputs that make the decay are in the guess too.
    assert not np.allclose(smooth.controls[0], pinned.controls[0])
    np.testing.assert_array_equal(smooth.controls[1:], pinned.controls[1:])


def test_solves_stopped_by_a_limit_carry_on_from_their_iterate_next_cycle():
    cfg = _config()
    outcomes = {}
    for carry in (True, False):
        ctrl = _controller(cfg, max_iter=3, carry_iterates=carry, smooth_guess=False)
        assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
        plan = ctrl.plan
        x = _knocked(plan.state_at(0.1))
        reports = [ctrl.cycle(0.1, x) for _ in range(12)]
        outcomes[carry] = reports
        assert reports[0].fallback and reports[0].source is CommandSource.PREVIOUS_PLAN
        assert not any(r.cold for r in reports)
    carried = outcomes[True]
    k = next(i for i, r in enumerate(carried) if r.source is CommandSource.SOLVED)
    assert 1 <= k <= 10
    assert all(r.source is CommandSource.PREVIOUS_PLAN for r in carried[:k])
    # From the same plan each time, three iterations never get there.
    assert all(r.source is CommandSource.PREVIOUS_PLAN for r in outcomes[False])


def test_only_the_first_solve_is_cold_until_a_long_hover_restarts_cold():
    cfg = _config(plan_max_age_s=0.2)
    ctrl = _controller(
        cfg, max_iter=1, carry_iterates=False, rescue_violation=0.0, early_stop_violation=0.0,
        cold_restart_cycles=3,
    )  # fmt: skip
    first = ctrl.cycle(0.0, np.zeros(12))
    assert first.cold and first.source is CommandSource.SOLVED
    x = _knocked(ctrl.plan.state_at(0.1))
    reports = [ctrl.cycle(0.1 * k, x) for k in range(1, 9)]
    sources = [r.source for r in reports]
    cold = [r.cold for r in reports]
    # Warm solves capped at one iteration fail: the plan, then hover; three hovers, then cold.
    assert sources[:2] == [CommandSource.PREVIOUS_PLAN] * 2
    assert sources[2:5] == [CommandSource.HOVER] * 3
    assert cold[:5] == [False] * 5 and cold[5]


def test_the_warm_budget_leaves_room_for_the_last_iteration_and_the_unpacking():
    cfg = _config(solve_budget_s=0.03)
    ctrl = _controller(cfg)
    ctrl.prepare()
    warm = ctrl.solver(*ctrl._window(), warm=True).settings
    cold = ctrl.solver(*ctrl._window(), warm=False).settings
    assert warm.max_wall_time_s == pytest.approx(0.03 - BUDGET_MARGIN_S)
    assert cold.max_wall_time_s == pytest.approx(FAST_PROFILE.cold_budget_fraction * cfg.mpc.cycle_period_s)
    off = _controller(_config())
    assert off.solver(*off._window(), warm=True).settings.max_wall_time_s is None
    assert off.solver(*off._window(), warm=False).settings.max_wall_time_s is None


def test_the_decayed_deviation_is_the_closed_loop_linearisation():
    from scipy.linalg import expm

    from vhmpc_ros.core.feedback import TrackingFeedback

    cfg = load_config()
    fb = TrackingFeedback(cfg.vehicle, cfg.limits)
    rng = np.random.default_rng(4)
    x_ref = rng.normal(size=12) * 0.3
    x_ref[8] = 0.0
    x = x_ref + rng.normal(size=12) * 0.1
    x[8] = 0.0  # at zero heading the world and yaw frames agree
    times = np.array([0.0, 0.1, 0.7, 2.0, 30.0])
    dx, du = fb.decay(x_ref, x, times)
    expected = np.array([expm(fb.closed_loop * t) @ (x - x_ref) for t in times])
    np.testing.assert_allclose(dx, expected, atol=1e-12)
    np.testing.assert_allclose(du, -expected @ fb.gain.T, atol=1e-12)
    np.testing.assert_allclose(dx[0], x - x_ref, atol=1e-15)
    assert np.max(np.abs(dx[-1])) < 1e-6  # the LQR loop is stable


def test_a_new_mission_reuses_the_built_nlps_when_the_settings_match():
    cfg = _config()
    first = _controller(cfg)
    first.prepare()
    built = first.problems
    other = Mission(np.array([[-3.0, 2.0, 1.0]]), np.array([0.0, 5.0, 3.0]))  # as many phases
    second = VhMpc(cfg, other, profile=first.profile)
    assert second.reuse_solvers(first)
    second.prepare()
    assert second.problems == built
    assert second.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED
    # Other settings, other NLPs.
    third = VhMpc(_config(nodes_per_phase=6), other)
    assert not third.reuse_solvers(first) and third.problems == ()


# ---- deadlines: what is left of a cycle's budget


def _deadline_ocp(deadline_stop: bool):
    from vhmpc_ros.core.ocp import OcpSettings, WaypointOcp

    cfg = load_config()
    settings = OcpSettings.from_mpc(cfg.mpc, 2, tol=1e-8, deadline_stop=deadline_stop)
    return WaypointOcp(cfg.vehicle, cfg.limits, settings), cfg


def test_a_solve_stops_at_its_deadline_and_is_otherwise_untouched_by_it():
    plain, cfg = _deadline_ocp(False)
    timed, _ = _deadline_ocp(True)
    args = (np.zeros(12), MISSION.waypoints_m, MISSION.final_state(), cfg.mpc.gamma)
    ref = plain.solve(*args)
    free = timed.solve(*args)  # no deadline given: the same solve as without the callback
    assert ref.status is SolveStatus.OPTIMAL and free.status is SolveStatus.OPTIMAL
    assert free.iterations == ref.iterations and np.allclose(free.primal, ref.primal, atol=1e-9)
    late = timed.solve(*args, deadline_s=time.perf_counter() - 1.0)  # already passed
    assert late.status is SolveStatus.TIME_LIMIT and late.iterations <= 1
    assert late.trajectory is not None and np.all(np.isfinite(late.primal))
    again = timed.solve(*args)  # a deadline holds for its own solve only
    assert again.status is SolveStatus.OPTIMAL and again.iterations == ref.iterations
    with pytest.raises(ValueError, match="deadline_stop"):
        plain.solve(*args, deadline_s=time.perf_counter())


def test_budgeted_nlps_take_deadlines_and_budget_free_ones_are_built_as_before():
    on = _controller(_config(solve_budget_s=0.03))
    off = _controller(_config())
    for warm in (True, False):
        assert on.solver(*on._window(), warm=warm).settings.deadline_stop
        assert not off.solver(*off._window(), warm=warm).settings.deadline_stop


def _tilt_controller(script: list, budget_s: float):
    from test_mutation_controller import ScriptedBackend, ScriptedOcp

    class DeadlineOcp(ScriptedOcp):
        def solve(self, *args, deadline_s=None, **kwargs):
            out = super().solve(*args, **kwargs)
            self.calls[-1]["deadline_s"] = deadline_s
            return out

    class DeadlineBackend(ScriptedBackend):
        takes_tilt_bound = True
        takes_deadline = True

        def build(self, cfg_, settings):
            self.built.append(settings)
            return DeadlineOcp(settings, self.script)

    return VhMpc(_config(solve_budget_s=budget_s), MISSION, backend=DeadlineBackend(script))


def test_tilt_re_solves_spend_only_what_is_left_of_the_cycle_budget():
    from test_mutation_controller import solution, tilted_plan

    bound = load_config().limits.tilt_max_rad

    def tilted(status, excess):
        return lambda t0, k: solution(status, tilted_plan(bound + excess, k, t0))

    # Budgeted: the re-solve gets the cycle's deadline, the warm budget from the cycle's start.
    ctrl = _tilt_controller([tilted(SolveStatus.OPTIMAL, 0.3), tilted(SolveStatus.OPTIMAL, 0.0)], 0.03)
    before = time.perf_counter()
    ctrl.cycle(0.0, np.zeros(12))
    first, retry = ctrl.solver(*ctrl._window(), warm=False).calls
    assert ctrl.tilt_resolves == 1 and first["deadline_s"] is None
    cold_s = FAST_PROFILE.cold_budget_fraction * 0.1 - BUDGET_MARGIN_S  # a mission's first solve is cold
    assert before + cold_s <= retry["deadline_s"] <= time.perf_counter() + cold_s
    # A plan the budget stopped leaves no time: flown as it is, not re-solved.
    ctrl = _tilt_controller([tilted(SolveStatus.TIME_LIMIT, 0.3), tilted(SolveStatus.OPTIMAL, 0.0)], 0.03)
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves == 0 and np.max(ctrl.plan.states[..., 6]) == pytest.approx(bound + 0.3)
    # A flatter re-solve that a limit stopped still replaces a converged plan (it is usable).
    ctrl = _tilt_controller([tilted(SolveStatus.OPTIMAL, 0.3), tilted(SolveStatus.ITERATION_LIMIT, 0.0)], 0.0)
    ctrl.cycle(0.0, np.zeros(12))
    assert ctrl.tilt_resolves == 1 and np.max(ctrl.plan.states[..., 6]) == pytest.approx(bound)
    # Past the deadline (or too close to it) no re-solve starts.
    ctrl = _tilt_controller([], 0.03)
    ocp = ctrl.solver(*ctrl._window(), warm=True)
    sol = tilted(SolveStatus.OPTIMAL, 0.3)(0.0, ocp.settings.n_phases)
    interior, final = ctrl._targets(*ctrl._window())
    kept = ctrl._within_tilt(0.0, np.zeros(12), ocp, interior, final, sol, time.perf_counter())
    assert kept is sol and ctrl.tilt_resolves == 0 and ocp.calls == []


def test_the_retry_after_a_passage_runs_within_the_cycle_budget():
    from test_mutation_controller import failed, solved

    script = [solved(), failed(SolveStatus.ITERATION_LIMIT, with_plan=True, violation=1.0), solved()]
    ctrl = _tilt_controller(script, 0.03)
    ctrl.cycle(0.0, np.zeros(12))  # the mission's first solve, cold
    ctrl.active = 1  # the waypoint passed: the window slides to the last phase
    retry_nlp = ctrl.solver(1, "rest", warm=False)
    before = time.perf_counter()
    report = ctrl.cycle(0.1, np.zeros(12))
    (warm_call,) = ctrl.solver(1, "rest", warm=True).calls
    (retry,) = retry_nlp.calls
    assert report.source is CommandSource.SOLVED and warm_call["deadline_s"] is None
    warm_s = 0.03 - BUDGET_MARGIN_S
    assert before + warm_s <= retry["deadline_s"] <= time.perf_counter() + warm_s
