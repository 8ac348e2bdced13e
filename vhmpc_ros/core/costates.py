"""Costate and Hamiltonian estimates of an LGL pseudospectral solution (covector mapping).

The KKT multipliers nu_i of the collocation constraints of one LGL phase give the
costate lambda_i = -nu_i / w_i. At the interior nodes they satisfy the discrete
costate equation exactly,

    (2/T) (D lambda)_i + f_x(i)' lambda_i + L_x(i) + (2 / (T w_i)) mu_x,i = 0,

(mu_x the multipliers of active state bounds), together with dH/du = 0 at every node
(plus the input-bound multipliers) and, for a free duration, sum_i w_i H_i = 0. The
interior equations leave a family of solutions: 12(N+1) unknowns, 12(N-1) equations,
whose extra directions alternate from node to node (the known null space of the LGL
discrete costate system, Garg et al. 2010). The end-node costate equations, which the
LGL KKT system does not impose when the end states are pinned, would close it.

``fitted_costates`` picks from that family, by least squares, the member that best
satisfies the end-node costate equations, dH/du = 0, sum_i w_i H_i = 0 and the
continuity of the costates of the states not pinned at the knots between phases.

On a constrained arc (a state riding its bound at consecutive nodes, ``PhaseKkt.
bound_side``) the KKT's bound multipliers are as poorly determined as the costates: the
bound is imposed at the nodes only, and their discrete density 2 mu_i / (T w_i)
alternates from node to node (on the thesis mission's tilt-bound arcs, between about 0.1
and 1.4 at alternate nodes), dragging the costates and H along. There the fit re-estimates the
density d_i of the bound's multiplier measure together with the costates: the interior
equations then read (2/T)(D lambda)_i + f_x' lambda_i + L_x + d_i = 0 with d_i free but
of the sign the bound asks for (>= 0 at an upper bound, <= 0 at a lower one, the
continuous problem's multiplier measure), and the end-node equations of the arc get
their d_i too (a bounded least-squares problem). Nothing asks d to be smooth: on the
mission's long arcs it comes out 3-10 times less alternating than the KKT's
(``planning.tilt_bound_multiplier``), on an analytic constrained arc it is the exact
density (test/test_costates.py).
``raw_costates`` is -nu/w as it comes. ``hamiltonian`` evaluates H = L + lambda' f.
Everything here is numpy (and scipy's lsq_linear) on per-phase tables, so it is tested
on problems whose costates are known in closed form.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import lsq_linear

from vhmpc_ros.core.lgl import lgl_diff_matrix, lgl_weights

# Least-squares weights of the closing equations (rows in the units of each equation).
END_EQUATION_WEIGHT = 1.0
STATIONARITY_WEIGHT = 1.0
WEIGHTED_SUM_WEIGHT = 100.0  # sum w H = 0 holds for the raw multipliers to solver tolerance: keep it
KNOT_CONTINUITY_WEIGHT = 1.0
NULL_SPACE_RTOL = 1e-9  # singular values below this fraction of the largest span the family
BOUNDED_FIT_TOL = 1e-12  # lsq_linear's tolerance when bound densities are re-estimated


@dataclasses.dataclass(frozen=True)
class PhaseKkt:
    """One LGL phase of a solved NLP: the primal values and the multipliers at its nodes.

    Shapes: N+1 nodes, nx states, nu inputs. The multiplier sign convention is
    CasADi's (the Lagrangian is cost + nu' g + mu' z), with the collocation residual
    g_i = sum_j D_ij x_j - (T/2) f(x_i, u_i).
    """

    duration_s: float
    states: np.ndarray  # (N+1, nx)
    controls: np.ndarray  # (N+1, nu)
    collocation_mult: np.ndarray  # (N+1, nx) nu_i
    state_bound_mult: np.ndarray  # (N+1, nx) mu_x,i (zero where no bound is active)
    input_bound_mult: np.ndarray  # (N+1, nu) mu_u,i
    rhs: np.ndarray  # (N+1, nx) f(x_i, u_i)
    jac_x: np.ndarray  # (N+1, nx, nx) df/dx
    jac_u: np.ndarray  # (N+1, nx, nu) df/du
    running: np.ndarray  # (N+1,) L(x_i, u_i)
    running_grad_u: np.ndarray  # (N+1, nu) dL/du
    running_grad_x: np.ndarray | None = None  # (N+1, nx) dL/dx (None: L does not depend on x)
    # Inputs held fixed over the phase (e.g. the thrust at a bound on a bang arc): their
    # stationarity dH/du_j = 0 is no condition (the minimum principle asks only its sign).
    held_inputs: tuple[int, ...] = ()
    # (N+1, nx): +1 where the node lies on an arc with the state at its upper bound, -1 at
    # its lower bound, 0 elsewhere (None: nowhere). ``fit_costates`` re-estimates the bound
    # multiplier's density there.
    bound_side: np.ndarray | None = None

    @property
    def degree(self) -> int:
        """Return N."""
        return int(self.states.shape[0] - 1)

    @property
    def nx(self) -> int:
        """Return the state dimension."""
        return int(self.states.shape[1])

    @property
    def weights(self) -> np.ndarray:
        """Return the LGL weights w_i."""
        return lgl_weights(self.degree)


def raw_costates(phase: PhaseKkt) -> np.ndarray:
    """Return lambda_i = -nu_i / w_i, shape (N+1, nx)."""
    return -phase.collocation_mult / phase.weights[:, None]


def hamiltonian(phase: PhaseKkt, costates: np.ndarray) -> np.ndarray:
    """Return H_i = L_i + lambda_i' f_i at every node, shape (N+1,)."""
    return phase.running + np.sum(costates * phase.rhs, axis=1)


