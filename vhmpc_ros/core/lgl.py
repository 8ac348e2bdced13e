"""Legendre-Gauss-Lobatto nodes, weights, differentiation matrix and interpolation.

Thesis Section 3.2: tau_0 = -1, the roots of P'_N, tau_N = 1; weights
w_i = 2 / (N (N+1) P_N(tau_i)^2); the differentiation matrix under eq. 3.9.
"""

from __future__ import annotations

import functools

import numpy as np

MAX_DEGREE = 200


def _check_degree(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"LGL degree must be an integer, got {type(n).__name__}")
    if not 1 <= n <= MAX_DEGREE:
        raise ValueError(f"LGL degree N must be in [1, {MAX_DEGREE}], got {n}")
    return int(n)


def legendre(n: int, x: np.ndarray) -> np.ndarray:
    """Evaluate the Legendre polynomial P_n at x by the three-term recurrence."""
    x = np.asarray(x, float)
    p_prev, p = np.ones_like(x), x.copy()
    if n == 0:
        return p_prev
    for k in range(2, n + 1):
        p_prev, p = p, ((2 * k - 1) * x * p - (k - 1) * p_prev) / k
    return p


@functools.lru_cache(maxsize=64)
def _nodes_cached(n: int) -> np.ndarray:
    # Newton on (1 - x^2) P'_N(x) from the Chebyshev-Gauss-Lobatto points, using
    # the Legendre-Vandermonde recurrence (Canuto et al.; von Winckel's lglnodes).
    x = -np.cos(np.pi * np.arange(n + 1) / n)
    vander = np.zeros((n + 1, n + 1))
    x_old = np.full_like(x, 2.0)
    for _ in range(100):
        if np.max(np.abs(x - x_old)) <= 1e-15:
            break
        x_old = x.copy()
        vander[:, 0] = 1.0
        vander[:, 1] = x
        for k in range(2, n + 1):
            vander[:, k] = ((2 * k - 1) * x * vander[:, k - 1] - (k - 1) * vander[:, k - 2]) / k
        x = x_old - (x * vander[:, n] - vander[:, n - 1]) / ((n + 1) * vander[:, n])
    x[0], x[-1] = -1.0, 1.0
    x.setflags(write=False)
    return x


def lgl_nodes(n: int) -> np.ndarray:
    """Return the N+1 LGL nodes on [-1, 1], ascending.

    Parameters
    ----------
    n : int
        Polynomial degree N >= 1.

    Returns
    -------
    (N+1,) array
        tau_0 = -1 < tau_1 < ... < tau_N = 1; the interior nodes are the roots of P'_N.
    """
    return _nodes_cached(_check_degree(n)).copy()


def lgl_weights(n: int) -> np.ndarray:
    """Return the LGL quadrature weights w_i = 2 / (N (N+1) P_N(tau_i)^2), shape (N+1,)."""
    n = _check_degree(n)
    tau = _nodes_cached(n)
    return 2.0 / (n * (n + 1) * legendre(n, tau) ** 2)


def lgl_diff_matrix(n: int) -> np.ndarray:
    """Return the (N+1, N+1) LGL differentiation matrix D (thesis eq. 3.9).

    ``D @ f(tau)`` equals f'(tau) at the nodes, exactly for polynomials of degree <= N.
    """
    n = _check_degree(n)
    tau = _nodes_cached(n)
    p = legendre(n, tau)
    diff = tau[:, None] - tau[None, :]
    np.fill_diagonal(diff, 1.0)
    d = (p[:, None] / p[None, :]) / diff
    np.fill_diagonal(d, 0.0)
    d[0, 0] = -n * (n + 1) / 4.0
    d[n, n] = n * (n + 1) / 4.0
    return d


def barycentric_weights(nodes: np.ndarray) -> np.ndarray:
    """Return barycentric weights 1 / prod_{k != j}(x_j - x_k), scaled to max 1."""
    nodes = np.asarray(nodes, float)
    diff = nodes[:, None] - nodes[None, :]
    np.fill_diagonal(diff, 1.0)
    # Sum of logs avoids under/overflow of the raw product at high degree.
    sign = np.prod(np.sign(diff), axis=1)
    log_mag = -np.sum(np.log(np.abs(diff)), axis=1)
    return sign * np.exp(log_mag - log_mag.max())


def interpolate(
    nodes: np.ndarray, values: np.ndarray, query: np.ndarray | float, weights: np.ndarray | None = None
) -> np.ndarray:
    """Evaluate the interpolating polynomial through (nodes, values) at query points.

    Parameters
    ----------
    nodes : (n,) array
        Distinct interpolation nodes.
    values : (n,) or (n, m) array
        Values at the nodes.
    query : float or (q,) array
        Evaluation points (inside the nodes' span for a well-conditioned result).
    weights : (n,) array, optional
        Precomputed ``barycentric_weights(nodes)``.

    Returns
    -------
    (q, m) or (q,) array, or a scalar/ (m,) row for a scalar query
        Interpolated values (second barycentric formula; exact at the nodes).
    """
    nodes = np.asarray(nodes, float)
    vals = np.asarray(values, float)
    scalar = np.ndim(query) == 0
    q = np.atleast_1d(np.asarray(query, float))
    if vals.shape[0] != nodes.shape[0]:
        raise ValueError(f"values has {vals.shape[0]} rows for {nodes.shape[0]} nodes")
    lam = barycentric_weights(nodes) if weights is None else weights
    diff = q[:, None] - nodes[None, :]
    exact = diff == 0.0
    diff[exact] = 1.0
    kernel = lam[None, :] / diff
    out = (kernel @ vals.reshape(nodes.shape[0], -1)) / kernel.sum(axis=1, keepdims=True)
    rows, cols = np.nonzero(exact)
    out[rows] = vals.reshape(nodes.shape[0], -1)[cols]
    out = out.reshape((q.shape[0],) + vals.shape[1:])
    return out[0] if scalar else out
