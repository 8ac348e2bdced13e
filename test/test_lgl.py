"""LGL nodes, weights, differentiation matrix and interpolation against numerical oracles."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import legendre as npleg
from numpy.polynomial import polynomial as nppoly

from vhmpc_ros.core.lgl import (
    MAX_DEGREE,
    barycentric_weights,
    interpolate,
    legendre,
    lgl_diff_matrix,
    lgl_nodes,
    lgl_weights,
)

DEGREES = [1, 2, 3, 4, 5, 8, 12, 16, 20, 31, 40]


def _random_poly(rng: np.random.Generator, degree: int) -> np.ndarray:
    return rng.normal(size=degree + 1)


@pytest.mark.parametrize("n", DEGREES)
def test_nodes_are_ends_and_roots_of_legendre_derivative(n: int) -> None:
    tau = lgl_nodes(n)
    assert tau.shape == (n + 1,)
    assert tau[0] == -1.0 and tau[-1] == 1.0
    assert np.all(np.diff(tau) > 0)
    np.testing.assert_allclose(tau, -tau[::-1], atol=1e-15)  # symmetric about 0
    if n >= 2:
        dpn = npleg.legder(np.eye(n + 1)[n])  # P'_N in the Legendre basis
        np.testing.assert_allclose(npleg.legval(tau[1:-1], dpn), 0.0, atol=1e-11 * n**2)


@pytest.mark.parametrize("n", DEGREES)
def test_weights_match_the_closed_form_and_sum_to_two(n: int) -> None:
    w = lgl_weights(n)
    tau = lgl_nodes(n)
    pn = npleg.legval(tau, np.eye(n + 1)[n])
    np.testing.assert_allclose(w, 2.0 / (n * (n + 1) * pn**2), rtol=1e-12)
    assert np.all(w > 0)
    assert np.sum(w) == pytest.approx(2.0, abs=1e-13)


@pytest.mark.parametrize("n", DEGREES)
def test_quadrature_is_exact_to_degree_2n_minus_1(n: int) -> None:
    tau, w = lgl_nodes(n), lgl_weights(n)
    for k in range(2 * n):
        exact = 2.0 / (k + 1) if k % 2 == 0 else 0.0
        assert w @ tau**k == pytest.approx(exact, abs=1e-13), f"x^{k}"


@pytest.mark.parametrize("n", [2, 3, 5, 8, 12])
def test_quadrature_is_not_exact_at_degree_2n(n: int) -> None:
    """The LGL rule has degree 2N-1: x^(2N) is where it stops being exact."""
    tau, w = lgl_nodes(n), lgl_weights(n)
    assert abs(w @ tau ** (2 * n) - 2.0 / (2 * n + 1)) > 1e-9  # far above round-off (1e-15)


@pytest.mark.parametrize("n", DEGREES)
def test_diff_matrix_is_exact_for_polynomials_up_to_degree_n(n: int) -> None:
    rng = np.random.default_rng(n)
    tau, d = lgl_nodes(n), lgl_diff_matrix(n)
    for degree in range(n + 1):
        c = _random_poly(rng, degree)
        np.testing.assert_allclose(
            d @ nppoly.polyval(tau, c), nppoly.polyval(tau, nppoly.polyder(c)), atol=1e-11 * n**2
        )


@pytest.mark.parametrize("n", [2, 4, 8])
def test_diff_matrix_is_not_exact_beyond_degree_n(n: int) -> None:
    tau, d = lgl_nodes(n), lgl_diff_matrix(n)
    err = d @ tau ** (n + 1) - (n + 1) * tau**n
    assert np.max(np.abs(err)) > 1e-3


def test_diff_matrix_annihilates_constants_and_has_the_corner_entries() -> None:
    for n in DEGREES:
        d = lgl_diff_matrix(n)
        np.testing.assert_allclose(d @ np.ones(n + 1), 0.0, atol=1e-11 * n**2)
        assert d[0, 0] == pytest.approx(-n * (n + 1) / 4)
        assert d[n, n] == pytest.approx(n * (n + 1) / 4)


def test_summation_by_parts_identity() -> None:
    """W D + D' W = diag(-1, 0, ..., 0, 1): the discrete integration by parts of LGL."""
    for n in [3, 8, 16]:
        w, d = np.diag(lgl_weights(n)), lgl_diff_matrix(n)
        b = np.zeros((n + 1, n + 1))
        b[0, 0], b[n, n] = -1.0, 1.0
        np.testing.assert_allclose(w @ d + d.T @ w, b, atol=1e-12)