def weighted_mean(phase: PhaseKkt, values: np.ndarray) -> float:
    """Return sum_i w_i v_i / sum_i w_i (the quadrature mean over the phase)."""
    w = phase.weights
    return float(w @ values / np.sum(w))


def costate_residual(phase: PhaseKkt, costates: np.ndarray, nodes: Sequence[int] | None = None) -> np.ndarray:
    """Return the costate equation residual at the given nodes (all by default), shape (m, nx).

    (2/T)(D lambda)_i + f_x(i)' lambda_i + L_x(i) + 2 mu_x,i / (T w_i): zero at the
    interior nodes for the raw multipliers; at the end nodes the continuous costate
    equation without the (pinned-state) bound multipliers.
    """
    matrix, offset = _costate_rows(phase, range(phase.degree + 1) if nodes is None else nodes)
    return (matrix @ costates.ravel() - offset).reshape(-1, phase.nx)


@dataclasses.dataclass(frozen=True)
class CostateFit:
    """The fitted costates of consecutive phases and the bound-multiplier densities behind them."""

    costates: list[np.ndarray]  # per phase (N+1, nx)
    # Per phase (N+1, nx): the density of the state-bound multiplier in the costate
    # equations, 2 mu_i / (T w_i) from the KKT at the interior nodes, re-estimated where
    # ``bound_side`` is set (end nodes included there), 0 elsewhere at the end nodes.
    bound_density: list[np.ndarray]
    reestimated: int  # how many (node, state) densities were re-estimated
    note: str = ""  # why nothing was re-estimated although bounds were marked (empty: it was, or none were)


def fitted_costates(phases: Sequence[PhaseKkt], **options: Any) -> list[np.ndarray]:
    """Return ``fit_costates(phases, **options).costates`` (the costates alone)."""
    return fit_costates(phases, **options).costates


