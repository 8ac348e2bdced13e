"""The Chapter 4 estimators against systems whose constants are known in closed form."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

from vhmpc_ros.core.model import dynamics_casadi, dynamics_numpy, hover_input
from vhmpc_ros.core.params import Limits, VehicleParams
from vhmpc_ros.tools import intervals, theory

VP = VehicleParams()


def _linear_casadi(a: np.ndarray, b: np.ndarray) -> ca.Function:
    x = ca.SX.sym("x", a.shape[0])
    u = ca.SX.sym("u", b.shape[1])
    return ca.Function("lin", [x, u], [ca.mtimes(ca.DM(a), x) + ca.mtimes(ca.DM(b), u)])


def _box(nx: int, nu: int, half_x: float = 2.0, half_u: float = 1.0) -> theory.AdmissibleSet:
    return theory.AdmissibleSet(
        np.full(nx, -half_x), np.full(nx, half_x), np.full(nu, -half_u), np.full(nu, half_u)
    )


# ---- L_f and M


def test_lipschitz_of_a_linear_system_is_the_spectral_norm_of_a() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((4, 4)), rng.standard_normal((4, 2))
    for f in (_linear_casadi(a, b), lambda x, u: a @ x + b @ u):
        est = theory.lipschitz_constant(f, _box(4, 2), samples=200, refine=1)
        assert est.value == pytest.approx(np.linalg.norm(a, 2), rel=1e-6)
        assert "corners" in est.method and est.details["samples"] == 200


def test_sup_norm_of_a_diagonal_system_is_at_the_corner() -> None:
    a = np.diag([1.0, -3.0, 0.5])
    f = _linear_casadi(a, np.zeros((3, 1)))
    aset = theory.AdmissibleSet(
        np.array([-1.0, -2.0, 0.0]), np.array([1.0, 1.0, 4.0]), -np.ones(1), np.ones(1)
    )
    est = theory.sup_norm(f, aset, samples=500, refine=0)
    assert est.value == pytest.approx(math.sqrt(1.0 + 36.0 + 4.0))
    assert est.details["corners"] == 16  # three free state dimensions and one input


def test_refinement_finds_an_interior_maximum() -> None:
    # ||f|| = |sin(x)| peaks at x = pi/2, inside the box, not at a corner.
    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.sin(x) + 0 * u

    aset = theory.AdmissibleSet(np.array([0.0]), np.array([3.0]), np.zeros(1), np.zeros(1))
    est = theory.sup_norm(f, aset, samples=5, seed=1, refine=3)
    assert est.details["max_at_corners"] < 0.2
    assert est.value == pytest.approx(1.0, abs=1e-8)


def test_sup_input_norm_is_the_farthest_vertex() -> None:
    est = theory.sup_input_norm(np.array([0.0, -3.0]), np.array([2.0, 1.0]))
    assert est.value == pytest.approx(math.sqrt(13.0))


def test_box_corners_skip_zero_width_dimensions() -> None:
    rng = np.random.default_rng(0)
    corners = theory.box_corners(np.array([0.0, -1, 5]), np.array([0.0, 1, 6]), rng)
    assert corners.shape == (4, 3)
    assert np.all(corners[:, 0] == 0.0)
    sampled = theory.box_corners(np.zeros(20), np.ones(20), rng, max_corners=64)
    assert sampled.shape == (64, 20) and set(np.unique(sampled)) <= {0.0, 1.0}


def test_quadrotor_box_and_positions_do_not_enter_f() -> None:
    aset = theory.quadrotor_admissible_set(Limits(), speed_max_mps=12.0, rate_max_radps=5.0)
    assert np.all(aset.state_upper[0:3] == 0) and aset.state_upper[3] == 12.0
    assert aset.state_upper[6] == Limits().tilt_max_rad and aset.state_upper[8] == pytest.approx(math.pi)
    assert aset.state_upper[9] == 5.0
    model = theory._BatchModel(dynamics_casadi(VP), 12, 4)
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (50, 12))
    u = np.tile(hover_input(VP), (50, 1))
    jac = model.jacobian(x, u)
    assert np.all(jac[:, :, 0:3] == 0)
    # The CasADi Jacobian agrees with central differences of the numpy model.
    fd = theory._BatchModel(lambda xx, uu: dynamics_numpy(xx, uu, VP), 12, 4).jacobian(x, u)
    np.testing.assert_allclose(jac, fd, atol=1e-5)


def test_quadrotor_lipschitz_grows_with_the_rate_bound() -> None:
    f = dynamics_casadi(VP)
    small = theory.lipschitz_constant(f, theory.quadrotor_admissible_set(Limits(), 10, 2), 2000, refine=1)
    large = theory.lipschitz_constant(f, theory.quadrotor_admissible_set(Limits(), 10, 8), 2000, refine=1)
    # At least the thrust-tilt coupling F_max / m of the translational rows.
    assert small.value >= Limits().thrust_max_n / VP.mass_kg * 0.99
    assert large.value > small.value


def test_invalid_box_is_refused() -> None:
    with pytest.raises(ValueError):
        theory.AdmissibleSet(np.array([1.0]), np.array([0.0]), np.zeros(1), np.zeros(1))
    with pytest.raises(ValueError):
        theory.AdmissibleSet(np.array([-np.inf]), np.array([0.0]), np.zeros(1), np.zeros(1))


# ---- Lemma 1: the state-transition matrix and L_H


def test_transition_matrix_of_a_linear_system_is_the_matrix_exponential() -> None:
    rng = np.random.default_rng(5)
    a, b = 0.5 * rng.standard_normal((3, 3)), rng.standard_normal((3, 1))
    x0 = rng.standard_normal(3)
    x_end, phi = theory.transition_matrix(_linear_casadi(a, b), lambda t: np.zeros(1), x0, 0.3, 1.8, nu=1)
    np.testing.assert_allclose(phi, expm(1.5 * a), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(x_end, expm(1.5 * a) @ x0, rtol=1e-8, atol=1e-10)
    starts = np.vstack([x0, 2 * x0])
    ends, none = theory.transition_matrix(
        _linear_casadi(a, b), lambda t: np.zeros(1), starts, 0.3, 1.8, 1, sensitivity=False
    )
    assert none is None
    np.testing.assert_allclose(ends[1], 2 * ends[0], rtol=1e-10)


def test_reachable_set_lipschitz_of_a_double_integrator() -> None:
    # p'' = u: Phi(T) = [[1, T], [0, 1]]; the position row [1, T] has norm sqrt(1 + T^2).
    f = _linear_casadi(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]))
    samples = [
        theory.PlanSample(np.array([1.0, 0.5]), t0, 3.0, lambda t: np.array([np.sin(t)]))
        for t0 in (0.0, 1.0, 2.5)
    ]
    est = theory.reachable_set_lipschitz(f, samples, nu=1, rows=[0])
    assert est.value == pytest.approx(math.sqrt(1.0 + 9.0), rel=1e-9)
    assert [s["remaining_s"] for s in est.details["per_sample"]] == [3.0, 2.0, 0.5]
    # Linear: the finite perturbations see the same constant along the worst direction.
    assert est.details["finite_perturbation_max_ratio"] == pytest.approx(est.value, rel=1e-6)


# ---- Lemma 3: L_t


def _double_integrator_min_time(x: np.ndarray) -> float:
    """Minimum time from (p, v) to rest at the origin with |u| <= 1 (bang-bang)."""
    p, v = float(x[0]), float(x[1])
    s = p + v * abs(v) / 2.0
    if s > 0:
        return v + 2.0 * math.sqrt(p + v * v / 2.0)
    if s < 0:
        return -v + 2.0 * math.sqrt(-p + v * v / 2.0)
    return abs(v)


def _double_integrator_gradient(x: np.ndarray) -> np.ndarray:
    p, v = x
    root = math.sqrt(p + v * v / 2.0)  # the region s > 0 used below
    return np.array([1.0 / root, 1.0 + v / root])


def test_final_time_lipschitz_matches_the_analytic_gradient_of_the_minimum_time() -> None:
    assert _double_integrator_min_time(np.array([2.0, 0.0])) == pytest.approx(math.sqrt(8.0))
    rng = np.random.default_rng(2)
    points = np.column_stack([rng.uniform(1.0, 3.0, 12), rng.uniform(-0.5, 0.5, 12)])
    est = theory.final_time_lipschitz(_double_integrator_min_time, points, step=1e-4)
    exact = max(np.linalg.norm(_double_integrator_gradient(x)) for x in points)
    assert est.value == pytest.approx(exact, rel=1e-6)
    np.testing.assert_allclose(est.details["gradients"][0], _double_integrator_gradient(points[0]), rtol=1e-6)
    assert est.details["failed_coordinates"] == 0


def test_final_time_lipschitz_is_one_sided_at_the_domain_edge_and_counts_failures() -> None:
    def kinked(x: np.ndarray) -> float:
        return 3.0 * x[0] if x[0] >= 0 else 100.0 * x[0]

    at_edge = np.zeros((1, 1))
    assert theory.final_time_lipschitz(kinked, at_edge, 1e-3).value == pytest.approx(51.5)
    inside = theory.final_time_lipschitz(kinked, at_edge, 1e-3, lower=np.zeros(1), upper=np.ones(1))
    assert inside.value == pytest.approx(3.0)
    assert inside.details["one_sided_coordinates"] == 1

    def failing(x: np.ndarray) -> float:
        return math.nan if x[1] > 0 else float(2 * x[0])

    est = theory.final_time_lipschitz(failing, np.zeros((1, 2)), 1e-2)
    assert est.value == pytest.approx(2.0) and est.details["failed_coordinates"] == 1


# ---- the bound formulas


def test_theorem_1_bound_by_hand() -> None:
    # (L_f / L_H) (e^{L_f dt} - 1)^-1 rho = (2/3) / (e^0.2 - 1) * 0.5
    assert theory.disturbance_bound(2.0, 3.0, 0.5, 0.1) == pytest.approx(1.5055518553756646, rel=1e-12)
    assert theory.lemma2_deviation(1.0, 2.0, 0.1) == pytest.approx(0.11070137908008493, rel=1e-12)
    # At W_max the Lemma 2 deviation mapped through L_H is exactly rho.
    w = theory.disturbance_bound(7.0, 4.0, 0.5, 0.1)
    assert 4.0 * theory.lemma2_deviation(w, 7.0, 0.1) == pytest.approx(0.5)
    # L_f -> 0: the bound tends to rho / (L_H dt).
    assert theory.disturbance_bound(0.0, 2.0, 0.5, 0.1) == pytest.approx(2.5)
    assert theory.disturbance_bound(1e-9, 2.0, 0.5, 0.1) == pytest.approx(2.5, rel=1e-6)
    assert theory.disturbance_bound(1.0, 0.0, 0.5, 0.1) == math.inf


def test_theorem_2_bounds_by_hand() -> None:
    # (L_t / L_H rho + L_t M dt) / (sup_u t_max) = (2/4 * 0.5 + 2 * 10 * 0.1) / (5 * 3)
    assert theory.gamma_bound(2.0, 4.0, 10.0, 5.0, 3.0, 0.5, 0.1) == pytest.approx(0.15)


def test_estimate_json_has_value_and_method() -> None:
    doc = theory.Estimate(float("inf"), "m", {"a": np.float64(1.5), "b": [np.nan, np.int64(2)]}).to_json()
    assert doc == {"value": None, "status": "estimate", "method": "m", "details": {"a": 1.5, "b": [None, 2]}}
    assert theory.Estimate(1.0, "m", certified=True).to_json()["status"] == "certified"


# ---- certified bounds (interval arithmetic)


def test_interval_sin_cos_contain_every_sampled_value() -> None:
    rng = np.random.default_rng(11)
    lo = rng.uniform(-7.0, 7.0, 400)
    hi = lo + rng.uniform(0.0, 4.0, 400)
    box = intervals.Interval(lo, hi)
    t = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, 2001)[None, :]
    for fn, ref in ((intervals.i_sin, np.sin), (intervals.i_cos, np.cos)):
        out = fn(box)
        vals = ref(t)
        assert np.all(out.lo <= vals.min(axis=1)) and np.all(out.hi >= vals.max(axis=1))
        # Tight: within the sampling resolution of the true range.
        assert np.max(vals.min(axis=1) - out.lo) < 1e-5 and np.max(out.hi - vals.max(axis=1)) < 1e-5


def test_interval_products_quotients_and_squares_by_hand() -> None:
    a = intervals.Interval(np.array([-1.0, 2.0]), np.array([3.0, 4.0]))
    b = intervals.Interval(np.array([-2.0, 0.5]), np.array([-1.0, 1.0]))
    prod = intervals.i_mul(a, b)
    np.testing.assert_allclose(prod.lo, [-6.0, 1.0])
    np.testing.assert_allclose(prod.hi, [2.0, 4.0])
    quot = intervals.i_div(a, b)
    np.testing.assert_allclose(quot.lo, [-3.0, 2.0])
    np.testing.assert_allclose(quot.hi, [1.0, 8.0])
    sq = intervals.i_sq(a)
    np.testing.assert_allclose(sq.lo, [0.0, 4.0], atol=1e-300)
    np.testing.assert_allclose(sq.hi, [9.0, 16.0])
    assert np.all(prod.lo <= [-6.0, 1.0]) and np.all(prod.hi >= [2.0, 4.0])  # outward, never inward
    through_zero = intervals.i_inv(intervals.Interval(np.array([-1.0]), np.array([1.0])))
    assert through_zero.lo[0] == -np.inf and through_zero.hi[0] == np.inf


def test_certified_bounds_of_a_pendulum_by_hand() -> None:
    # f = [x2, -sin(x1)], df/dx = [[0, 1], [-cos x1, 0]]: ||df/dx||_2 = max(1, |cos x1|) = 1,
    # sup ||f|| over |x1| <= a <= pi/2, |x2| <= b is sqrt(b^2 + sin(a)^2).
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.Function("pendulum", [x, u], [ca.vertcat(x[1], -ca.sin(x[0]) + 0 * u)])
    a, b = 1.0, 2.0
    cb = intervals.certified_sup(f, np.array([-a, -b, 0.0]), np.array([a, b, 0.0]), 2, {0: 8})
    assert cb.sup_jacobian == pytest.approx(1.0, rel=1e-9) and cb.sup_jacobian >= 1.0
    assert cb.sup_f == pytest.approx(math.sqrt(b**2 + math.sin(a) ** 2), rel=1e-9)
    assert cb.sup_f >= math.sqrt(b**2 + math.sin(a) ** 2)
    np.testing.assert_allclose(cb.entry_bound, [[0.0, 1.0], [1.0, 0.0]], rtol=1e-9)


def test_certified_quadrotor_constants_dominate_dense_sampling() -> None:
    f = dynamics_casadi(VP)
    aset = theory.quadrotor_admissible_set(Limits())
    l_f, m_f = theory.certified_constants(f, aset)
    assert l_f.certified and m_f.certified and l_f.to_json()["status"] == "certified"
    sampled_l = theory.lipschitz_constant(f, aset, samples=20_000, seed=4, refine=2)
    sampled_m = theory.sup_norm(f, aset, samples=20_000, seed=5, refine=2)
    assert sampled_l.to_json()["status"] == "estimate"
    assert sampled_l.value <= l_f.value and sampled_m.value <= m_f.value
    # Not vacuous: within 20 % of the best sampled value (measured 170.2 against 148.3; 217.2 / 214.4).
    assert l_f.value < 1.2 * sampled_l.value and m_f.value < 1.05 * sampled_m.value


def test_covering_box_contains_the_states_and_keeps_positions_pinned() -> None:
    aset = theory.quadrotor_admissible_set(Limits())
    states = np.zeros((3, 12))
    states[0, 7] = 1.28  # tilted past the OCP bound, as between collocation nodes
    states[1, 3] = -16.0
    states[2, 0] = 40.0  # positions are irrelevant to f
    assert not theory.box_contains(aset, states)
    box = theory.covering_box(aset, states, margin=0.02)
    assert theory.box_contains(box, states)
    assert box.state_upper[7] == pytest.approx(1.28 * 1.02) and box.state_lower[3] == pytest.approx(-16.32)
    assert box.state_upper[6] == aset.state_upper[6] and np.all(box.state_upper[:3] == 0)


# ---- Theorem 2 on the cost actually minimised


def test_cost_decrease_condition_by_hand() -> None:
    assert theory.cost_change_bound(2.0, 0.01, 0.1) == pytest.approx(-0.08)
    assert theory.cost_change_bound(2.0, 0.0, 0.1) == pytest.approx(-0.1)  # W = 0: decrease, any gamma
    w = theory.cost_decrease_disturbance_bound(7.0, 3.0, 0.1)
    assert 3.0 * theory.lemma2_deviation(w, 7.0, 0.1) == pytest.approx(0.1)  # L_J dev = dt at the bound
    assert theory.cost_decrease_disturbance_bound(0.0, 2.0, 0.1) == pytest.approx(0.5)
    assert theory.cost_decrease_disturbance_bound(1.0, 0.0, 0.1) == math.inf


def test_cost_decrease_holds_on_the_double_integrator_minimum_time() -> None:
    """J* = t_f* = v + 2 sqrt(x + v^2/2) (u = -1 first) is known in closed form: the bound must hold.

    One cycle flies the optimal u = -1 for dt (J* falls by exactly dt), then a deviation of
    norm dev; J*(x_k+1) <= J*(x_k) - dt + L_J dev with L_J estimated by the package's
    estimator on a grid of the region, and nearly attained along the gradient.
    """
    dt, dev = 0.1, 0.02
    grid = np.array([[x, v] for x in np.linspace(0.8, 2.4, 17) for v in np.linspace(-0.2, 1.2, 15)])
    l_j = theory.final_time_lipschitz(_double_integrator_min_time, grid, step=1e-5).value
    rng = np.random.default_rng(8)
    worst = -math.inf
    for _ in range(200):
        x0 = np.array([rng.uniform(1.0, 2.0), rng.uniform(0.0, 1.0)])
        nominal = np.array([x0[0] + x0[1] * dt - dt**2 / 2, x0[1] - dt])
        assert _double_integrator_min_time(nominal) == pytest.approx(_double_integrator_min_time(x0) - dt)
        direction = rng.standard_normal(2)
        if rng.random() < 0.5:  # half of the draws along the gradient: the worst direction
            direction = _double_integrator_gradient(nominal)
        measured = nominal + dev * direction / np.linalg.norm(direction)
        change = _double_integrator_min_time(measured) - _double_integrator_min_time(x0)
        bound = theory.cost_change_bound(l_j, dev, dt)
        assert change <= bound + 1e-12
        worst = max(worst, change - bound)
    assert worst > -0.2 * l_j * dev  # the bound is nearly attained
