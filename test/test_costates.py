"""LGL costate and Hamiltonian estimates against a problem solved in closed form.

The oracle is the analytic solution of the free-time minimum-energy double integrator,
min int (1 + u^2/2) dt, x' = v, v' = u, from rest at 0 to rest at d: u is linear in
time, u(t) = (6d/T^2)(1 - 2t/T), and J(T) = T + 6d^2/T^3 is least at T* = (18 d^2)^(1/4);
the costates are lambda_x = -12 d / T^3 (constant) and lambda_v(t) = -u(t), and H = 0.
The NLP is transcribed here on its own (CasADi + IPOPT), not through the code under test.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from vhmpc_ros.core import costates as cst
from vhmpc_ros.core.lgl import lgl_diff_matrix, lgl_nodes, lgl_weights

DISTANCE_M = 1.0
T_STAR_S = (18.0 * DISTANCE_M**2) ** 0.25


def _double_integrator_phase(n: int) -> cst.PhaseKkt:
    """Solve the LGL transcription with N = n and return its KKT data."""
    d, w = lgl_diff_matrix(n), lgl_weights(n)
    t = ca.SX.sym("T")
    x = ca.SX.sym("x", 2, n + 1)
    u = ca.SX.sym("u", 1, n + 1)
    f = ca.vertcat(x[1, :], u)
    g = ca.vec(ca.mtimes(x, ca.DM(d.T)) - 0.5 * t * f)
    cost = 0.5 * t * ca.dot(ca.DM(w), (1 + 0.5 * u**2).T)
    z = ca.vertcat(t, ca.vec(x), ca.vec(u))
    solver = ca.nlpsol("di", "ipopt", {"x": z, "f": cost, "g": g}, {"ipopt.print_level": 0, "print_time": 0,
                                                                    "ipopt.tol": 1e-12})  # fmt: skip
    lbz = np.full(z.shape[0], -np.inf)
    ubz = np.full(z.shape[0], np.inf)
    lbz[0], ubz[0] = 0.1, 10.0
    lbz[1:3] = ubz[1:3] = [0.0, 0.0]  # x(0), v(0)
    end = 1 + 2 * n
    lbz[end : end + 2] = ubz[end : end + 2] = [DISTANCE_M, 0.0]
    guess = np.zeros(z.shape[0])
    guess[0] = 2.0
    res = solver(x0=guess, lbx=lbz, ubx=ubz, lbg=0, ubg=0)
    assert solver.stats()["success"]
    zs = np.asarray(res["x"]).ravel()
    lam_x = np.asarray(res["lam_x"]).ravel()
    duration = float(zs[0])
    states = zs[1 : 1 + 2 * (n + 1)].reshape(n + 1, 2)
    controls = zs[1 + 2 * (n + 1) :].reshape(n + 1, 1)
    jac_x = np.tile(np.array([[0.0, 1.0], [0.0, 0.0]]), (n + 1, 1, 1))
    jac_u = np.tile(np.array([[0.0], [1.0]]), (n + 1, 1, 1))
    return cst.PhaseKkt(
        duration_s=duration,
        states=states,
        controls=controls,
        collocation_mult=np.asarray(res["lam_g"]).reshape(n + 1, 2),
        state_bound_mult=lam_x[1 : 1 + 2 * (n + 1)].reshape(n + 1, 2),
        input_bound_mult=np.zeros((n + 1, 1)),
        rhs=np.column_stack([states[:, 1], controls[:, 0]]),
        jac_x=jac_x,
        jac_u=jac_u,
        running=1 + 0.5 * controls[:, 0] ** 2,
        running_grad_u=controls.copy(),
    )


def _analytic_costates(n: int, duration_s: float) -> np.ndarray:
    t = 0.5 * duration_s * (lgl_nodes(n) + 1.0)
    u = 6 * DISTANCE_M / duration_s**2 * (1 - 2 * t / duration_s)
    return np.column_stack([np.full_like(t, -12 * DISTANCE_M / duration_s**3), -u])


@pytest.mark.parametrize("n", [6, 12])
def test_fitted_costates_match_the_analytic_double_integrator(n: int) -> None:
    phase = _double_integrator_phase(n)
    assert phase.duration_s == pytest.approx(T_STAR_S, rel=1e-6)
    lam = cst.fitted_costates([phase])[0]
    exact = _analytic_costates(n, T_STAR_S)
    np.testing.assert_allclose(lam, exact, atol=1e-5 * np.max(np.abs(exact)))
    ham = cst.hamiltonian(phase, lam)
    assert np.max(np.abs(ham)) < 1e-5  # free final time: H = 0 at every node, the end nodes too
    assert abs(cst.weighted_mean(phase, cst.hamiltonian(phase, cst.raw_costates(phase)))) < 1e-8


def test_raw_costates_satisfy_the_interior_equations_and_not_always_the_end_ones() -> None:
    phase = _double_integrator_phase(8)
    raw = cst.raw_costates(phase)
    interior = cst.costate_residual(phase, raw, range(1, phase.degree))
    assert np.max(np.abs(interior)) < 1e-6
    fitted = cst.fitted_costates([phase])[0]
    assert np.max(np.abs(cst.costate_residual(phase, fitted))) < 1e-5


def test_an_alternating_mode_added_to_the_multipliers_is_removed_by_the_fit() -> None:
    # The raw multipliers of this problem happen to be clean; contaminate them with an element
    # of the interior null space (what LGL leaves undetermined) and check the fit recovers them.
    phase = _double_integrator_phase(10)
    basis = cst._interior_null_space(phase)
    rng = np.random.default_rng(5)
    lam_bad = cst.raw_costates(phase).ravel() + basis @ rng.standard_normal(basis.shape[1])
    nu_bad = -lam_bad.reshape(phase.degree + 1, 2) * phase.weights[:, None]
    bad = cst.PhaseKkt(**{**phase.__dict__, "collocation_mult": nu_bad})
    spread_bad = np.ptp(cst.hamiltonian(bad, cst.raw_costates(bad)))
    assert spread_bad > 0.1
    lam = cst.fitted_costates([bad])[0]
    exact = _analytic_costates(10, phase.duration_s)
    np.testing.assert_allclose(lam, exact, atol=1e-5 * np.max(np.abs(exact)))


def test_smoothing_keeps_the_ends_and_a_linear_costate() -> None:
    values = np.column_stack([np.arange(6.0), np.arange(6.0) ** 2])
    out = cst.smoothed_costates(values)
    np.testing.assert_allclose(out[[0, -1]], values[[0, -1]])
    np.testing.assert_allclose(out[:, 0], values[:, 0])  # linear: unchanged
    np.testing.assert_allclose(out[1:-1, 1], values[1:-1, 1] + 0.5)  # quadratic: + h^2/2


def test_bang_arcs_split_at_the_switching_nodes_and_give_the_level_of_each() -> None:
    thrust = np.array([10.0, 10.0, 4.0, 0.0, 0.0, 0.0, 7.0, 9.9999])
    ham = np.array([0.05, 0.04, 0.0, -0.06, -0.05, -0.04, 0.01, 0.02])
    arcs = cst.bang_arcs(thrust, 0.0, 10.0, ham)
    assert [(a.first, a.last, a.at_upper) for a in arcs] == [(0, 1, True), (3, 5, False), (7, 7, True)]
    assert arcs[0].mean == pytest.approx(0.045) and arcs[0].max_deviation == pytest.approx(0.005)
    assert arcs[1].mean == pytest.approx(-0.05) and arcs[1].max_deviation == pytest.approx(0.01)
    assert arcs[2].max_deviation == 0.0
    assert cst.bang_arcs(np.full(5, 5.0), 0.0, 10.0, np.zeros(5)) == []  # never at a bound: no arc


def test_the_switching_function_vanishes_on_the_analytic_solution_also_when_not_imposed() -> None:
    # dH/du = u + lambda_v = 0 on an unconstrained arc. Holding the input (as the knotted plan
    # holds the thrust) drops those rows from the fit: the end-node equations and sum w H = 0
    # must still close the family, and the switching function comes out zero unasked.
    phase = _double_integrator_phase(10)
    exact = _analytic_costates(10, phase.duration_s)
    for held in ((), (0,)):
        lam = cst.fitted_costates([cst.PhaseKkt(**{**phase.__dict__, "held_inputs": held})])[0]
        np.testing.assert_allclose(lam, exact, atol=1e-5 * np.max(np.abs(exact)))
        assert np.max(np.abs(cst.switching_function(phase, lam))) < 1e-5
    wrong = exact + np.array([0.0, 0.1])  # lambda_v off by 0.1: S = 0.1 at every node
    np.testing.assert_allclose(cst.switching_function(phase, wrong), 0.1, atol=1e-9)


def test_knot_continuity_needs_one_entry_per_knot() -> None:
    phase = _double_integrator_phase(4)
    with pytest.raises(ValueError, match="knot_continuous needs 1 entries"):
        cst.fitted_costates([phase, phase], knot_continuous=[(0,), (1,)])


# A constrained arc in closed form: the same problem with |v| <= V_MAX. The optimum accelerates
# for t1 = sqrt(2) V_MAX with u = sqrt(2) (1 - t / t1), rides v = V_MAX, and brakes
# symmetrically. lambda_x = -1 / V_MAX everywhere, lambda_v = -u, and on the arc u = 0, so
# lambda_v' = -lambda_x - d gives the bound's multiplier density d = 1 / V_MAX; H = 0.
V_MAX = 0.5


def _velocity_bounded_phases(n: int) -> list[cst.PhaseKkt]:
    """Solve the velocity-bounded problem as three LGL intervals and return their KKT data.

    The intervals' durations are free, the states continuous and free at the two knots, and
    the middle interval is held on the bound (v = V_MAX at its nodes), so the discrete
    optimum is the analytic one: the held bound's multipliers are then of either sign, and
    they alternate from node to node as the tilt bound's do on the thesis mission.
    """
    d, w = lgl_diff_matrix(n), lgl_weights(n)
    durations = ca.SX.sym("T", 3)
    x = ca.SX.sym("x", 2, 3 * n + 1)  # the knot columns are shared
    u = ca.SX.sym("u", 1, 3 * (n + 1))
    g, cost = [], 0
    for k in range(3):
        xk, uk = x[:, k * n : k * n + n + 1], u[:, k * (n + 1) : (k + 1) * (n + 1)]
        g.append(ca.vec(ca.mtimes(xk, ca.DM(d.T)) - 0.5 * durations[k] * ca.vertcat(xk[1, :], uk)))
        cost += 0.5 * durations[k] * ca.dot(ca.DM(w), (1 + 0.5 * uk**2).T)
    z = ca.vertcat(durations, ca.vec(x), ca.vec(u))
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-12}
    solver = ca.nlpsol("vb", "ipopt", {"x": z, "f": cost, "g": ca.vertcat(*g)}, opts)
    cols = 3 * n + 1
    lbz, ubz = np.full(z.shape[0], -np.inf), np.full(z.shape[0], np.inf)
    lbz[:3], ubz[:3] = 0.05, 10.0
    ubz[4 : 3 + 2 * cols : 2] = V_MAX  # v <= V_MAX at every node
    lbz[4 + 2 * n : 3 + 2 * (2 * n + 1) : 2] = V_MAX  # the middle interval on the bound
    lbz[3:5] = ubz[3:5] = 0.0
    end = 3 + 2 * (cols - 1)
    lbz[end : end + 2] = ubz[end : end + 2] = [DISTANCE_M, 0.0]
    guess = np.zeros(z.shape[0])
    guess[:3] = 0.8
    guess[3 : 3 + 2 * cols : 2] = np.linspace(0.0, DISTANCE_M, cols)
    guess[4 : 3 + 2 * cols : 2] = 0.4
    res = solver(x0=guess, lbx=lbz, ubx=ubz, lbg=0, ubg=0)
    assert solver.stats()["success"]
    zs, lam_x, lam_g = (np.asarray(res[key]).ravel() for key in ("x", "lam_x", "lam_g"))
    states = zs[3 : 3 + 2 * cols].reshape(cols, 2)
    mu = lam_x[3 : 3 + 2 * cols].reshape(cols, 2)
    controls = zs[3 + 2 * cols :].reshape(3, n + 1)
    phases = []
    for k in range(3):
        xs, us = states[k * n : k * n + n + 1], controls[k][:, None]
        side = np.zeros((n + 1, 2), int)
        side[:, 1] = xs[:, 1] >= V_MAX - 1e-6  # what planning.tilt_bound_side does for the tilt
        phases.append(
            cst.PhaseKkt(
                duration_s=float(zs[k]),
                states=xs,
                controls=us,
                collocation_mult=lam_g[k * 2 * (n + 1) : (k + 1) * 2 * (n + 1)].reshape(n + 1, 2),
                state_bound_mult=mu[k * n : k * n + n + 1],
                input_bound_mult=np.zeros((n + 1, 1)),
                rhs=np.column_stack([xs[:, 1], us[:, 0]]),
                jac_x=np.tile(np.array([[0.0, 1.0], [0.0, 0.0]]), (n + 1, 1, 1)),
                jac_u=np.tile(np.array([[0.0], [1.0]]), (n + 1, 1, 1)),
                running=1 + 0.5 * us[:, 0] ** 2,
                running_grad_u=us.copy(),
                bound_side=side,
            )
        )
    return phases


@pytest.mark.parametrize("n", [6, 10])
def test_the_bound_multiplier_is_re_estimated_on_an_analytic_constrained_arc(n: int) -> None:
    phases = _velocity_bounded_phases(n)
    t1 = np.sqrt(2.0) * V_MAX
    arc = (DISTANCE_M - 2 * (2 * np.sqrt(2.0) / 3) * V_MAX**2) / V_MAX
    np.testing.assert_allclose([p.duration_s for p in phases], [t1, arc, t1], rtol=1e-4)
    kkt = 2 * phases[1].state_bound_mult[1:-1, 1] / (phases[1].duration_s * phases[1].weights[1:-1])
    assert np.min(kkt) < 0 < np.max(kkt)  # the held bound's multipliers alternate in sign
    knots = [(0, 1), (0, 1)]  # no state pinned at the knots
    fit = cst.fit_costates(phases, knot_continuous=knots)
    assert fit.reestimated == n + 3  # the arc's nodes and the two knots' other sides
    for p, lam in zip(phases, fit.costates):
        exact = np.column_stack([np.full(n + 1, -1 / V_MAX), -p.controls[:, 0]])
        np.testing.assert_allclose(lam, exact, atol=1e-4 / V_MAX)
        assert np.max(np.abs(cst.hamiltonian(p, lam))) < 1e-4
    np.testing.assert_allclose(fit.bound_density[1][:, 1], 1 / V_MAX, rtol=1e-3)
    off_arc = np.concatenate([fit.bound_density[0][:-1], fit.bound_density[2][1:]])
    assert np.max(np.abs(off_arc)) < 1e-6  # the KKT's, where the bound is inactive
    # With the KKT's multipliers kept, the same fit is off: H alternates and lambda_x is wrong.
    kept = cst.fitted_costates(phases, knot_continuous=knots, reestimate_bounds=False)
    assert max(np.ptp(cst.hamiltonian(p, lam)[1:-1]) for p, lam in zip(phases, kept)) > 0.05
    assert np.max(np.abs(kept[0][:, 0] + 1 / V_MAX)) > 0.5


def test_a_density_is_re_estimated_only_with_the_bounds_sign() -> None:
    # An upper bound's multiplier measure is >= 0: a fit that would want it negative gets 0.
    phases = _velocity_bounded_phases(6)
    flipped = [cst.PhaseKkt(**{**p.__dict__, "bound_side": -p.bound_side}) for p in phases]
    fit = cst.fit_costates(flipped, knot_continuous=[(0, 1), (0, 1)])
    assert np.max(fit.bound_density[1][:, 1]) <= 1e-12


def test_a_bounded_fit_that_fails_keeps_the_kkt_densities_and_says_so(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    phases = _velocity_bounded_phases(6)
    knots = [(0, 1), (0, 1)]

    class Failed:
        success, message, x = False, "the iteration limit was reached", None

    monkeypatch.setattr(cst, "lsq_linear", lambda *args, **kwargs: Failed())
    fit = cst.fit_costates(phases, knot_continuous=knots)
    assert fit.reestimated == 0 and "iteration limit" in fit.note
    kept = cst.fitted_costates(phases, knot_continuous=knots, reestimate_bounds=False)
    for lam, ref in zip(fit.costates, kept):
        np.testing.assert_array_equal(lam, ref)