def fit_costates(
    phases: Sequence[PhaseKkt],
    continuous: Sequence[int] = (),
    free_duration: bool = True,
    end_weight: float = END_EQUATION_WEIGHT,
    stationarity_weight: float = STATIONARITY_WEIGHT,
    knot_continuous: Sequence[Sequence[int]] | None = None,
    reestimate_bounds: bool = True,
) -> CostateFit:
    """Return the costates of the interior-equation family that best close the system.

    Parameters
    ----------
    phases : consecutive phases of one solution.
    continuous : state indices whose costate is continuous across the knots between
        phases (the states not pinned there), enforced in the least-squares sense.
    free_duration : the phase durations are free, so sum_i w_i H_i = 0 is a condition.
    end_weight, stationarity_weight : least-squares weights of the end-node costate
        equations and of dH/du + mu_u = 0 (only their ratio matters much).
    knot_continuous : per knot (len(phases) - 1 entries), the state indices continuous
        there; overrides ``continuous`` (a knot inside a phase of a mission, where no
        state is pinned, has all of them).
    reestimate_bounds : re-estimate the bound multipliers' density where a phase's
        ``bound_side`` is set (False: take the KKT's everywhere).

    Returns
    -------
    CostateFit
        lambda = lambda_raw + Z c - C^+ E (d - d_kkt) per phase: Z spans the null space
        of the interior costate equations C, E places the re-estimated densities d in
        their rows (none without ``bound_side``). c and d minimise the weighted
        residuals of the end-node costate equations, dH/du + mu_u = 0, sum w H = 0 and
        the knot continuity, with d of the bound's sign (a bounded least-squares problem;
        plain least squares when nothing is re-estimated).
    """
    if knot_continuous is not None and len(knot_continuous) != len(phases) - 1:
        raise ValueError(f"knot_continuous needs {len(phases) - 1} entries, got {len(knot_continuous)}")
    raws = [raw_costates(p).ravel() for p in phases]
    sides = [_bound_entries(p) if reestimate_bounds else np.zeros((0, 3), int) for p in phases]
    bases = [_fit_basis(p, e) for p, e in zip(phases, sides)]
    offsets = np.concatenate([[0], np.cumsum([z.shape[1] for z in bases])]).astype(int)
    n_var = int(offsets[-1])
    lower, upper = np.full(n_var, -np.inf), np.full(n_var, np.inf)
    kkt_density = [_kkt_density(p) for p in phases]
    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []

    def add(k: int, matrix: np.ndarray, target: np.ndarray, weight: float) -> None:
        block = np.zeros((matrix.shape[0], n_var))
        block[:, offsets[k] : offsets[k + 1]] = weight * matrix @ bases[k]
        rows.append(block)
        rhs.append(weight * (target - matrix @ raws[k]))

    for k, p in enumerate(phases):
        n_free = bases[k].shape[1] - len(sides[k])  # the null-space coefficients come first
        end_m, end_b = _costate_rows(p, (0, p.degree))
        end_block = np.zeros((end_m.shape[0], n_var))
        end_block[:, offsets[k] : offsets[k + 1]] = end_m @ bases[k]
        for j, (i, c, side) in enumerate(sides[k]):
            col = offsets[k] + n_free + j
            d0 = kkt_density[k][i, c]
            # d = d0 + e, with e the variable: d >= 0 at an upper bound, <= 0 at a lower one.
            if side > 0:
                lower[col] = -d0
            else:
                upper[col] = -d0
            if i in (0, p.degree):  # the end-node equation of the arc gets its density too
                end_block[(0 if i == 0 else 1) * p.nx + c, col] += 1.0
        rows.append(end_weight * end_block)
        rhs.append(end_weight * (end_b - end_m @ raws[k]))
        stat_m, stat_b = _stationarity_rows(p)
        add(k, stat_m, stat_b, stationarity_weight)
        if free_duration:
            w = p.weights
            add(k, (w[:, None] * p.rhs).reshape(1, -1), np.array([-w @ p.running]), WEIGHTED_SUM_WEIGHT)
    for k in range(len(phases) - 1):
        a = phases[k]
        for c in continuous if knot_continuous is None else knot_continuous[k]:
            end, start = a.degree * a.nx + c, c
            row = np.zeros((1, n_var))
            row[0, offsets[k] : offsets[k + 1]] = KNOT_CONTINUITY_WEIGHT * bases[k][end]
            row[0, offsets[k + 1] : offsets[k + 2]] = -KNOT_CONTINUITY_WEIGHT * bases[k + 1][start]
            rows.append(row)
            rhs.append(KNOT_CONTINUITY_WEIGHT * np.array([raws[k + 1][start] - raws[k][end]]))
    if not rows or n_var == 0:
        coef = np.zeros(n_var)
    elif np.all(np.isinf(lower)) and np.all(np.isinf(upper)):
        coef, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    else:
        bounded = lsq_linear(
            np.vstack(rows), np.concatenate(rhs), bounds=(lower, upper), method="bvls", tol=BOUNDED_FIT_TOL
        )
        if not bounded.success:  # keep the KKT's densities rather than an unconverged fit
            kept = fit_costates(
                phases, continuous, free_duration, end_weight, stationarity_weight, knot_continuous, False
            )
            return dataclasses.replace(
                kept, note=f"bounded fit failed ({bounded.message}): KKT densities kept"
            )
        coef = bounded.x
    costates, densities = [], []
    for k, (raw, z, p) in enumerate(zip(raws, bases, phases)):
        part = coef[offsets[k] : offsets[k + 1]]
        costates.append((raw + z @ part).reshape(p.degree + 1, p.nx))
        density = kkt_density[k].copy()
        n_free = z.shape[1] - len(sides[k])
        for j, (i, c, _) in enumerate(sides[k]):
            density[i, c] += part[n_free + j]
        densities.append(density)
    return CostateFit(costates, densities, int(sum(len(e) for e in sides)))


