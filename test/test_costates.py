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