def _smooth(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An entire, non-polynomial function and its derivative."""
    return np.exp(x) * np.sin(5 * x), np.exp(x) * (np.sin(5 * x) + 5 * np.cos(5 * x))


def test_spectral_convergence_of_derivative_quadrature_and_interpolation() -> None:
    """Errors fall geometrically with N (straight line on a log scale) down to round-off."""
    degrees = np.arange(4, 29, 4)
    exact_integral = (np.e * (np.sin(5) - 5 * np.cos(5)) - np.exp(-1) * (-np.sin(5) - 5 * np.cos(5))) / 26
    x_test = np.linspace(-1, 1, 201)
    f_test, _ = _smooth(x_test)
    deriv_err, quad_err, interp_err = [], [], []
    for n in degrees:
        tau = lgl_nodes(n)
        f, df = _smooth(tau)
        deriv_err.append(np.max(np.abs(lgl_diff_matrix(n) @ f - df)))
        quad_err.append(abs(lgl_weights(n) @ f - exact_integral))
        interp_err.append(np.max(np.abs(interpolate(tau, f, x_test) - f_test)))
    for name, err in [("derivative", deriv_err), ("quadrature", quad_err), ("interpolation", interp_err)]:
        err = np.asarray(err)
        assert err[-1] < 1e-10, (name, err)
        # Every +4 in N gains at least a factor 30 until round-off (1e-11) is reached.
        for a, b in zip(err[:-1], err[1:]):
            assert b < max(a / 30.0, 1e-11), (name, err)
    # Geometric, not algebraic: log10(error) falls at least 0.5 per unit of N on average.
    above = np.asarray(deriv_err) > 1e-10
    slope = np.polyfit(degrees[above], np.log10(np.asarray(deriv_err)[above]), 1)[0]
    assert slope < -0.5


@pytest.mark.parametrize("bad", [0, -1, MAX_DEGREE + 1])
def test_degree_out_of_range_is_refused(bad: int) -> None:
    for fn in (lgl_nodes, lgl_weights, lgl_diff_matrix):
        with pytest.raises(ValueError, match="degree N"):
            fn(bad)


@pytest.mark.parametrize("bad", [2.0, 2.5, "3", True, None])
def test_degree_of_wrong_type_is_refused(bad: object) -> None:
    for fn in (lgl_nodes, lgl_weights, lgl_diff_matrix):
        with pytest.raises(TypeError, match=f"must be an integer, got {type(bad).__name__}$"):
            fn(bad)  # type: ignore[arg-type]


def test_the_largest_degree_is_accepted() -> None:
    tau = lgl_nodes(MAX_DEGREE)
    assert tau.shape == (MAX_DEGREE + 1,) and tau[0] == -1.0 and tau[-1] == 1.0
    assert np.all(np.diff(tau) > 0)


def test_nodes_are_returned_as_fresh_copies() -> None:
    tau = lgl_nodes(6)
    tau[0] = 5.0
    assert lgl_nodes(6)[0] == -1.0


def test_legendre_recurrence_matches_numpy() -> None:
    x = np.linspace(-1, 1, 11)
    for n in range(8):
        np.testing.assert_allclose(legendre(n, x), npleg.legval(x, np.eye(n + 1)[n]), atol=1e-14)


def test_legendre_of_integer_points_is_a_float_array() -> None:
    """Points given as integers still give floats (P_1 at integers is not truncated)."""
    for n in (0, 1, 2):
        out = legendre(n, np.array([-1, 0, 1]))
        assert out.dtype == np.float64
        np.testing.assert_allclose(out, npleg.legval([-1.0, 0.0, 1.0], np.eye(n + 1)[n]))


@pytest.mark.parametrize("n", [1, 4, 9, 20])
def test_interpolation_is_exact_at_the_nodes(n: int) -> None:
    rng = np.random.default_rng(100 + n)
    tau = lgl_nodes(n)
    values = rng.normal(size=(n + 1, 3))
    np.testing.assert_array_equal(interpolate(tau, values, tau), values)
    np.testing.assert_array_equal(interpolate(tau, values, float(tau[2 % (n + 1)])), values[2 % (n + 1)])


@pytest.mark.parametrize("n", [2, 5, 10, 20])
def test_interpolation_is_exact_for_polynomials_up_to_degree_n(n: int) -> None:
    rng = np.random.default_rng(200 + n)
    tau = lgl_nodes(n)
    c = _random_poly(rng, n)
    q = rng.uniform(-1, 1, size=50)
    np.testing.assert_allclose(interpolate(tau, nppoly.polyval(tau, c), q), nppoly.polyval(q, c), atol=1e-11)
    w = barycentric_weights(tau)
    np.testing.assert_allclose(
        interpolate(tau, nppoly.polyval(tau, c), q, weights=w), nppoly.polyval(q, c), atol=1e-11
    )


def test_interpolation_shapes_and_guards() -> None:
    tau = lgl_nodes(4)
    vals = np.arange(5.0 * 2).reshape(5, 2)
    assert interpolate(tau, vals, 0.3).shape == (2,)
    assert interpolate(tau, vals, np.array([0.1, 0.2, 0.3])).shape == (3, 2)
    assert interpolate(tau, vals[:, 0], np.array([0.1, 0.2])).shape == (2,)
    assert np.ndim(interpolate(tau, vals[:, 0], 0.1)) == 0
    with pytest.raises(ValueError, match="values has 4 rows for 5 nodes"):
        interpolate(tau, vals[:4], 0.0)
    with pytest.raises(ValueError, match="values has 3 rows for 5 nodes"):
        interpolate(tau, vals[:3, 0], 0.0)


def test_precomputed_weights_are_used_not_recomputed(monkeypatch: pytest.MonkeyPatch) -> None:
    """The trajectory evaluates plans with cached weights: interpolate must not rebuild them."""
    from vhmpc_ros.core import lgl

    tau = lgl_nodes(5)
    w = barycentric_weights(tau)
    expected = interpolate(tau, tau**3, 0.37)

    def rebuilt(_nodes):
        raise AssertionError("barycentric weights recomputed although given")

    monkeypatch.setattr(lgl, "barycentric_weights", rebuilt)
    assert interpolate(tau, tau**3, 0.37, weights=w) == pytest.approx(expected, abs=1e-15)


def test_barycentric_weights_are_the_classical_ones_up_to_scale() -> None:
    tau = lgl_nodes(7)
    classical = np.array(
        [1.0 / np.prod([tj - tk for k, tk in enumerate(tau) if k != j]) for j, tj in enumerate(tau)]
    )
    w = barycentric_weights(tau)
    np.testing.assert_allclose(w / w[0], classical / classical[0], rtol=1e-12)
    assert np.max(np.abs(w)) == pytest.approx(1.0)