def _bound_entries(phase: PhaseKkt) -> np.ndarray:
    """Return the (node, state, side) rows where ``phase.bound_side`` is set, shape (m, 3)."""
    if phase.bound_side is None:
        return np.zeros((0, 3), int)
    side = np.asarray(phase.bound_side, int).reshape(phase.degree + 1, phase.nx)
    nodes, states = np.nonzero(side)
    return np.column_stack([nodes, states, side[nodes, states]]).astype(int)


def _kkt_density(phase: PhaseKkt) -> np.ndarray:
    """Return 2 mu_x,i / (T w_i) at the interior nodes and 0 at the end nodes, shape (N+1, nx)."""
    density = 2.0 * phase.state_bound_mult / (phase.duration_s * phase.weights[:, None])
    density[[0, -1]] = 0.0
    return density


def _fit_basis(phase: PhaseKkt, entries: np.ndarray) -> np.ndarray:
    """Return [Z | P]: the interior null space and, per re-estimated density, the costate change it makes.

    A density changed by e at an interior node's row changes the interior equations'
    right-hand side by -e; P = -C^+ E gives the costate that absorbs it (C has full row
    rank). At an end node the density enters no interior equation (its column is 0).
    """
    basis = _interior_null_space(phase)
    if len(entries) == 0:
        return basis
    matrix, _ = _costate_rows(phase, range(1, phase.degree))
    shift = np.zeros((matrix.shape[0], len(entries)))
    for j, (i, c, _) in enumerate(entries):
        if 0 < i < phase.degree:
            shift[(i - 1) * phase.nx + c, j] = 1.0
    return np.hstack([basis, -np.linalg.pinv(matrix) @ shift])


def smoothed_costates(costates: np.ndarray) -> np.ndarray:
    """Return the 1/4-1/2-1/4 average of neighbouring nodes (end nodes kept), PSOPT's smoothing."""
    out = np.array(costates, float)
    out[1:-1] = 0.25 * costates[:-2] + 0.5 * costates[1:-1] + 0.25 * costates[2:]
    return out


