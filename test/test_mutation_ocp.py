"""The NLP's pieces against hand-computed values (found by `make mutate`).

test_ocp.py and the flights judge solved plans; a bound moved to the wrong column, a
cost term scaled wrongly or a resampling off by a row can still give a plan that
passes there. Here the bounds, the running cost, the straight-line guess, the
decision-vector layout and the multiplier carry-over are checked entry by entry on
small NLPs that are built but (but for one) not solved.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from vhmpc_ros.core.lgl import lgl_nodes, lgl_weights
from vhmpc_ros.core.model import hover_input
from vhmpc_ros.core.ocp import (
    NORM_SMOOTHING,
    OcpSettings,
    SolveStatus,
    WaypointOcp,
    _resample_density,
    running_cost,
    status_from_ipopt,
    straight_line_guess,
)
from vhmpc_ros.core.params import NU, NX, load_config
from vhmpc_ros.core.trajectory import Trajectory

CFG = load_config()
VP, LIM = CFG.vehicle, CFG.limits
TILT = LIM.tilt_max_rad


@pytest.fixture(scope="module")
def ocp3() -> WaypointOcp:
    return WaypointOcp(VP, LIM, OcpSettings(n_phases=3, nodes_per_phase=4))


@pytest.fixture(scope="module")
def mixed() -> WaypointOcp:
    return WaypointOcp(VP, LIM, OcpSettings(n_phases=2, nodes_per_phase=6, nodes_later_phases=3))


def split(ocp: WaypointOcp, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k = ocp.settings.n_phases
    nx = NX * ocp.n_state_cols
    return v[:k], v[k : k + nx].reshape(ocp.n_state_cols, NX), v[k + nx :].reshape(ocp.n_control_cols, NU)


def test_the_running_cost_is_one_plus_gamma_norm_plus_the_torque_term() -> None:
    u = np.array([[3.0, 0.0], [0.0, 0.3], [4.0, 0.0], [0.0, 0.1]])  # columns: |u| = 5 and 0.316
    np.testing.assert_allclose(running_cost(u, 0.0), [1.0, 1.0])
    np.testing.assert_allclose(
        running_cost(u, 2.0), 1 + 2.0 * np.sqrt([25.0 + NORM_SMOOTHING**2, 0.1 + NORM_SMOOTHING**2])
    )
    np.testing.assert_allclose(running_cost(np.zeros((4, 1)), 1.0), [1.0 + NORM_SMOOTHING])
    # torque term: w ||tau / tau_max||^2 with tau_max = (0.3, 0.3, 0.1): column 0 has tau_y = 4 / 0.3
    with_torque = running_cost(u, 0.0, 0.5, LIM)
    np.testing.assert_allclose(with_torque, [1 + 0.5 * (4.0 / 0.3) ** 2, 1 + 0.5 * (1.0 + 1.0)])
    with pytest.raises(ValueError, match="the torque term needs the limits"):
        running_cost(u, 0.0, 0.5)
    sym = ca.SX.sym("u", 4, 2)
    f = ca.Function("L", [sym], [running_cost(sym, 2.0, 0.5, LIM)])
    np.testing.assert_allclose(np.asarray(f(u)).ravel(), running_cost(u, 2.0, 0.5, LIM))


def test_ipopt_statuses_map_and_unknown_ones_fail() -> None:
    assert status_from_ipopt("Solve_Succeeded") is SolveStatus.OPTIMAL
    assert status_from_ipopt("Solved_To_Acceptable_Level") is SolveStatus.ACCEPTABLE
    assert status_from_ipopt("Maximum_Iterations_Exceeded") is SolveStatus.ITERATION_LIMIT
    assert status_from_ipopt("Maximum_CpuTime_Exceeded") is SolveStatus.TIME_LIMIT
    assert status_from_ipopt("Maximum_WallTime_Exceeded") is SolveStatus.TIME_LIMIT
    assert status_from_ipopt("Infeasible_Problem_Detected") is SolveStatus.INFEASIBLE
    assert status_from_ipopt("Restoration_Failed") is SolveStatus.FAILED
    assert [s.usable for s in SolveStatus] == [True, True, False, False, False, False]


def test_the_straight_line_guess_is_a_smoothstep_at_bang_bang_durations() -> None:
    x0 = np.zeros(12)
    x0[3] = 1.0  # moving: the first sample is still exactly x0
    final = np.zeros(12)
    final[0:3] = [4.0, 4.0, 0.0]
    final[8] = 0.7
    sigma = np.array([0.0, 0.5, 1.0])
    durations, states, controls = straight_line_guess(x0, [[4.0, 0.0, 0.0]], final, VP, [sigma, sigma])
    np.testing.assert_allclose(durations, [2.0, 2.0])  # 2 sqrt(4 / 4)
    np.testing.assert_array_equal(states[0][0], x0)
    np.testing.assert_allclose(states[0][1, 0:3], [2.0, 0.0, 0.0])
    np.testing.assert_allclose(states[0][2, 0:3], [4.0, 0.0, 0.0])
    np.testing.assert_allclose(states[0][1, 3:6], [1.5 * 4.0 / 2.0, 0.0, 0.0])  # 6 s (1 - s) d / T
    np.testing.assert_allclose(states[1][1, 0:3], [4.0, 2.0, 0.0])
    np.testing.assert_allclose(states[1][2, 3:6], [0.0, 0.0, 0.0])
    assert np.all(states[1][:, 8] == 0.7) and np.all(states[0][1:, 8] == 0.7)
    for c in controls:
        np.testing.assert_array_equal(c, np.tile(hover_input(VP), (3, 1)))
    short, _, _ = straight_line_guess(x0, np.zeros((0, 3)), np.r_[0.01, np.zeros(11)], VP, [sigma])
    np.testing.assert_allclose(short, [0.5])  # never below 0.5 s
    long, _, _ = straight_line_guess(x0, np.zeros((0, 3)), np.r_[1e4, np.zeros(11)], VP, [sigma], 30.0)
    np.testing.assert_allclose(long, [30.0])
    fixed, _, _ = straight_line_guess(x0, [[4.0, 0.0, 0.0]], final, VP, [sigma, sigma], fixed_duration_s=3.0)
    np.testing.assert_allclose(fixed, [3.0, 3.0])


def test_settings_from_the_mpc_and_their_phase_nodes() -> None:
    s = OcpSettings.from_mpc(CFG.mpc, 3, terminal="stop")
    assert (s.n_phases, s.nodes_per_phase, s.terminal) == (3, CFG.mpc.nodes_per_phase, "stop")
    assert (s.duration_min_s, s.duration_max_s) == (
        CFG.mpc.phase_duration_min_s,
        CFG.mpc.phase_duration_max_s,
    )
    assert s.torque_regularization == CFG.mpc.torque_regularization
    assert OcpSettings.from_mpc(CFG.mpc, 2, nodes_per_phase=5).nodes_per_phase == 5
    mixed = OcpSettings(n_phases=3, nodes_per_phase=6, nodes_later_phases=3)
    assert mixed.phase_nodes == (6, 3, 3) and mixed.trajectory_nodes == 6
    assert OcpSettings(n_phases=2, nodes_per_phase=3, nodes_later_phases=5).trajectory_nodes == 5
    assert OcpSettings(n_phases=1, nodes_per_phase=4).phase_nodes == (4,)


def test_the_layout_counts_shared_knot_states_once(ocp3: WaypointOcp, mixed: WaypointOcp) -> None:
    assert (ocp3.n_state_cols, ocp3.n_control_cols) == (13, 15)  # 3 * 4 + 1 states, 3 * 5 controls
    assert ocp3.n_vars == 3 + 13 * NX + 15 * NU
    assert (mixed.n_state_cols, mixed.n_control_cols) == (10, 11)
    assert ocp3._x_start.tolist() == [0, 4, 8, 12] and ocp3._u_start.tolist() == [0, 5, 10, 15]


def test_the_bounds_pin_the_start_the_knots_and_the_end(ocp3: WaypointOcp) -> None:
    x0 = np.arange(12.0) * 0.01
    x0[6:8] = [1.3, -1.5]  # tilted past the bound (1.2 rad)
    interior = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    final = np.arange(12.0) + 100.0
    lbx, ubx = ocp3.bounds(x0, interior, final)
    (t_lo, x_lo, u_lo), (t_hi, x_hi, u_hi) = split(ocp3, lbx), split(ocp3, ubx)
    np.testing.assert_array_equal(t_lo, [0.02] * 3)
    np.testing.assert_array_equal(t_hi, [30.0] * 3)
    np.testing.assert_array_equal(x_lo[0], x0)
    np.testing.assert_array_equal(x_hi[0], x0)
    np.testing.assert_array_equal(x_lo[1, 6:8], [-1.3, -1.5])  # the node after x0 may stay as tilted
    np.testing.assert_array_equal(x_hi[1, 6:8], [1.3, 1.5])
    lbx_in, _ = ocp3.bounds(np.r_[np.zeros(6), 0.3, -1.5, np.zeros(4)], interior, final)
    np.testing.assert_array_equal(split(ocp3, lbx_in)[1][1, 6:8], [-TILT, -1.5])  # per axis
    for col in range(2, 12):
        np.testing.assert_array_equal(x_lo[col, 6:8], [-TILT, -TILT])
        np.testing.assert_array_equal(x_hi[col, 6:8], [TILT, TILT])
    assert np.all(np.isinf(x_lo[2, [0, 1, 2, 3, 4, 5, 8, 9, 10, 11]]))
    np.testing.assert_array_equal(x_lo[4, 0:3], interior[0])
    np.testing.assert_array_equal(x_hi[8, 0:3], interior[1])
    assert np.all(np.isinf(x_hi[4, 3:6])) and np.all(np.isinf(x_lo[8, 9:12]))  # only positions at knots
    np.testing.assert_array_equal(x_lo[12], final)
    np.testing.assert_array_equal(x_hi[12], final)
    lower, upper = LIM.input_bounds()
    np.testing.assert_array_equal(u_lo, np.tile(lower, (15, 1)))
    np.testing.assert_array_equal(u_hi, np.tile(upper, (15, 1)))
    lbx, ubx = ocp3.bounds(np.zeros(12), interior, final)
    _, x_lo, _ = split(ocp3, lbx)
    np.testing.assert_array_equal(x_lo[1, 6:8], [-TILT, -TILT])  # a level start: the bound itself


def test_a_next_target_box_frees_only_the_next_targets_position_within_it(ocp3: WaypointOcp) -> None:
    """``next_target_box_m``: the first knot (or, one phase left, the final position) in a box."""
    interior = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    final = np.arange(12.0) + 100.0
    boxed = WaypointOcp(VP, LIM, OcpSettings(n_phases=3, nodes_per_phase=4, next_target_box_m=0.125))
    exact_lo, exact_hi = ocp3.bounds(np.zeros(12), interior, final)
    lbx, ubx = boxed.bounds(np.zeros(12), interior, final)
    (_, x_lo, _), (_, x_hi, _) = split(boxed, lbx), split(boxed, ubx)
    np.testing.assert_array_equal(x_lo[4, 0:3], interior[0] - 0.125)
    np.testing.assert_array_equal(x_hi[4, 0:3], interior[0] + 0.125)
    changed = np.flatnonzero((lbx != exact_lo) | (ubx != exact_hi))
    assert changed.tolist() == [3 + 4 * NX + i for i in range(3)]  # nothing else moved
    last = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, next_target_box_m=0.125))
    lbx, ubx = last.bounds(np.zeros(12), np.zeros((0, 3)), final)
    (_, x_lo, _), (_, x_hi, _) = split(last, lbx), split(last, ubx)
    np.testing.assert_array_equal(x_lo[-1, 0:3], final[0:3] - 0.125)
    np.testing.assert_array_equal(x_hi[-1, 0:3], final[0:3] + 0.125)
    np.testing.assert_array_equal(x_lo[-1, 3:], final[3:])  # still at rest there
    np.testing.assert_array_equal(x_hi[-1, 3:], final[3:])
    with pytest.raises(ValueError, match="next_target_box_m must be >= 0"):
        OcpSettings(n_phases=1, next_target_box_m=-0.1)


@pytest.mark.parametrize("terminal", ["stop", "position"])
def test_the_other_terminals_free_what_they_say(terminal: str) -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, terminal=terminal))
    final = np.arange(12.0) + 1.0
    lbx, ubx = ocp.bounds(np.zeros(12), np.zeros((0, 3)), final)
    _, x_lo, _ = split(ocp, lbx)
    _, x_hi, _ = split(ocp, ubx)
    pinned = [i for i in range(12) if i != 8] if terminal == "stop" else [0, 1, 2]
    free = [i for i in range(12) if i not in pinned]
    np.testing.assert_array_equal(x_lo[-1, pinned], final[pinned])
    np.testing.assert_array_equal(x_hi[-1, pinned], final[pinned])
    tilt_free = [i for i in free if i not in (6, 7)]
    assert np.all(np.isneginf(x_lo[-1, tilt_free])) and np.all(np.isposinf(x_hi[-1, tilt_free]))


def test_a_fixed_horizon_fixes_every_duration() -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=2, nodes_per_phase=3, fixed_duration_s=2.5))
    lbx, ubx = ocp.bounds(np.zeros(12), np.ones((1, 3)), np.zeros(12))
    np.testing.assert_array_equal(lbx[:2], [2.5, 2.5])
    np.testing.assert_array_equal(ubx[:2], [2.5, 2.5])
    guess = ocp.initial_guess(np.zeros(12), np.ones((1, 3)), np.zeros(12))
    np.testing.assert_array_equal(guess.durations_s, [2.5, 2.5])


def polynomial_trajectory(n: int, k: int, degree: int) -> Trajectory:
    """States and controls that are polynomials of the given degree in each phase (exact on any grid)."""
    tau = lgl_nodes(n)
    states = np.zeros((k, n + 1, NX))
    controls = np.zeros((k, n + 1, NU))
    for p in range(k):
        s = p + 0.5 * (tau + 1.0)  # one polynomial through all phases: the knots are shared
        for i in range(NX):
            states[p, :, i] = 1.0 + 0.1 * i * s**degree - 0.01 * i * s
        for i in range(NU):
            controls[p, :, i] = 2.0 + p + 0.3 * i * tau ** max(degree - 1, 0)
    return Trajectory(1.5, np.arange(1.0, k + 1.0), states, controls)


def test_pack_and_unpack_are_inverse_on_the_shared_knot_layout(ocp3: WaypointOcp) -> None:
    traj = polynomial_trajectory(4, 3, 4)
    w = ocp3.pack(traj)
    assert w.shape == (ocp3.n_vars,)
    t, x, u = split(ocp3, w)
    np.testing.assert_array_equal(t, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(x[4], traj.states[1, 0])  # the knot column is the shared state
    np.testing.assert_array_equal(u[5], traj.controls[1, 0])  # controls are per phase: 5 columns each
    back = ocp3.unpack(w, t0_s=7.0)
    assert back.t0_s == 7.0
    np.testing.assert_array_equal(back.durations_s, traj.durations_s)
    np.testing.assert_allclose(back.states, traj.states, atol=1e-12)
    np.testing.assert_allclose(back.controls, traj.controls, atol=1e-12)
    with pytest.raises(ValueError, match="trajectory shape does not match the NLP"):
        ocp3.pack(polynomial_trajectory(4, 2, 1))
    with pytest.raises(ValueError, match="trajectory shape does not match the NLP"):
        ocp3.pack(polynomial_trajectory(5, 3, 1))


def test_later_phases_with_fewer_nodes_resample_polynomials_exactly(mixed: WaypointOcp) -> None:
    traj = polynomial_trajectory(6, 2, 3)  # degree 3: exact on the later phase's 4 nodes
    back = mixed.unpack(mixed.pack(traj), t0_s=1.5)
    np.testing.assert_allclose(back.states, traj.states, atol=1e-10)
    np.testing.assert_allclose(back.controls, traj.controls, atol=1e-10)
    w = mixed.pack(traj)
    _, x, _ = split(mixed, w)
    np.testing.assert_array_equal(x[6], traj.states[1, 0])
    np.testing.assert_allclose(x[9], traj.states[1, -1], atol=1e-12)
    assert back.states[1, -1].tolist() == x[9].tolist()  # knots bit-exact after unpacking


def test_the_initial_guess_ends_on_the_final_state_or_position() -> None:
    final = np.zeros(12)
    final[0:3] = [3.0, 0.0, 1.0]
    final[3] = 0.5  # a final velocity (a "position" terminal ignores it)
    final[8] = 0.2
    for terminal, end_velocity in [("rest", 0.5), ("stop", 0.5), ("position", 0.0)]:
        ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, terminal=terminal))
        guess = ocp.initial_guess(np.zeros(12), np.zeros((0, 3)), final)
        assert guess.t0_s == 0.0
        np.testing.assert_array_equal(guess.states[-1, -1, 0:3], final[0:3])
        assert guess.states[-1, -1, 3] == end_velocity
        sigma = 0.5 * (lgl_nodes(3) + 1.0)
        np.testing.assert_allclose(guess.states[0, :, 0], 3.0 * sigma**2 * (3 - 2 * sigma))


def test_multipliers_carry_per_unit_weight_and_past_the_source_are_zero(ocp3: WaypointOcp) -> None:
    rng = np.random.default_rng(5)
    lam_g = rng.normal(size=ocp3._n_g)
    lam_x = rng.normal(size=ocp3.n_vars)
    same_g, same_x = ocp3.carry_multipliers(ocp3, lam_g, lam_x, first_phase=0)
    np.testing.assert_array_equal(same_g, lam_g)
    t, xs, us = ocp3._phase_vars(same_x)
    t0, xs0, us0 = ocp3._phase_vars(lam_x)
    np.testing.assert_array_equal(t, t0)
    for a, b in zip(xs + us, xs0 + us0, strict=True):
        np.testing.assert_array_equal(a, b)
    shifted_g, shifted_x = ocp3.carry_multipliers(ocp3, lam_g, lam_x, first_phase=1)
    rows = ocp3._phase_rows(lam_g)
    out_rows = ocp3._phase_rows(shifted_g)
    np.testing.assert_array_equal(out_rows[0], rows[1])
    np.testing.assert_array_equal(out_rows[1], rows[2])
    np.testing.assert_array_equal(out_rows[2], np.zeros_like(rows[2]))  # past the source's last phase
    t, _, us = ocp3._phase_vars(shifted_x)
    np.testing.assert_array_equal(t, [t0[1], t0[2], 0.0])
    np.testing.assert_array_equal(us[0], us0[1])


def test_resampled_multipliers_keep_the_ends_and_the_density() -> None:
    n_from, n_to = 6, 3
    density = np.stack([1.0 + lgl_nodes(n_from), np.full(n_from + 1, 2.0)], axis=1)  # linear, constant
    values = density * lgl_weights(n_from)[:, None]
    values[0], values[-1] = [9.0, 9.0], [-9.0, -9.0]  # knot rows are carried as they are
    out = _resample_density(values, n_from, n_to)
    np.testing.assert_array_equal(out[0], [9.0, 9.0])
    np.testing.assert_array_equal(out[-1], [-9.0, -9.0])
    assert _resample_density(values, 4, 4) is values
    # a density that is a polynomial (linear, constant) at every node is carried exactly
    smooth = density * lgl_weights(n_from)[:, None]
    out = _resample_density(smooth, n_from, n_to)
    np.testing.assert_allclose(out[1:-1, 0], (1.0 + lgl_nodes(n_to)[1:-1]) * lgl_weights(n_to)[1:-1])
    np.testing.assert_allclose(out[1:-1, 1], 2.0 * lgl_weights(n_to)[1:-1])


def test_one_small_solve_reports_its_outcome_and_stays_in_the_box() -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8))
    final = np.zeros(12)
    final[0:3] = [1.0, 0.0, 0.0]
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4, t0_s=4.0)
    assert sol.status.usable and sol.solver_status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert sol.trajectory.t0_s == 4.0 and sol.iterations > 0 and sol.constraint_violation < 1e-6
    np.testing.assert_allclose(sol.trajectory.states[-1, -1], final, atol=1e-8)
    lower, upper = LIM.input_bounds()
    assert np.all(sol.trajectory.controls >= lower - 1e-8) and np.all(sol.trajectory.controls <= upper + 1e-8)
    assert np.all(np.abs(sol.trajectory.states[0, 1:, 6:8]) <= TILT + 1e-8)
    assert sol.cost == pytest.approx(np.sum(sol.trajectory.durations_s) * (1 + 1e-4 * 4.6), rel=0.05)
    assert sol.primal.shape == (ocp.n_vars,) and sol.lam_x.shape == (ocp.n_vars,)
    assert math.isfinite(sol.solve_time_s)


class BrokenSolver:
    """Stands in for the CasADi solver function: raises, or returns a non-finite iterate."""

    def __init__(self, ocp: WaypointOcp, mode: str) -> None:
        self.ocp, self.mode = ocp, mode

    def __call__(self, **args):
        if self.mode == "raise":
            raise RuntimeError("Error in Function::call for 'solver' [IpoptInterface] at .../casadi.cpp")
        x = np.array(args["x0"], dtype=float)
        x[3] = math.nan
        n_g = self.ocp._n_g
        return {"x": x, "f": 1.0, "lam_g": np.zeros(n_g), "lam_x": np.zeros_like(x), "g": np.zeros(n_g)}

    def stats(self) -> dict:
        return {"return_status": "Solve_Succeeded", "iter_count": 3}


def test_a_solver_that_raises_or_returns_nan_is_a_failure_not_a_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3))
    final = np.zeros(12)
    final[0] = 1.0
    monkeypatch.setattr(ocp, "_solver", BrokenSolver(ocp, "raise"))
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4)
    assert sol.status is SolveStatus.FAILED and sol.trajectory is None and math.isnan(sol.cost)
    assert "IpoptInterface" in sol.solver_status and sol.iterations == 0
    monkeypatch.setattr(ocp, "_solver", BrokenSolver(ocp, "nan"))
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4)
    assert sol.status is SolveStatus.FAILED  # IPOPT said it succeeded; the iterate is not finite
    assert sol.solver_status == "Solve_Succeeded" and sol.iterations == 3


# ---- survivors of `make mutate` (ocp group), each killed by its outcome


def test_the_guess_moves_each_phase_toward_its_own_target() -> None:
    sigma = np.array([0.0, 0.5, 1.0])
    final = np.zeros(12)
    final[0:3] = [4.0, 4.0, 0.0]
    _, states, _ = straight_line_guess(np.zeros(12), [[4.0, 0.0, 0.0]], final, VP, [sigma, sigma])
    np.testing.assert_allclose(states[1][1, 3:6], [0.0, 1.5 * 4.0 / 2.0, 0.0])  # along +y only


def test_the_phase_count_and_duration_guards_at_their_edges() -> None:
    assert OcpSettings(n_phases=50).n_phases == 50
    with pytest.raises(ValueError, match=r"^n_phases must be in \[1, 50\], got 51$"):
        OcpSettings(n_phases=51)
    with pytest.raises(ValueError, match=r"^need 0 < duration_min_s < duration_max_s$"):
        OcpSettings(n_phases=1, duration_min_s=2.0, duration_max_s=1.0)


def test_a_wall_time_limit_stops_the_solve() -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8, max_wall_time_s=1e-9))
    final = np.zeros(12)
    final[0] = 1.0
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4)
    assert sol.status is SolveStatus.TIME_LIMIT and sol.solver_status == "Maximum_WallTime_Exceeded"


def test_a_two_phase_solve_passes_through_its_waypoint() -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=2, nodes_per_phase=8))
    final = np.zeros(12)
    final[0:3] = [2.0, 0.0, 0.0]
    sol = ocp.solve(np.zeros(12), [1.0, 1.0, 0.0], final, 1e-4)  # a flat list is one waypoint
    assert sol.status.usable
    np.testing.assert_allclose(sol.trajectory.states[0, -1, 0:3], [1.0, 1.0, 0.0], atol=1e-8)
    np.testing.assert_allclose(sol.trajectory.states[1, -1], final, atol=1e-8)


def test_a_warm_start_from_its_own_solution_converges_in_a_few_iterations() -> None:
    """The warm-start options at work: the same NLP re-solved from its solution and multipliers.

    Measured: cold 45 iterations, warm 12 (20 with warm_start_mult_bound_push 1.000001 instead
    of 1e-6, whose plan is the same); held to 15. IPOPT with MUMPS is deterministic here.
    """
    final = np.zeros(12)
    final[0:3] = [2.0, 0.0, 1.0]
    waypoint = np.array([[1.0, 1.0, 1.5]])
    cold = WaypointOcp(VP, LIM, OcpSettings(n_phases=2, nodes_per_phase=8))
    first = cold.solve(np.zeros(12), waypoint, final, 1e-4)
    warm = WaypointOcp(VP, LIM, OcpSettings(n_phases=2, nodes_per_phase=8, warm_start=True))
    again = warm.solve(np.zeros(12), waypoint, final, 1e-4, guess=first.trajectory,
                       multipliers=(first.lam_g, first.lam_x))  # fmt: skip
    assert first.status is SolveStatus.OPTIMAL and again.status is SolveStatus.OPTIMAL
    assert again.cost == pytest.approx(first.cost, rel=1e-6)
    assert again.iterations <= 15 < first.iterations, (again.iterations, first.iterations)


# ---- survivors of the whole ocp group (all 1084 mutants), each killed by its outcome


def test_a_solved_plan_moves_as_the_model_says_at_its_nodes() -> None:
    """dx*/dt of the plan's polynomial (central differences of Trajectory.state_at) is f(x*, u*).

    Measured: 3e-9 off where the largest |f| is 62, at the interior nodes of a 1 m move; held to
    1e-4 of |f|.
    (A collocation with its time scale 3 times too large is off by 125.)
    """
    from vhmpc_ros.core.model import dynamics_numpy

    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8))
    final = np.zeros(12)
    final[0:3] = [1.0, 0.5, 0.0]
    traj = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4).trajectory
    t_nodes = traj.t0_s + 0.5 * traj.durations_s[0] * (traj.tau + 1.0)
    h = 1e-6
    worst, scale = 0.0, 0.0
    for t in t_nodes[1:-1]:
        rate = (traj.state_at(t + h) - traj.state_at(t - h)) / (2 * h)
        f = dynamics_numpy(traj.state_at(t), traj.control_at(t), VP)
        worst, scale = max(worst, float(np.max(np.abs(rate - f)))), max(scale, float(np.max(np.abs(f))))
    assert worst < 1e-4 * scale, (worst, scale)


def test_the_torque_cost_of_an_array_is_an_array_of_its_columns() -> None:
    u = np.array([[3.0, 0.0], [0.0, 0.3], [4.0, 0.0], [0.0, 0.1]])
    cost = running_cost(u, 0.0, 0.5, LIM)
    assert isinstance(cost, np.ndarray) and cost.shape == (2,)


def test_refusals_say_what_is_wrong_in_their_own_words() -> None:
    with pytest.raises(ValueError, match=r"^the torque term needs the limits \(tau_max\)$"):
        running_cost(np.zeros((4, 1)), 0.0, 0.5)
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3))
    with pytest.raises(ValueError, match=r"^trajectory shape does not match the NLP$"):
        ocp.pack(polynomial_trajectory(3, 2, 1))
    with pytest.raises(ValueError, match=r"^a solve deadline needs an NLP built with deadline_stop$"):
        ocp.solve(np.zeros(12), np.zeros((0, 3)), np.zeros(12), 1e-4, deadline_s=1.0)


@pytest.mark.parametrize(
    "changes, words",
    [
        ({"nodes_per_phase": 1}, r"^nodes_per_phase N must be in \[2, 60\], got 1$"),
        ({"nodes_per_phase": 61}, r"^nodes_per_phase N must be in \[2, 60\], got 61$"),
        ({"nodes_later_phases": 1}, r"^nodes_later_phases must be in \[2, 60\], got 1$"),
        ({"nodes_later_phases": 61}, r"^nodes_later_phases must be in \[2, 60\], got 61$"),
        ({"terminal": "hover"}, r"^terminal must be one of \('rest', 'stop', 'position'\), got 'hover'$"),
        ({"duration_min_s": 0.0}, r"^need 0 < duration_min_s < duration_max_s$"),
        ({"duration_min_s": 2.0, "duration_max_s": 2.0}, r"^need 0 < duration_min_s < duration_max_s$"),
    ],
)
def test_settings_outside_their_ranges_are_refused_by_name(changes: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        OcpSettings(n_phases=2, **changes)


def test_settings_at_the_edges_of_their_ranges_are_accepted() -> None:
    for n in (2, 60):
        assert OcpSettings(n_phases=2, nodes_per_phase=n, nodes_later_phases=n).phase_nodes == (n, n)


def test_a_long_segment_is_guessed_at_the_longest_phase_by_default() -> None:
    sigma = np.array([0.0, 0.5, 1.0])
    durations, _, _ = straight_line_guess(
        np.zeros(12), np.zeros((0, 3)), np.r_[1e4, np.zeros(11)], VP, [sigma]
    )
    np.testing.assert_array_equal(durations, [30.0])
    short = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, duration_max_s=5.0))
    guess = short.initial_guess(np.zeros(12), np.zeros((0, 3)), np.r_[1e3, np.zeros(11)])
    np.testing.assert_array_equal(guess.durations_s, [5.0])  # the NLP's own longest phase


def test_a_tighter_node_tilt_bound_holds_on_the_plan(ocp3: WaypointOcp) -> None:
    lbx, ubx = ocp3.bounds(np.zeros(12), np.ones((2, 3)), np.zeros(12), tilt_max_rad=0.8)
    _, x_lo, _ = split(ocp3, lbx)
    _, x_hi, _ = split(ocp3, ubx)
    np.testing.assert_array_equal(x_hi[1:12, 6:8], np.full((11, 2), 0.8))
    np.testing.assert_array_equal(x_lo[1:12, 6:8], np.full((11, 2), -0.8))
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8))
    final = np.zeros(12)
    final[0:3] = [2.0, 0.0, 0.0]
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4, tilt_max_rad=0.2)
    assert sol.status.usable
    assert np.max(np.abs(sol.trajectory.states[0, :, 6:8])) <= 0.2 + 1e-8
    free = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4)
    assert np.max(np.abs(free.trajectory.states[0, :, 6:8])) > 0.3  # the bound was active
    assert free.trajectory.t0_s == 0.0  # stamped at 0 unless told


def test_the_node_after_a_tilted_start_may_stay_as_tilted_on_the_smallest_grid() -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=2))  # three state columns
    x0 = np.zeros(12)
    x0[6] = 1.4
    lbx, _ = ocp.bounds(x0, np.zeros((0, 3)), np.zeros(12))
    assert split(ocp, lbx)[1][1, 6] == -1.4


def test_a_warm_start_sits_next_to_the_bounds_its_guess_is_on() -> None:
    """No iterations: IPOPT returns its starting point, pushed 1e-6 inside the bounds (not 1e-5)."""
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8, warm_start=True, max_iter=0))
    final = np.zeros(12)
    final[0] = 1.0
    guess = ocp.initial_guess(np.zeros(12), np.zeros((0, 3)), final)
    guess.controls[0, 3, 0] = 0.0  # no thrust: on its lower bound
    guess.durations_s[0] = 0.02  # the shortest phase
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4, guess=guess)
    assert sol.status is SolveStatus.ITERATION_LIMIT
    assert 0.0 < sol.trajectory.controls[0, 3, 0] <= 2e-6
    assert 0.02 < sol.trajectory.durations_s[0] <= 0.02 + 2e-6


def test_a_solve_prints_nothing(capfd: pytest.CaptureFixture) -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8))
    final = np.zeros(12)
    final[0] = 1.0
    capfd.readouterr()
    assert ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4).status.usable
    # this one fails (restoration failed, seen with N = 6): errors are not printed either
    failing = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=6))
    assert failing.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4).status is SolveStatus.FAILED
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_the_solver_and_its_deadline_carry_the_names_errors_are_reported_with() -> None:
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, deadline_stop=True))
    assert ocp._solver.name() == "vhmpc_ocp" and ocp._deadline.name() == "vhmpc_deadline"


class Clock:
    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def test_a_deadline_stops_only_once_it_has_passed(monkeypatch: pytest.MonkeyPatch) -> None:
    from vhmpc_ros.core import ocp as ocp_module

    clock = Clock()
    monkeypatch.setattr(ocp_module.time, "perf_counter", clock)
    deadline = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, deadline_stop=True))._deadline
    deadline.at_s = 100.0
    assert deadline.eval([]) == [0]  # exactly at the deadline: not yet
    clock.now_s = 100.5
    assert deadline.eval([]) == [1]


class TimedSolver(BrokenSolver):
    """BrokenSolver that takes 0.25 s of a fake clock; mode "bare" answers with no statistics."""

    def __init__(self, ocp: WaypointOcp, mode: str, clock: Clock) -> None:
        super().__init__(ocp, mode)
        self.clock = clock

    def __call__(self, **args):
        self.clock.now_s += 0.25
        if self.mode == "bare":
            n_g = self.ocp._n_g
            x = np.array(args["x0"], dtype=float)
            return {"x": x, "f": 1.0, "lam_g": np.zeros(n_g), "lam_x": np.zeros_like(x), "g": np.zeros(n_g)}
        return super().__call__(**args)

    def stats(self) -> dict:
        return {} if self.mode == "bare" else super().stats()


@pytest.mark.parametrize("mode", ["raise", "nan", "bare"])
def test_every_outcome_reports_the_time_the_solver_took_and_a_solver_without_statistics_failed(
    mode: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from vhmpc_ros.core import ocp as ocp_module

    clock = Clock()
    monkeypatch.setattr(ocp_module.time, "perf_counter", clock)
    ocp = WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3))
    monkeypatch.setattr(ocp, "_solver", TimedSolver(ocp, mode, clock))
    final = np.zeros(12)
    final[0] = 1.0
    sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4)
    assert sol.solve_time_s == pytest.approx(0.25)
    if mode == "bare":  # no return status, no iteration count: an unknown outcome is a failure
        assert (sol.status, sol.solver_status, sol.iterations) == (SolveStatus.FAILED, "unknown", 0)


def test_unpacking_an_integer_vector_gives_float_durations_at_time_zero(ocp3: WaypointOcp) -> None:
    traj = ocp3.unpack(np.ones(ocp3.n_vars, dtype=int))
    assert traj.t0_s == 0.0 and traj.durations_s.dtype == np.float64


def test_building_the_nlp_calls_no_numpy_function_on_casadi_values() -> None:
    """CasADi 3.8 warns (FutureWarning, issue 2959) when numpy functions get CasADi values: their
    result type is to change. The cost must use CasADi's own functions on symbols, numpy's on arrays."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        WaypointOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=3, torque_regularization=0.5))
        running_cost(np.ones((4, 3)), 0.1, 0.5, LIM)