def _costate_rows(phase: PhaseKkt, nodes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Return (M, b) with M vec(lambda) - b the costate residual at ``nodes``."""
    n1, nx = phase.degree + 1, phase.nx
    d = lgl_diff_matrix(phase.degree)
    w = phase.weights
    t = phase.duration_s
    nodes = list(nodes)
    matrix = np.zeros((len(nodes) * nx, n1 * nx))
    offset = np.zeros(len(nodes) * nx)
    eye = np.eye(nx)
    for r, i in enumerate(nodes):
        block = slice(r * nx, (r + 1) * nx)
        matrix[block] = np.kron((2.0 / t) * d[i], eye)
        matrix[block, i * nx : (i + 1) * nx] += phase.jac_x[i].T
        if phase.running_grad_x is not None:
            offset[block] -= phase.running_grad_x[i]
        if 0 < i < phase.degree:
            offset[block] -= 2.0 * phase.state_bound_mult[i] / (t * w[i])
    return matrix, offset


def _stationarity_rows(phase: PhaseKkt) -> tuple[np.ndarray, np.ndarray]:
    """Return (M, b) with M vec(lambda) - b = dH/du + 2 mu_u / (T w) at every node (held inputs left out)."""
    n1, nx, nu = phase.degree + 1, phase.nx, phase.controls.shape[1]
    w = phase.weights
    matrix = np.zeros((n1 * nu, n1 * nx))
    offset = np.zeros(n1 * nu)
    for i in range(n1):
        matrix[i * nu : (i + 1) * nu, i * nx : (i + 1) * nx] = phase.jac_u[i].T
        offset[i * nu : (i + 1) * nu] = -phase.running_grad_u[i] - 2.0 * phase.input_bound_mult[i] / (
            phase.duration_s * w[i]
        )
    keep = np.array([j not in phase.held_inputs for j in range(nu)] * n1)
    return matrix[keep], offset[keep]


def switching_function(phase: PhaseKkt, costates: np.ndarray, input_index: int = 0) -> np.ndarray:
    """Return dH/du_j = dL/du_j + lambda' df/du_j at every node, shape (N+1,).

    Where u_j sits at its upper bound the minimum principle needs it <= 0, at its lower
    bound >= 0 (H would fall if u_j moved inside).
    """
    return phase.running_grad_u[:, input_index] + np.einsum(
        "ix,ix->i", costates, phase.jac_u[:, :, input_index]
    )


def _interior_null_space(phase: PhaseKkt) -> np.ndarray:
    """Return an orthonormal basis (n1 nx, m) of the null space of the interior costate rows."""
    matrix, _ = _costate_rows(phase, range(1, phase.degree))
    if matrix.shape[0] == 0:
        return np.eye(matrix.shape[1])
    _, sv, vt = np.linalg.svd(matrix)
    rank = int(np.sum(sv > NULL_SPACE_RTOL * sv[0]))
    return vt[rank:].T


@dataclasses.dataclass(frozen=True)
class BangArc:
    """A run of consecutive nodes where one input sits at a bound, and H's level on it."""

    first: int  # node indices, inclusive
    last: int
    at_upper: bool
    mean: float  # mean of H over the run
    max_deviation: float  # max |H_i - mean| over the run


def bang_arcs(
    values: np.ndarray,
    lower: float,
    upper: float,
    hamiltonian_values: np.ndarray,
    rtol: float = 1e-3,
) -> list[BangArc]:
    """Return the runs of nodes where ``values`` is at ``lower`` or ``upper``, with H's level on each.

    Parameters
    ----------
    values : (N+1,) one input at the nodes of a phase (e.g. the thrust).
    lower, upper : its bounds.
    hamiltonian_values : (N+1,) H at the same nodes.
    rtol : a node is at a bound within rtol (upper - lower).

    Returns
    -------
    list of BangArc
        In node order; nodes strictly between the bounds (where the input switches,
        if it is bang-bang) belong to no arc.
    """
    tol = rtol * (upper - lower)
    side = np.where(values >= upper - tol, 1, np.where(values <= lower + tol, -1, 0))
    arcs: list[BangArc] = []
    start = 0
    for i in range(1, len(values) + 1):
        if i < len(values) and side[i] == side[start]:
            continue
        if side[start] != 0:
            run = np.asarray(hamiltonian_values[start:i], float)
            mean = float(np.mean(run))
            arcs.append(BangArc(start, i - 1, bool(side[start] > 0), mean, float(np.max(np.abs(run - mean)))))
        start = i
    return arcs