def test_a_guess_outside_the_bounds_is_solved_from_the_bounds() -> None:
    """The solve starts from the guess moved into the bounds: the same plan as from that moved guess.

    FATROP (unlike IPOPT) does not move a starting point into its bounds itself: measured from
    a guess with thrust -50 N and roll torque 9 N m, unclipped: FAILED after 41 iterations
    (thrust alone unclipped: 37 iterations instead of 35, the plan 1e-6 away).
    """
    from vhmpc_ros.core.backends_fatrop import FatropOcp

    ocp = FatropOcp(VP, LIM, OcpSettings(n_phases=1, nodes_per_phase=8))
    final = np.zeros(12)
    final[0:3] = [1.0, 0.5, 0.0]
    for column, value in [(0, -50.0), (1, 9.0)]:
        guess = ocp.initial_guess(np.zeros(12), np.zeros((0, 3)), final)
        guess.controls[0, :, column] = value
        moved = Trajectory(guess.t0_s, guess.durations_s, guess.states, guess.controls.copy())
        lower, upper = LIM.input_bounds()
        moved.controls[0] = np.clip(moved.controls[0], lower, upper)
        sol = ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4, guess=guess)
        assert sol.status.usable, (column, sol.solver_status)
        np.testing.assert_array_equal(
            sol.primal, ocp.solve(np.zeros(12), np.zeros((0, 3)), final, 1e-4, guess=moved).primal
        )
