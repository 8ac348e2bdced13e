"""The constants and bounds of thesis Chapter 4 (Lemmas 1-3, Theorems 1-2), estimated numerically.

Theorem 1 (eq. 4.9): the VH-MPC stays feasible, every re-plan landing within rho of
the target, when the disturbance bound satisfies

    W <= (L_f / L_H) (exp(L_f dt) - 1)^-1 rho,

and Theorem 2: the optimal cost J* decreases between cycles (completion in finite
time) when

    gamma <= (L_t / L_H rho + L_t M dt) / (sup||u|| t*_max).

The thesis gives neither the constants nor how to obtain them. Here:

- ``L_f``, ``M``: sup of ||df/dx||_2 and of ||f||_2 over an explicit admissible box
  of states and inputs, estimated by a dense seeded sample, the box's corners and a
  local maximisation (a lower estimate of the sup), and bounded from above
  (``L_f_certified``, ``M_certified``) by interval arithmetic over a box widened to
  contain every state the nominal flight and its plans visit (``certified_constants``).
- The states for L_H, L_t and L_J are where the MPC re-solves: cycle states of a
  nominal (W = 0) closed-loop flight, each re-solved to tol 1e-8 (``converged_samples``).
- ``L_H`` (Lemma 1): the sensitivity of the position reached at the active target's
  knot to such a state, when the plan's control u*(t) is applied open loop over
  the remaining time: ||S Phi(t_k, t_j)||_2 with Phi the state-transition matrix of
  the variational equation along the model's trajectory and S the position rows;
  the maximum over the sampled states. ``L_H_certified``: Gronwall's exp(L_f T).
- ``L_t`` (Lemma 3) and ``L_J``: the gradient norms of the optimal final time t_f*(x)
  and of the optimal cost J*(x), from finite differences of warm-started re-solves
  at the same states (one-sided at the tilt bound): slopes at one step, not constants.
  ``L_t_certified``, ``L_J_certified``: +inf, proven (``final_time_not_lipschitz``): from
  the final rest state displaced by d every trajectory lasts >= c sqrt(d) (the height is
  a double integrator with bounded acceleration), so Lemma 3 fails there, and on every
  vertical braking arc; ``w_max_decrease_certified`` = 0 follows (Theorem 2' vacuous).
- ``sup_u``: the largest ||u|| over the input box (a vertex: the norm is convex).
- ``t_max_s``: the largest optimal time-to-go met in all those solves.
  ``t_max_certified_s``: J of a certified feasible trajectory (``vhmpc_ros.tools.feasible``),
  which bounds J*(x_0) and so t_f* along the optimal undisturbed flight.
- ``cost_change_bound``, ``cost_decrease_disturbance_bound``: Theorem 2 restated on
  the cost actually minimised, J*(x_k+1) <= J*(x_k) - dt + L_J dev (docs/theory.md);
  the thesis' gamma bound (``gamma_bound``) is necessary for its own sufficient condition.

Each ``Estimate`` says whether it is ``certified`` (a proven upper bound) or an
``estimate`` (sampled).

The generic estimators take any dynamics ``f(x, u)`` (a CasADi Function or a numpy
function of (nx, n) and (nu, n) arrays), so they are tested on systems whose
constants are known in closed form.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from vhmpc_ros.core.json_values import finite_or_none, json_safe
from vhmpc_ros.core.model import dynamics_casadi
from vhmpc_ros.core.params import NX, Config, Limits, Mission, VehicleParams
from vhmpc_ros.core.planning import PlanProgress as Progress  # stage(name), step(count)
from vhmpc_ros.tools.feasible import TIME_PIECES, certified_feasible_trajectory
from vhmpc_ros.tools.intervals import certified_sup

DEFAULT_SAMPLES = 100_000  # dense sample of the admissible box
DEFAULT_REFINE = 8  # local maximisations started from the best sampled points
MAX_CORNERS = 1 << 14  # corners enumerated exactly up to this count, else sampled
DEFAULT_SPEED_MAX_MPS = 15.0  # |v_i| of the admissible box (the thesis plan peaks at 12.5)
DEFAULT_RATE_MAX_RADPS = 10.0  # |p|, |q|, |r| of the box (the nominal first-segment flight peaks at 9.1)
DEFAULT_FD_STEP = 1e-2  # central-difference step of t_f*(x) [SI units of each state]
VARIATIONAL_STEP_S = 0.005  # RK4 step of the variational equation [s]
DEFAULT_CERTIFY_SPLITS = {6: 16, 7: 16, 8: 16}  # pieces of phi, theta, psi for the interval bounds
CERTIFY_MARGIN = 0.02  # the certified box exceeds the visited states by this fraction
PLAN_DENSE_SAMPLES = 60  # per phase, where the sampled plans are checked between nodes

Dynamics = Any  # ca.Function f(x, u) -> xdot, or a numpy callable on column batches


# Why L_t and L_J stay estimates (bounds.json details.not_certified; docs/theory.md, "Not certified").
NOT_CERTIFIED_L_T = (
    "the value is the largest finite-difference slope (step fd_step) at the sampled states, not a Lipschitz "
    "constant: t_f* has none on any neighbourhood of the final rest state (L_t_certified = inf, proven by "
    "the vertical double-integrator relaxation), and for the minimum time (gamma = 0) the same holds on the "
    "vertical braking arcs, whatever their time to go, so no restriction by time to go alone gives a "
    "finite one. A finite constant on the "
    "visited set away from such states would need a certified steering of every nearby state onto the "
    "optimal solution, which is known only numerically at the nodes; not attempted"
)
NOT_CERTIFIED_L_J = (
    "the value is the largest finite-difference slope of J* at the sampled states; J* >= t_f* and J* = 0 at "
    "the final rest state, so J* has no Lipschitz constant on any neighbourhood of it (L_J_certified = inf); "
    "grad J*(x) is the initial costate, and a finite bound away from the rest state would need the same "
    "certified steering as L_t; not attempted"
)


@dataclasses.dataclass(frozen=True)
class Estimate:
    """One estimated constant: its value, how it was obtained, and supporting numbers."""

    value: float
    method: str
    details: dict[str, Any] = dataclasses.field(default_factory=dict)
    certified: bool = False  # a proven upper bound (True) or a sampled estimate (False)

    @property
    def status(self) -> str:
        """Return "certified" or "estimate"."""
        return "certified" if self.certified else "estimate"

    def to_json(self) -> dict[str, Any]:
        """Return {"value", "status", "method", "details"} (the bounds.json entry)."""
        return {
            "value": finite_or_none(self.value),
            "status": self.status,
            "method": self.method,
            "details": json_safe(self.details),
        }


@dataclasses.dataclass(frozen=True)
class AdmissibleSet:
    """A box of states X and inputs U over which Assumption 1's L_f and M are taken."""

    state_lower: np.ndarray  # (nx,)
    state_upper: np.ndarray
    input_lower: np.ndarray  # (nu,)
    input_upper: np.ndarray
    note: str = ""

    def __post_init__(self) -> None:
        for lo, hi, name in (
            (self.state_lower, self.state_upper, "state"),
            (self.input_lower, self.input_upper, "input"),
        ):
            if lo.shape != hi.shape or lo.ndim != 1:
                raise ValueError(f"{name} bounds must be 1-D arrays of one shape")
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                raise ValueError(f"{name} bounds must be finite (use [0, 0] where f does not depend)")
            if np.any(lo > hi):
                raise ValueError(f"{name} bounds need lower <= upper")

    @property
    def nx(self) -> int:
        """Return the state dimension."""
        return int(self.state_lower.shape[0])

    @property
    def nu(self) -> int:
        """Return the input dimension."""
        return int(self.input_lower.shape[0])

    @property
    def lower(self) -> np.ndarray:
        """Return the lower corner of the joint box z = [x; u]."""
        return np.concatenate([self.state_lower, self.input_lower])

    @property
    def upper(self) -> np.ndarray:
        """Return the upper corner of the joint box z = [x; u]."""
        return np.concatenate([self.state_upper, self.input_upper])

    def describe(self) -> dict[str, Any]:
        """Return the box as JSON-ready lists."""
        return {
            "state_lower": self.state_lower.tolist(),
            "state_upper": self.state_upper.tolist(),
            "input_lower": self.input_lower.tolist(),
            "input_upper": self.input_upper.tolist(),
            "note": self.note,
        }


def quadrotor_admissible_set(
    limits: Limits,
    speed_max_mps: float = DEFAULT_SPEED_MAX_MPS,
    rate_max_radps: float = DEFAULT_RATE_MAX_RADPS,
) -> AdmissibleSet:
    """Return the admissible box of the quadrotor model (eq. 2.6).

    Positions are pinned at 0 (f does not depend on them); |v_i| <= speed_max,
    |phi|, |theta| <= tilt_max (the OCP's bound), psi in [-pi, pi], |p|, |q|, |r| <=
    rate_max; the input in its box. The rate bound is not a constraint of the OCP:
    it is the stated range of body rates the plans are expected to stay within.
    """
    if not (speed_max_mps > 0 and rate_max_radps > 0):
        raise ValueError("speed_max_mps and rate_max_radps must be > 0")
    tilt = limits.tilt_max_rad
    upper = np.array([0, 0, 0] + [speed_max_mps] * 3 + [tilt, tilt, math.pi] + [rate_max_radps] * 3, float)
    lower = -upper
    u_lo, u_hi = limits.input_bounds()
    note = (
        f"positions irrelevant to f (pinned at 0); |v_i| <= {speed_max_mps:g} m/s; |phi|,|theta| <= "
        f"{tilt:g} rad; psi in [-pi, pi]; |p|,|q|,|r| <= {rate_max_radps:g} rad/s; u in the input box"
    )
    return AdmissibleSet(lower, upper, u_lo, u_hi, note)


# ---- batch evaluation of f and df/dx


class _BatchModel:
    """f(x, u) and df/dx(x, u) evaluated on batches of points (rows)."""

    def __init__(self, f: Dynamics, nx: int, nu: int) -> None:
        self.nx, self.nu = nx, nu
        if isinstance(f, ca.Function):
            x = ca.SX.sym("x", nx)
            u = ca.SX.sym("u", nu)
            fx = f(x, u)
            self._f = ca.Function("f", [x, u], [fx])
            self._jac = ca.Function("dfdx", [x, u], [ca.jacobian(fx, x)])
            self._numpy = None
        else:
            self._f = self._jac = None
            self._numpy = f
        self._maps: dict[tuple[str, int], ca.Function] = {}

    def _mapped(self, name: str, n: int) -> ca.Function:
        key = (name, n)
        fn = self._maps.get(key)
        if fn is None:
            fn = (self._f if name == "f" else self._jac).map(n)
            self._maps[key] = fn
        return fn

    def rhs(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return f at every row of x (n, nx), u (n, nu): shape (n, nx)."""
        if self._numpy is not None:
            return np.asarray(self._numpy(x.T, u.T), float).reshape(self.nx, -1).T
        return np.asarray(self._mapped("f", x.shape[0])(x.T, u.T)).T

    def jacobian(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return df/dx at every row: shape (n, nx, nx)."""
        n = x.shape[0]
        if self._numpy is not None:
            eps = 1e-6 * np.maximum(1.0, np.abs(x))
            jac = np.empty((n, self.nx, self.nx))
            for i in range(self.nx):
                dx = np.zeros_like(x)
                dx[:, i] = eps[:, i]
                jac[:, :, i] = (self.rhs(x + dx, u) - self.rhs(x - dx, u)) / (2 * eps[:, i : i + 1])
            return jac
        out = np.asarray(self._mapped("jac", n)(x.T, u.T))  # (nx, nx * n): the blocks side by side
        return out.reshape(self.nx, n, self.nx).transpose(1, 0, 2)


def box_corners(
    lower: np.ndarray, upper: np.ndarray, rng: np.random.Generator, max_corners: int = MAX_CORNERS
) -> np.ndarray:
    """Return the vertices of a box (all of them, or a random subset when too many).

    Dimensions of zero width count once. Shape (m, d).
    """
    free = np.flatnonzero(upper > lower)
    if 2**free.size <= max_corners:
        bits = np.array(list(itertools.product((0, 1), repeat=free.size)), float).reshape(-1, free.size)
    else:
        bits = rng.integers(0, 2, size=(max_corners, free.size)).astype(float)
    corners = np.tile(lower, (bits.shape[0], 1))
    corners[:, free] = lower[free] + bits * (upper[free] - lower[free])
    return corners


def _sup_over_box(
    objective: Callable[[np.ndarray], np.ndarray],
    lower: np.ndarray,
    upper: np.ndarray,
    samples: int,
    seed: int,
    refine: int,
    chunk: int = 20_000,
) -> tuple[float, np.ndarray, dict[str, Any]]:
    """Maximise a batch objective over a box: corners, uniform sample, then local ascent."""
    rng = np.random.default_rng(seed)
    corners = box_corners(lower, upper, rng)
    best_vals: list[np.ndarray] = []
    best_pts: list[np.ndarray] = []

    def scan(points: np.ndarray) -> float:
        vals = objective(points)
        order = np.argsort(vals)[::-1][: max(refine, 1)]
        best_vals.append(vals[order])
        best_pts.append(points[order])
        return float(np.max(vals))

    corner_max = max(scan(corners[i : i + chunk]) for i in range(0, corners.shape[0], chunk))
    sample_max = -math.inf
    for start in range(0, samples, chunk):
        n = min(chunk, samples - start)
        sample_max = max(sample_max, scan(lower + rng.random((n, lower.size)) * (upper - lower)))
    vals = np.concatenate(best_vals)
    pts = np.vstack(best_pts)
    order = np.argsort(vals)[::-1]
    best, arg = float(vals[order[0]]), pts[order[0]].copy()
    free = np.flatnonzero(upper > lower)
    refined = best
    if refine > 0 and free.size > 0:
        for idx in order[:refine]:
            z0 = pts[idx]

            def neg(zf: np.ndarray, z0: np.ndarray = z0) -> float:
                z = z0.copy()
                z[free] = zf
                return -float(objective(z[None, :])[0])

            res = minimize(neg, z0[free], method="L-BFGS-B", bounds=list(zip(lower[free], upper[free])))
            if -res.fun > refined:
                refined = -float(res.fun)
                arg = z0.copy()
                arg[free] = res.x
    info = {
        "samples": int(samples),
        "corners": int(corners.shape[0]),
        "seed": int(seed),
        "local_refinements": int(refine if free.size else 0),
        "max_at_corners": corner_max,
        "max_in_sample": sample_max if samples else None,
        "max_after_refinement": refined,
    }
    return max(best, refined), arg, info


def _box_supremum(
    aset: AdmissibleSet,
    pointwise: Callable[[np.ndarray, np.ndarray], np.ndarray],
    samples: int,
    seed: int,
    refine: int,
) -> tuple[float, dict[str, Any]]:
    """Maximise pointwise(x (n, nx), u (n, nu)) -> (n,) over the box; return (value, details)."""

    def objective(z: np.ndarray) -> np.ndarray:
        return pointwise(z[:, : aset.nx], z[:, aset.nx :])

    value, arg, info = _sup_over_box(objective, aset.lower, aset.upper, samples, seed, refine)
    info.update(argmax_x=arg[: aset.nx].tolist(), argmax_u=arg[aset.nx :].tolist())
    return value, info


def _sampling_text(info: dict[str, Any]) -> str:
    return (
        f"over {info['corners']} box corners, {info['samples']} uniform samples (seed {info['seed']}) "
        f"and {info['local_refinements']} L-BFGS-B refinements of the best points"
    )


def lipschitz_constant(
    f: Dynamics,
    aset: AdmissibleSet,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    refine: int = DEFAULT_REFINE,
) -> Estimate:
    """Estimate L_f = sup ||df/dx(x, u)||_2 over the admissible box (Assumption 1).

    Parameters
    ----------
    f : CasADi Function f(x, u) or numpy callable on (nx, n), (nu, n) column batches.
    aset : the box of states and inputs.
    samples : size of the uniform sample (besides the box's corners).
    seed : seed of the sample.
    refine : local maximisations (L-BFGS-B) started from the best points found.

    Returns
    -------
    Estimate
        ``details`` holds the sampling and the maximiser ``argmax_x``, ``argmax_u``.
        The value is a lower estimate of the supremum (exact when it sits at a corner).
    """
    model = _BatchModel(f, aset.nx, aset.nu)
    value, info = _box_supremum(
        aset, lambda x, u: np.linalg.norm(model.jacobian(x, u), ord=2, axis=(1, 2)), samples, seed, refine
    )
    info["box"] = aset.describe()
    return Estimate(value, f"max of the spectral norm ||df/dx||_2 {_sampling_text(info)}", info)


def sup_norm(
    f: Dynamics,
    aset: AdmissibleSet,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    refine: int = DEFAULT_REFINE,
) -> Estimate:
    """Estimate M = sup ||f(x, u)||_2 over the admissible box (Assumption 1); as ``lipschitz_constant``."""
    model = _BatchModel(f, aset.nx, aset.nu)
    value, info = _box_supremum(
        aset, lambda x, u: np.linalg.norm(model.rhs(x, u), axis=1), samples, seed, refine
    )
    return Estimate(value, f"max of ||f(x,u)||_2 {_sampling_text(info)}", info)


def sup_input_norm(input_lower: np.ndarray, input_upper: np.ndarray) -> Estimate:
    """Return sup ||u||_2 over the input box: the farthest vertex, coordinate by coordinate."""
    far = np.maximum(np.abs(np.asarray(input_lower, float)), np.abs(np.asarray(input_upper, float)))
    return Estimate(
        float(np.linalg.norm(far)),
        "exact: ||u||_2 is convex, so its max over the input box is at the vertex max_i |u_i|",
        {"vertex": far.tolist()},
        certified=True,
    )


def certified_constants(
    f: ca.Function, aset: AdmissibleSet, splits: dict[int, int] | None = None
) -> tuple[Estimate, Estimate]:
    """Return certified upper bounds of L_f = sup ||df/dx||_2 and M = sup ||f||_2 over the box.

    Interval arithmetic over the CasADi expressions of f and df/dx (``intervals``) on
    sub-boxes cut along the attitude angles (the only dimensions that enter f
    non-linearly besides products with the rates and the thrust); ||df/dx||_2 is
    bounded by the spectral norm of the entrywise bound of |df/dx| (<= its Frobenius
    norm). Every state and input of the box is covered, so the values dominate every
    sample of ``lipschitz_constant`` and ``sup_norm``.
    """
    splits = dict(DEFAULT_CERTIFY_SPLITS if splits is None else splits)
    cb = certified_sup(f, aset.lower, aset.upper, aset.nx, splits)
    where = f"over {cb.sub_boxes} sub-boxes of the box (pieces per dimension of [x; u]: {cb.splits})"
    details = {"box": aset.describe(), "sub_boxes": cb.sub_boxes, "splits": cb.splits}
    l_f = Estimate(
        cb.sup_jacobian,
        "certified: interval arithmetic on df/dx, ||df/dx||_2 <= ||B||_2 with B the entrywise bound of "
        f"|df/dx| {where}",
        {**details, "frobenius_bound": cb.sup_jacobian_frobenius, "entry_bound": cb.entry_bound.tolist()},
        certified=True,
    )
    m_f = Estimate(
        cb.sup_f,
        f"certified: interval arithmetic on f, ||f||_2 <= ||entrywise bound of |f| ||_2 {where}",
        details,
        certified=True,
    )
    return l_f, m_f


def covering_box(aset: AdmissibleSet, states: np.ndarray, margin: float = CERTIFY_MARGIN) -> AdmissibleSet:
    """Return the box widened (symmetrically, per state) to contain the given states with a margin.

    Positions stay pinned (f does not depend on them); a state dimension is widened
    to (1 + margin) times the largest |x_i| met when that exceeds the box.
    """
    states = np.atleast_2d(np.asarray(states, float))
    reach = np.max(np.abs(states), axis=0) * (1.0 + margin)
    upper = aset.state_upper.copy()
    lower = aset.state_lower.copy()
    widen = np.arange(aset.nx) >= 3  # not the positions
    upper = np.where(widen & (reach > upper), reach, upper)
    lower = np.where(widen & (-reach < lower), -reach, lower)
    note = aset.note + f"; widened to contain the nominal flights' states (margin {margin:g})"
    return AdmissibleSet(lower, upper, aset.input_lower, aset.input_upper, note)


def box_contains(aset: AdmissibleSet, states: np.ndarray) -> bool:
    """Return True when every state (row) lies in the box's state bounds (positions ignored)."""
    states = np.atleast_2d(np.asarray(states, float))[:, 3:]
    return bool(np.all(states >= aset.state_lower[3:]) and np.all(states <= aset.state_upper[3:]))


# ---- Lemma 1: sensitivity of the reached target to the initial state


def transition_matrix(
    f: Dynamics,
    control: Callable[[float], np.ndarray],
    x_start: np.ndarray,
    t_start_s: float,
    t_end_s: float,
    nu: int,
    step_s: float = VARIATIONAL_STEP_S,
    sensitivity: bool = True,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Integrate x' = f(x, u(t)) and Phi' = df/dx Phi from t_start to t_end (RK4).

    Parameters
    ----------
    f : dynamics (CasADi Function or numpy callable on column batches).
    control : u(t), the open-loop input [SI], shape (nu,).
    x_start : (nx,) or (m, nx) start state(s) at t_start, integrated together.
    t_start_s, t_end_s : interval [s].
    nu : input dimension.
    step_s : largest RK4 step [s].
    sensitivity : also integrate the variational equation.

    Returns
    -------
    (x_end, Phi)
        The model's state(s) at t_end, shape of x_start, and the sensitivities
        d x(t_end) / d x(t_start), (nx, nx) or (m, nx, nx) (None without sensitivity).
    """
    x0 = np.asarray(x_start, float)
    x = np.atleast_2d(x0).copy()
    m, nx = x.shape
    model = _BatchModel(f, nx, nu)
    span = float(t_end_s - t_start_s)
    n_steps = max(1, math.ceil(abs(span) / step_s))
    h = span / n_steps
    phi = np.tile(np.eye(nx), (m, 1, 1)) if sensitivity else None

    def deriv(t: float, x: np.ndarray, phi: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        u = np.tile(np.asarray(control(t), float).reshape(1, nu), (m, 1))
        dphi = model.jacobian(x, u) @ phi if phi is not None else None
        return model.rhs(x, u), dphi

    def axpy(a: np.ndarray | None, b: np.ndarray | None, c: float) -> np.ndarray | None:
        return None if a is None else a + c * b

    t = float(t_start_s)
    for _ in range(n_steps):
        k1x, k1p = deriv(t, x, phi)
        k2x, k2p = deriv(t + h / 2, x + h / 2 * k1x, axpy(phi, k1p, h / 2))
        k3x, k3p = deriv(t + h / 2, x + h / 2 * k2x, axpy(phi, k2p, h / 2))
        k4x, k4p = deriv(t + h, x + h * k3x, axpy(phi, k3p, h))
        x = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        if phi is not None:
            phi = phi + h / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
        t += h
    if x0.ndim == 1:
        return x[0], (phi[0] if phi is not None else None)
    return x, phi


@dataclasses.dataclass(frozen=True)
class PlanSample:
    """A state on an optimal plan and what remains of the plan from it."""

    state: np.ndarray  # (nx,) x_j
    time_s: float  # t_j
    target_time_s: float  # t_k: when the plan reaches the active target (end of its first phase)
    control: Callable[[float], np.ndarray]  # u*(t) of the plan
    target: int = 0  # index of the active target in the mission's targets
    plan: Any = None  # the plan from x_j (a Trajectory), if any
    solution: Any = None  # the OcpSolution behind the plan, if any (warm starts)


def reachable_set_lipschitz(
    f: Dynamics,
    samples: Sequence[PlanSample],
    nu: int,
    rows: slice | Sequence[int] = slice(0, 3),
    step_s: float = VARIATIONAL_STEP_S,
    check_radius: float = 1e-4,
    check_directions: int = 4,
    seed: int = 0,
) -> Estimate:
    """Estimate L_H of Lemma 1 as the open-loop sensitivity of the reached target.

    For each sample, Phi = d x(t_k) / d x(t_j) under the plan's control held open
    loop over the remaining time t_k - t_j; the sample's constant is
    ||Phi[rows]||_2 (the rows measure the distance to the target: positions, since
    rho is a position tolerance). L_H is the maximum over the samples. Finite
    perturbations of size ``check_radius`` along the maximising direction and random
    ones check the linearisation.

    Assumptions: the target set is reached through the nominal input (no re-planning
    within the interval), so the estimate bounds how far a perturbed start lands from
    the target, which is the reading of Lemma 1 that the reachable-set Lipschitz
    result for fixed controls gives; re-planning can only shrink the distance.
    """
    rng = np.random.default_rng(seed)
    per_sample, ratios = [], []
    best = -1.0
    for s in samples:
        x_end, phi = transition_matrix(f, s.control, s.state, s.time_s, s.target_time_s, nu, step_s)
        _, sv, vt = np.linalg.svd(phi[rows, :])
        per_sample.append(
            {"target": s.target, "time_s": s.time_s, "remaining_s": s.target_time_s - s.time_s,
             "sensitivity": float(sv[0])}
        )  # fmt: skip
        best = max(best, float(sv[0]))
        if check_radius > 0:
            dirs = np.vstack([vt[0], rng.standard_normal((check_directions, s.state.size))])
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            starts = s.state + check_radius * dirs
            ends, _ = transition_matrix(f, s.control, starts, s.time_s, s.target_time_s, nu, step_s, False)
            ratios.extend((np.linalg.norm((ends - x_end)[:, rows], axis=1) / check_radius).tolist())
    method = (
        "open-loop terminal sensitivity: max over the sampled plan states x_j of ||S Phi(t_k, t_j)||_2, "
        "Phi the state-transition matrix of the variational equation along the model trajectory under "
        "the plan's u*(t) held over the remaining time to the active target t_k, S the position rows"
    )
    details = {
        "samples": len(samples),
        "per_sample": per_sample,
        "finite_perturbation_radius": check_radius,
        "finite_perturbation_max_ratio": max(ratios) if ratios else None,
    }
    return Estimate(best, method, details)


# ---- Lemma 3: Lipschitz constant of the optimal final time


def final_time_lipschitz(
    final_time: Callable[[np.ndarray], float],
    points: np.ndarray,
    step: float | np.ndarray = DEFAULT_FD_STEP,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> Estimate:
    """Estimate L_t = sup ||grad t_f*(x)||_2 over a domain by finite differences at given points.

    Parameters
    ----------
    final_time : t_f*(x) [s]; returns NaN when the solve behind it fails.
    points : (m, nx) states at which the gradient is taken.
    step : difference step, scalar or (nx,) [units of each state].
    lower, upper : (nx,) the domain X (+-inf where unbounded). A central difference
        whose step would leave X is replaced by the one-sided difference inside it.

    Returns
    -------
    Estimate
        ``details["gradients"]`` holds every gradient; coordinates whose solves did
        not succeed are left out of that point's norm and counted in ``failed``.
    """
    points = np.atleast_2d(np.asarray(points, float))
    m, nx = points.shape
    steps = np.broadcast_to(np.asarray(step, float), (nx,))
    lo = np.full(nx, -np.inf) if lower is None else np.asarray(lower, float)
    hi = np.full(nx, np.inf) if upper is None else np.asarray(upper, float)
    grads = np.full((m, nx), np.nan)
    evaluations, failed, one_sided = 0, 0, 0
    for j, x in enumerate(points):
        centre: float | None = None
        for i in range(nx):
            e = np.zeros(nx)
            e[i] = steps[i]
            up_ok, down_ok = x[i] + steps[i] <= hi[i], x[i] - steps[i] >= lo[i]
            if up_ok == down_ok:  # both inside (or both outside: nothing better to do)
                a, b, width = final_time(x + e), final_time(x - e), 2 * steps[i]
                evaluations += 2
            else:
                if centre is None:
                    centre = final_time(x)
                    evaluations += 1
                a, b = (final_time(x + e), centre) if up_ok else (centre, final_time(x - e))
                width = steps[i]
                evaluations += 1
                one_sided += 1
            if math.isfinite(a) and math.isfinite(b):
                grads[j, i] = (a - b) / width
            else:
                failed += 1
    norms = np.sqrt(np.nansum(grads**2, axis=1))
    value = float(np.max(norms)) if m else float("nan")
    method = (
        f"max over {m} states of the 2-norm of the finite-difference gradient of t_f*(x) "
        f"(step {float(np.max(steps)):g}, {evaluations} evaluations)"
    )
    details = {
        "points": m,
        "failed_coordinates": failed,
        "one_sided_coordinates": one_sided,
        "gradient_norms": norms.tolist(),
        "gradients": np.where(np.isfinite(grads), grads, None).tolist(),
    }
    return Estimate(value, method, details)


# ---- the bounds of the two theorems


def lemma2_deviation(disturbance_bound: float, lipschitz_f: float, dt_s: float) -> float:
    """Return (W / L_f)(exp(L_f dt) - 1), the one-cycle deviation bound of Lemma 2 (eq. 4.8)."""
    if lipschitz_f <= 0:
        return disturbance_bound * dt_s
    return disturbance_bound / lipschitz_f * math.expm1(lipschitz_f * dt_s)


def disturbance_bound(lipschitz_f: float, lipschitz_h: float, rho_m: float, dt_s: float) -> float:
    """Return W_max = (L_f / L_H)(exp(L_f dt) - 1)^-1 rho of Theorem 1 (eq. 4.9)."""
    if lipschitz_h <= 0:
        return math.inf
    if lipschitz_f <= 0:
        return rho_m / (lipschitz_h * dt_s)  # the limit L_f -> 0
    return lipschitz_f / lipschitz_h / math.expm1(lipschitz_f * dt_s) * rho_m


def gamma_bound(
    lipschitz_t: float,
    lipschitz_h: float,
    sup_f: float,
    sup_u: float,
    t_max_s: float,
    rho_m: float,
    dt_s: float,
) -> float:
    """Return gamma_max = (L_t / L_H rho + L_t M dt) / (sup||u|| t*_max) of Theorem 2."""
    return (lipschitz_t / lipschitz_h * rho_m + lipschitz_t * sup_f * dt_s) / (sup_u * t_max_s)


def cost_change_bound(lipschitz_j: float, deviation: float, dt_s: float) -> float:
    """Return -dt + L_J dev, an upper bound of J*(x_k+1) - J*(x_k) (docs/theory.md, Theorem 2').

    J* is the optimal cost actually minimised (gamma ||u|| and the torque term
    included), L_J its Lipschitz constant, dev = ||x_k+1 - x^_k+1|| the deviation of
    the measured state from the predicted one. The principle of optimality gives
    J*(x^_k+1) <= J*(x_k) - int_0^dt L dt <= J*(x_k) - dt (L >= 1), and
    J*(x_k+1) <= J*(x^_k+1) + L_J dev. Negative: J* decreases.
    """
    return lipschitz_j * deviation - dt_s


def cost_decrease_disturbance_bound(lipschitz_f: float, lipschitz_j: float, dt_s: float) -> float:
    """Return the W below which Lemma 2 keeps L_J dev < dt: J* decreases every cycle.

    dev = (W / L_f)(exp(L_f dt) - 1), so W < dt L_f / (L_J (exp(L_f dt) - 1));
    dt / (L_J dt) = 1 / L_J in the limit L_f -> 0; inf when L_J = 0.
    """
    if lipschitz_j <= 0:
        return math.inf
    if lipschitz_f <= 0:
        return 1.0 / lipschitz_j
    return dt_s * lipschitz_f / (lipschitz_j * math.expm1(lipschitz_f * dt_s))


def log10_disturbance_bound(lipschitz_f: float, log_lipschitz_h: float, rho_m: float, dt_s: float) -> float:
    """Return log10 W_max of eq. 4.9 with L_H given by its natural log (for L_H = exp(L_f T))."""
    x = lipschitz_f * dt_s
    log_expm1 = x + math.log1p(-math.exp(-x)) if x > 0 else -math.inf
    return (math.log(lipschitz_f) - log_lipschitz_h - log_expm1 + math.log(rho_m)) / math.log(10.0)


# ---- Lemma 3 at a rest target: t_f* and J* are not Lipschitz (docs/theory.md, "L_t and L_J are infinite")

HOLDER_PROBE_DISTANCES_M = (1e-2, 1e-4, 1e-6)  # where bounds.json lists c / sqrt(d)


def vertical_acceleration_range(vehicle: VehicleParams, limits: Limits) -> tuple[float, float]:
    """Return (a_up, a_down) [m/s^2] with -a_down <= z'' <= a_up on every admissible trajectory.

    z'' = (F_z / m) cos(phi) cos(theta) - g with F_min <= F_z <= F_max and |phi|, |theta|
    <= tilt_max < pi/2, so cos(phi) cos(theta) lies in [cos(tilt_max)^2, 1]: a_up = F_max / m - g,
    a_down = g - (F_min / m) cos(tilt_max)^2. Both are attained by level flight when F_min = 0.

    Raises
    ------
    ValueError
        When the thrust cannot lift the vehicle (a_up <= 0) or cannot let it descend (a_down <= 0).
    """
    g, m = vehicle.gravity_mps2, vehicle.mass_kg
    a_up = limits.thrust_max_n / m - g
    a_down = g - limits.thrust_min_n / m * math.cos(limits.tilt_max_rad) ** 2
    if not (a_up > 0 and a_down > 0):
        raise ValueError(f"need F_max > m g > F_min cos(tilt)^2 (a_up {a_up:g}, a_down {a_down:g} m/s^2)")
    return a_up, a_down


def double_integrator_time_constant(accel_up_mps2: float, accel_down_mps2: float) -> float:
    """Return c [s m^-1/2] of the rest-to-rest minimum time c sqrt(d) of z'' in [-a_down, a_up].

    c = sqrt(2 (a_up + a_down) / (a_up a_down)): with z'(0) = z'(T) = 0, |z'(t)| <=
    min(a t, b (T - t)) on the way (a, b the two accelerations in the order used), so
    d <= a b T^2 / (2 (a + b)), the same in either direction; bang-bang attains it.
    """
    a, b = float(accel_up_mps2), float(accel_down_mps2)
    if not (a > 0 and b > 0):
        raise ValueError("both accelerations must be > 0")
    return math.sqrt(2.0 * (a + b) / (a * b))


def horizontal_time_constant(vehicle: VehicleParams, limits: Limits) -> float:
    """Return c4 [s m^-1/4]: from rest to rest over a horizontal d every trajectory lasts >= c4 d^(1/4).

    With I_xx = I_yy the gyroscopic terms only rotate (p, q), so d||(p, q)||/dt <= ||(tau_x, tau_y)|| / I_xx
    <= alpha = sqrt(2) tau_xy,max / I_xx, and ||(p, q)|| <= alpha min(t, T - t) (at rest at both ends). The
    thrust axis b3 = R e3 turns at ||b3'|| = ||(p, q)||, so its angle from the vertical is zeta <= alpha
    min(t, T - t)^2 / 2 and the horizontal acceleration (F_z / m) sin(zeta) is at most A min(t, T - t)^2,
    A = (F_max / m) alpha / 2. With the velocity zero at both ends, d <= 2 int_0^(T/2) int_0^t A s^2 ds dt
    = A T^4 / 96, so T >= (96 d / A)^(1/4).

    Raises
    ------
    ValueError
        When I_xx != I_yy (the bound uses the symmetry).
    """
    i_xx, i_yy = vehicle.inertia_xx_kgm2, vehicle.inertia_yy_kgm2
    if i_xx != i_yy:
        raise ValueError(f"the horizontal bound needs I_xx = I_yy, got {i_xx:g} and {i_yy:g} kg m^2")
    alpha = math.sqrt(2.0) * limits.torque_xy_max_nm / i_xx
    accel = limits.thrust_max_n / vehicle.mass_kg * alpha / 2.0
    return (96.0 / accel) ** 0.25


def braking_arc_minimum_time(
    speed_mps: float, closer_m: float, accel_up_mps2: float, accel_down_mps2: float
) -> tuple[float, float]:
    """Return (T_base, T_closer) [s], the minimum times of z'' in [-a_down, a_up] to rest at z = 0.

    The base state descends at ``speed_mps`` v from the height v^2 / (2 a_up), where full
    braking stops it exactly at 0: T_base = v / a_up. The other starts ``closer_m`` delta
    lower at the same speed: it overshoots, and T_closer = v / a_up + c sqrt(delta)
    (``double_integrator_time_constant``). Proof of the lower bound for any admissible
    trajectory: z'(t) <= min(-v + a_up t, a_down (T - t)), and the integral of that
    minimum, which grows with T, equals the height to lose exactly at T_closer.
    """
    v, delta = float(speed_mps), float(closer_m)
    if not (v > 0 and delta >= 0):
        raise ValueError("need speed > 0 and closer >= 0")
    base = v / accel_up_mps2
    return base, base + double_integrator_time_constant(accel_up_mps2, accel_down_mps2) * math.sqrt(delta)


def final_time_not_lipschitz(cfg: Config, quantity: str = "t_f*") -> Estimate:
    """Return the certified L_t (quantity "t_f*") or L_J ("J*"): +inf near the final rest state.

    From x_f + d e_z (the final rest state displaced vertically by d) every admissible
    trajectory to x_f lasts at least c sqrt(d) (its height is a double integrator with
    z'' in [-a_down, a_up]), and J* >= t_f* (running cost >= 1), while t_f*(x_f) = J*(x_f) = 0.
    The difference quotient is at least c / sqrt(d), unbounded as d -> 0, so the least
    upper bound of the Lipschitz constant over any set containing a neighbourhood of x_f
    is +inf (``details.infinite``; JSON has no inf, so ``value`` is null there). The VH-MPC
    stops re-solving once the vehicle is within rho of x_f below the capture speed, but the
    vertical braking arcs faster than that speed lie outside that set and are as singular
    (``braking_arc_minimum_time``), so the value is the same over the states it re-solves from.
    """
    vehicle, limits = cfg.vehicle, cfg.limits
    a_up, a_down = vertical_acceleration_range(vehicle, limits)
    c = double_integrator_time_constant(a_up, a_down)
    exact = limits.thrust_min_n == 0.0
    try:
        c4: float | None = horizontal_time_constant(vehicle, limits)
    except ValueError:
        c4 = None
    method = (
        f"certified: no finite Lipschitz constant of {quantity} on any neighbourhood of the final rest state "
        f"x_f: from x_f + d e_z every admissible trajectory lasts >= c sqrt(d), c = sqrt(2 (a_up + a_down) / "
        f"(a_up a_down)) = {c:.4g} s/m^0.5 (the height a double integrator with z'' in [-{a_down:.4g}, "
        f"{a_up:.4g}] m/s^2)"
        + (", and J* >= t_f* (running cost >= 1)" if quantity == "J*" else "")
        + f", while {quantity}(x_f) = 0: the quotient >= c / sqrt(d) -> inf"
    )
    details = {
        "infinite": True,
        "exponent": 0.5,
        "time_constant_s_per_sqrt_m": c,
        "accel_up_mps2": a_up,
        "accel_down_mps2": a_down,
        "lower_bound_exact_for_minimum_time": exact,
        "quotient_lower_bounds": {f"{d:g}": c / math.sqrt(d) for d in HOLDER_PROBE_DISTANCES_M},
        "horizontal_time_constant_s_per_m_quarter": c4,
        "horizontal": "from x_f + d e_x (or e_y) every trajectory lasts >= c4 d^(1/4) (theory."
        "horizontal_time_constant; needs I_xx = I_yy): a Hoelder bound C |x - x_f|^alpha of t_f* or J* near "
        "x_f needs alpha <= 1/4",
        "braking_arc": "for the minimum time (gamma = 0) also infinite at every state of a vertical braking "
        "arc (descending at v from v^2 / (2 a_up), any time to go v / a_up): t_min grows by c sqrt(delta) "
        "when the state starts delta closer (theory.braking_arc_minimum_time). For J* of the cost minimised "
        "(gamma > 0, ||u|| smoothed by epsilon) the same construction bounds the quotient below by a finite "
        "value (above 1e10 for v / a up to 1 s, docs/theory.md): very large, not proven infinite",
        "capture": f"the VH-MPC stops re-solving within rho = {cfg.mpc.waypoint_tolerance_m:g} m of x_f "
        f"below {cfg.mpc.capture_speed_mps:g} m/s; the braking arcs faster than that (time to go > "
        f"{cfg.mpc.capture_speed_mps / a_up:.3g} s) lie outside, so over the states it re-solves from the "
        "minimum time's constant is inf too and J*'s is above 1e10 (not proven inf)",
        "consequences": "Theorem 2' (J* decreases when L_J dev(W) < dt) holds with L_J_certified only at "
        "W = 0 in the thesis' setting (the VH-MPC re-solving up to x_f): its certified W bound is 0 "
        "(w_max_decrease_certified); with the capture set, J*'s constant there is above 1e10, which leaves "
        "a certified W bound, if any, of no practical use. The thesis' gamma bound grows with "
        "L_t and is +inf: it admits every gamma and proves nothing. Theorem 1's W_max does not use L_t.",
    }
    return Estimate(math.inf, method, details, certified=True)


# ---- the quadrotor: scenarios, samples along the flight, re-solves


@dataclasses.dataclass(frozen=True)
class Scenario:
    """The problem the constants are taken for: a start state and a mission."""

    name: str
    mission: Mission
    initial_state: np.ndarray

    def describe(self) -> dict[str, Any]:
        """Return the scenario as JSON-ready data."""
        return {
            "name": self.name,
            "waypoints_m": self.mission.waypoints_m.tolist(),
            "final_position_m": self.mission.final_position_m.tolist(),
            "initial_state": self.initial_state.tolist(),
        }


def first_segment_scenario(cfg: Config) -> Scenario:
    """Return the mission's first segment as a 1-phase problem: from rest at the origin to rest there."""
    wps = cfg.mission.waypoints_m
    target = wps[0] if wps.shape[0] else cfg.mission.final_position_m
    mission = Mission(np.zeros((0, 3)), np.asarray(target, float), cfg.mission.final_yaw_rad)
    return Scenario("first-segment", mission, np.zeros(NX))


def mission_scenario(cfg: Config) -> Scenario:
    """Return the config's whole mission from rest at the origin."""
    return Scenario("mission", cfg.mission, np.zeros(NX))


def pass_through_scenario(cfg: Config) -> Scenario:
    """Return the thesis' Case B target: through the first waypoint (not at rest) on to the second.

    A 2-phase problem from rest at the origin: the first waypoint is passed within rho
    at whatever velocity the plan has there (a non-invariant target), the second (or
    the final point when there is only one waypoint) is the rest point after it.
    """
    wps = cfg.mission.waypoints_m
    if wps.shape[0] == 0:
        return first_segment_scenario(cfg)
    after = wps[1] if wps.shape[0] > 1 else cfg.mission.final_position_m
    mission = Mission(wps[:1].copy(), np.asarray(after, float), cfg.mission.final_yaw_rad)
    return Scenario("pass-through", mission, np.zeros(NX))


SCENARIOS = {
    "mission": mission_scenario,
    "first-segment": first_segment_scenario,
    "pass-through": pass_through_scenario,
}


class PlanSolver:
    """Optimal plans of the remaining mission from any state (one NLP per phase count).

    Same cost (gamma, torque regularisation), N and bounds as the controller; every
    target from ``first_target`` on, ending at the final rest state.
    """

    def __init__(self, cfg: Config, mission: Mission, gamma: float | None = None) -> None:
        self.cfg, self.mission = cfg, mission
        self.gamma = cfg.mpc.gamma if gamma is None else float(gamma)
        self._ocps: dict[tuple[int, bool], Any] = {}

    def _ocp(self, n_phases: int, warm: bool) -> Any:
        from vhmpc_ros.core.controller import MUMPS_OPTIONS
        from vhmpc_ros.core.ocp import OcpSettings, WaypointOcp

        key = (n_phases, warm)
        if key not in self._ocps:
            settings = OcpSettings.from_mpc(
                self.cfg.mpc,
                n_phases,
                terminal="rest",
                warm_start=warm,
                tol=1e-9 if warm else 1e-8,
                max_iter=500 if warm else 3000,
                extra_options=MUMPS_OPTIONS,
            )
            self._ocps[key] = WaypointOcp(self.cfg.vehicle, self.cfg.limits, settings)
        return self._ocps[key]

    def solve(
        self, x0: np.ndarray, first_target: int, guess: Any = None, warm_from: Any = None, t0_s: float = 0.0
    ) -> Any:
        """Solve from x0 at time t0 through targets first_target.. (warm_from: a solution to start from)."""
        targets = self.mission.targets()
        n_phases = targets.shape[0] - first_target
        interior = targets[first_target:-1]
        final = self.mission.final_state()
        if warm_from is not None:
            mult = (warm_from.lam_g, warm_from.lam_x)
            ocp = self._ocp(n_phases, True)
            return ocp.solve(x0, interior, final, self.gamma, warm_from.trajectory, mult, t0_s=t0_s)
        if guess is not None and guess.n_phases != n_phases:
            guess = None
        return self._ocp(n_phases, False).solve(x0, interior, final, self.gamma, guess, t0_s=t0_s)


@dataclasses.dataclass(frozen=True)
class FlightSamples:
    """States where the nominal VH-MPC re-solved, with the plan it solved there."""

    samples: list[PlanSample]
    cycles: int
    flight_time_s: float
    path_extent: dict[str, float]
    states: np.ndarray | None = None  # (n, 12) every state of the flight (plant steps)


def nominal_flight_samples(
    cfg: Config,
    scenario: Scenario,
    count: int,
    min_remaining_s: float,
    max_time_s: float = 60.0,
    profile: Any = None,
) -> FlightSamples:
    """Fly the scenario without disturbance and return ``count`` of its cycle states.

    The states are those the MPC measured and solved from (the first node of each
    cycle's plan), evenly spread over the cycles whose plan has at least
    ``min_remaining_s`` to go; near a rest target t_f* behaves like a square root
    of the distance and has no finite Lipschitz constant. ``profile`` is the
    controller's ``SolverProfile`` (default ``REFERENCE_PROFILE``: converged solves).
    """
    from vhmpc_ros.core.controller import REFERENCE_PROFILE, CommandSource, VhMpc
    from vhmpc_ros.tools.simulation import run_closed_loop

    nominal_cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    plans: list[tuple[float, int, Any]] = []

    def record(_t: float, ctrl: Any, report: Any) -> None:
        if report.source is CommandSource.SOLVED and ctrl.plan is not None:
            plans.append((report.time_s, report.active_waypoint, ctrl.plan))

    ctrl = VhMpc(nominal_cfg, profile=REFERENCE_PROFILE if profile is None else profile)
    sim = run_closed_loop(
        nominal_cfg, scenario.mission, disturbance=None, max_time_s=max_time_s,
        x0=scenario.initial_state, progress=record, controller=ctrl,
    )  # fmt: skip
    eligible = [p for p in plans if float(np.sum(p[2].durations_s)) >= min_remaining_s]
    if not eligible:
        raise RuntimeError("the nominal flight produced no plan to sample")
    pick = np.unique(np.round(np.linspace(0, len(eligible) - 1, max(1, count))).astype(int))
    samples = []
    for i in pick:
        t, target, plan = eligible[i]
        samples.append(
            PlanSample(plan.states[0, 0].copy(), float(t), float(plan.knot_times_s[1]), plan.control_at,
                       int(target), plan)
        )  # fmt: skip
    x = sim.states
    extent = {
        "speed_component_max_mps": float(np.max(np.abs(x[:, 3:6]))),
        "tilt_max_rad": float(np.max(np.abs(x[:, 6:8]))),
        "rate_max_radps": float(np.max(np.abs(x[:, 9:12]))),
    }
    flight = sim.capture_time_s if sim.captured else float(sim.times_s[-1])
    return FlightSamples(samples, len(plans), float(flight), extent, np.asarray(x))


def converged_samples(planner: PlanSolver, samples: Sequence[PlanSample]) -> tuple[list[PlanSample], int]:
    """Re-solve each sample to tol 1e-8 from the controller's plan; return (samples, failures).

    The returned samples carry the converged plan, its control and solution, and the
    time it reaches the active target.
    """
    out, failed = [], 0
    for s in samples:
        sol = planner.solve(s.state, s.target, guess=s.plan, t0_s=s.time_s)
        if not sol.status.usable:
            failed += 1
            continue
        tr = sol.trajectory
        out.append(
            dataclasses.replace(s, target_time_s=float(tr.knot_times_s[1]), control=tr.control_at, plan=tr,
                                solution=sol)
        )  # fmt: skip
    return out, failed


@dataclasses.dataclass
class BoundsResult:
    """All constants and the two bounds, with the data behind them (``bounds.json``)."""

    estimates: dict[str, Estimate]
    scenario: Scenario
    rho_m: float
    dt_s: float
    extras: dict[str, Any]

    def value(self, name: str) -> float:
        """Return the value of one estimate."""
        return self.estimates[name].value

    def to_json(self) -> dict[str, Any]:
        """Return the bounds.json document."""
        doc: dict[str, Any] = {name: est.to_json() for name, est in self.estimates.items()}
        doc["rho_m"] = self.rho_m
        doc["dt_s"] = self.dt_s
        doc["scenario"] = self.scenario.describe()
        doc["extras"] = json_safe(self.extras)
        return doc


@dataclasses.dataclass(frozen=True)
class BoundsSettings:
    """How ``compute_bounds`` samples (the defaults take about a minute on the mission)."""

    samples: int = DEFAULT_SAMPLES  # uniform sample of the admissible box (L_f, M)
    refine: int = DEFAULT_REFINE  # local maximisations from the best points
    flight_samples: int = 8  # cycle states of the nominal flight (L_H, L_t)
    min_remaining_s: float = 0.5  # sampled cycles have at least this much plan left
    speed_max_mps: float = DEFAULT_SPEED_MAX_MPS
    rate_max_radps: float = DEFAULT_RATE_MAX_RADPS
    fd_step: float = DEFAULT_FD_STEP
    seed: int = 0

    def __post_init__(self) -> None:
        if self.samples < 0 or self.refine < 0 or self.flight_samples < 1:
            raise ValueError("samples, refine >= 0 and flight_samples >= 1 required")
        if not (self.fd_step > 0 and self.min_remaining_s >= 0):
            raise ValueError("fd_step must be > 0 and min_remaining_s >= 0")


def compute_bounds(
    cfg: Config,
    scenario: Scenario | None = None,
    rho_m: float | None = None,
    dt_s: float | None = None,
    settings: BoundsSettings = BoundsSettings(),
    progress: Progress | None = None,
) -> BoundsResult:
    """Estimate L_f, M, L_H, L_t, sup||u||, t*_max and the bounds W_max, gamma_max.

    Parameters
    ----------
    cfg : vehicle, limits and method (gamma, N, torque regularisation as the controller).
    scenario : start state and mission; the config's whole mission from rest by default.
    rho_m, dt_s : tolerance rho [m] and cycle dt [s]; the config's by default.
    settings : sampling (``BoundsSettings``).
    progress : receives stages and steps.

    Returns
    -------
    BoundsResult
        ``estimates`` has L_f, M, L_H, L_t, sup_u, t_max_s, w_max, gamma_max;
        ``extras`` the admissible box, the sampled flight and less conservative variants.

    Raises
    ------
    ValueError
        On rho or dt not finite and positive.
    RuntimeError
        When the nominal flight yields no plan.
    """
    st = settings
    scenario = mission_scenario(cfg) if scenario is None else scenario
    rho = cfg.mpc.waypoint_tolerance_m if rho_m is None else float(rho_m)
    dt = cfg.mpc.cycle_period_s if dt_s is None else float(dt_s)
    if not (math.isfinite(rho) and math.isfinite(dt) and rho > 0 and dt > 0):
        raise ValueError("rho and dt must be finite and > 0")
    f = dynamics_casadi(cfg.vehicle)
    aset = quadrotor_admissible_set(cfg.limits, st.speed_max_mps, st.rate_max_radps)

    _stage(progress, "L_f and M over the admissible box")
    l_f = lipschitz_constant(f, aset, st.samples, st.seed, st.refine)
    _step(progress, 1)
    m_f = sup_norm(f, aset, st.samples, st.seed + 1, st.refine)
    _step(progress, 2)
    sup_u = sup_input_norm(aset.input_lower, aset.input_upper)

    _stage(progress, "nominal flight (W = 0)")
    flight = nominal_flight_samples(cfg, scenario, st.flight_samples, st.min_remaining_s)

    planner = PlanSolver(cfg, scenario.mission)
    samples, unconverged = converged_samples(planner, flight.samples)
    if not samples:
        raise RuntimeError("no sampled cycle state could be re-solved")

    _stage(progress, "L_H: open-loop sensitivity at the sampled cycles")
    l_h = reachable_set_lipschitz(f, samples, nu=4, seed=st.seed)

    _stage(progress, "certified L_f and M (interval arithmetic)")
    plan_states = np.vstack([s.plan.sample(PLAN_DENSE_SAMPLES)[1] for s in samples])  # predictions only
    visited = flight.states
    # Between two recorded steps a state can exceed both by at most about half their difference
    # (the slope is bounded over a 5 ms step): the box covers that too, then the margin.
    between = np.max(np.abs(visited), axis=0) + 0.5 * np.max(np.abs(np.diff(visited, axis=0)), axis=0)
    cert_box = covering_box(aset, np.vstack([visited, between]))
    l_f_cert, m_cert = certified_constants(f, cert_box)
    l_f_cert_ocp, m_cert_ocp = certified_constants(f, aset)
    remaining = max(s.target_time_s - s.time_s for s in samples)
    log_l_h_cert = l_f_cert.value * remaining  # Gronwall: ||Phi(t_k, t_j)|| <= exp(L_f (t_k - t_j))

    _stage(progress, "L_t and L_J: re-solves around the sampled cycles")
    counter = [0]

    def tick() -> None:
        counter[0] += 1
        _step(progress, counter[0])

    l_t, t_max, l_h_replan, l_j = _final_time_estimates(planner, samples, st.fd_step, tick)

    _stage(progress, "certified t*_max: a feasible flat trajectory")
    t_max_cert = certified_time_to_go_bound(cfg, scenario)

    w_max = disturbance_bound(l_f.value, l_h.value, rho, dt)
    gamma_max = gamma_bound(l_t.value, l_h.value, m_f.value, sup_u.value, t_max.value, rho, dt)
    gamma = cfg.mpc.gamma
    log10_w_cert = log10_disturbance_bound(l_f_cert.value, log_l_h_cert, rho, dt)
    w_decrease = cost_decrease_disturbance_bound(l_f_cert.value, l_j.value, dt)
    estimates = {
        "L_f": l_f,
        "L_f_certified": l_f_cert,
        "M": m_f,
        "M_certified": m_cert,
        "L_H": l_h,
        "L_H_certified": Estimate(
            math.exp(log_l_h_cert) if log_l_h_cert < 700 else math.inf,
            "certified for the open-loop reading of Lemma 1 while the trajectories stay in the certified "
            "box: "
            "Gronwall, ||S Phi(t_k, t_j)||_2 <= exp(L_f,certified (t_k - t_j)) with the longest sampled time "
            "to the active target",
            {"log10_value": log_l_h_cert / math.log(10.0), "remaining_s": remaining},
            certified=True,
        ),
        "L_t": l_t,
        "L_J": l_j,
        "L_t_certified": final_time_not_lipschitz(cfg, "t_f*"),
        "L_J_certified": final_time_not_lipschitz(cfg, "J*"),
        "sup_u": sup_u,
        "t_max_s": t_max,
        "t_max_certified_s": t_max_cert,
        "w_max": Estimate(
            w_max,
            f"Theorem 1 (eq. 4.9): (L_f / L_H) (exp(L_f dt) - 1)^-1 rho with rho = {rho:g} m, dt = {dt:g} s, "
            "from the estimates of L_f and L_H",
            {"lemma2_deviation_at_w_max": lemma2_deviation(w_max, l_f.value, dt)},
        ),
        "w_max_certified": Estimate(
            10.0**log10_w_cert,
            "Theorem 1 (eq. 4.9) with L_f,certified and L_H,certified (W_max falls as either grows, so this "
            "is a certified lower bound of the admissible W under the theorem's assumptions)",
            {"log10_value": log10_w_cert},
            certified=True,
        ),
        "w_max_decrease": Estimate(
            w_decrease,
            "Theorem 2 on the cost actually minimised (docs/theory.md): J* decreases every cycle when "
            "L_J (W / L_f)(exp(L_f dt) - 1) < dt, i.e. W < dt L_f / (L_J (exp(L_f dt) - 1)), with "
            "L_f,certified and the estimate of L_J; any gamma and torque regularisation (they enter via L_J)",
            {"lipschitz_f": l_f_cert.value, "lipschitz_j": l_j.value},
        ),
        "w_max_decrease_certified": Estimate(
            0.0,
            "certified and vacuous: Theorem 2' with L_J_certified = inf gives W < dt L_f / (L_J (exp(L_f dt) "
            "- 1)) = 0, a J* decrease proven at W = 0 only (there the optimal tail alone gives -dt)",
            {"lipschitz_j": "inf"},
            certified=True,
        ),
        "gamma_max": Estimate(
            gamma_max,
            f"Theorem 2 as the thesis states it: (L_t / L_H rho + L_t M dt) / (sup||u|| t*_max) with rho = "
            f"{rho:g} m, dt = {dt:g} s (a necessary, not a sufficient, condition: docs/theory.md)",
            {"gamma_config": gamma, "config_within_bound": bool(gamma <= gamma_max)},
        ),
    }
    l_f_plan = _lipschitz_along_plans(f, samples)
    deviation = rho / l_h.value if l_h.value > 0 else 0.0
    extras = {
        "admissible_set": aset.describe(),
        "certified_box": cert_box.describe(),
        "visited_states": {
            "count": int(visited.shape[0]),
            "source": "every integration step of the plant (RK4) along the nominal closed-loop flight",
            "between_steps_abs_max": between.tolist(),
            "abs_max": np.max(np.abs(visited), axis=0).tolist(),
            "flight_abs_max": np.max(np.abs(flight.states), axis=0).tolist(),
            "plans_abs_max": np.max(np.abs(plan_states), axis=0).tolist(),
            "plans_source": f"{PLAN_DENSE_SAMPLES} points per phase of each sampled plan's polynomials",
            "plans_inside_certified_box": box_contains(cert_box, plan_states),
            "inside_admissible_set": box_contains(aset, visited),
            "inside_certified_box": box_contains(cert_box, visited),
        },
        "L_f_certified_on_admissible_set": l_f_cert_ocp.value,
        "M_certified_on_admissible_set": m_cert_ocp.value,
        "nominal_flight": {
            "flight_time_s": flight.flight_time_s,
            "cycles_solved": flight.cycles,
            "sampled_cycle_times_s": [s.time_s for s in samples],
            "samples_not_reconverged": unconverged,
            "path_extent": flight.path_extent,
            "path_inside_admissible_set": _inside(flight.path_extent, aset),
        },
        "gamma_config": gamma,
        # Less conservative variants of the same formulas, for the discussion (README).
        "L_f_along_plans": l_f_plan,
        "w_max_with_L_f_along_plans": disturbance_bound(l_f_plan, l_h.value, rho, dt),
        "L_H_replanned": l_h_replan.to_json(),
        "w_max_with_L_H_replanned": disturbance_bound(l_f.value, l_h_replan.value, rho, dt),
        "w_max_with_both": disturbance_bound(l_f_plan, l_h_replan.value, rho, dt),
        "w_max_limit_L_f_to_0": rho / (l_h.value * dt) if l_h.value > 0 else None,
        "w_max_decrease_with_L_f_along_plans": cost_decrease_disturbance_bound(l_f_plan, l_j.value, dt),
        "cost_change_bound_at_w_max": cost_change_bound(l_j.value, deviation, dt),
        "cost_change_bound_at_w_0": cost_change_bound(l_j.value, 0.0, dt),
    }
    return BoundsResult(estimates, scenario, rho, dt, extras)


def certified_time_to_go_bound(cfg: Config, scenario: Scenario) -> Estimate:
    """Return t*_max <= J*(x_0) <= J(a certified feasible trajectory) (``vhmpc_ros.tools.feasible``).

    Certified for every state of the optimal undisturbed flight from the scenario's start:
    there t_f*(x) <= J*(x) (running cost >= 1) <= J*(x_0) (principle of optimality).
    Not certified (an ``estimate`` with value nan) when the construction does not apply.
    """
    try:
        feasible = certified_feasible_trajectory(cfg, scenario.mission, scenario.initial_state)
    except ValueError as exc:
        return Estimate(math.nan, f"no certified bound: {exc}")
    return Estimate(
        feasible.cost_upper,
        "J(feasible) >= J*(x_0) >= J*(x(t)) >= t_f*(x(t)) along the optimal undisturbed flight from x_0: "
        "a rest-to-rest flat trajectory through every target (degree-9 smoothstep per segment, yaw 0) whose "
        "thrust, torque and tilt bounds and cost integral are certified by interval arithmetic over "
        f"{TIME_PIECES} time pieces per segment",
        feasible.describe(),
        certified=True,
    )


def _final_time_estimates(
    planner: PlanSolver, samples: Sequence[PlanSample], fd_step: float, tick: Callable[[], None]
) -> tuple[Estimate, Estimate, Estimate, Estimate]:
    """Return (L_t, t*_max, L_H re-planned, L_J) from re-solves at and around the sampled states."""
    final_times: list[float] = []
    grads: list[float] = []
    cost_grads: list[float] = []
    replan_ratios: list[float] = []
    per_point: list[dict[str, Any]] = []
    failed = one_sided = 0
    targets = planner.mission.targets()
    tilt = planner.cfg.limits.tilt_max_rad
    upper = np.full(NX, np.inf)
    upper[6:8] = tilt  # X: the OCP's tilt bound; steps beyond it are taken one-sided
    lower = -upper
    for s in samples:
        base = s.solution
        base_traj = base.trajectory
        final_times.append(float(np.sum(base_traj.durations_s)))
        t_rem = float(base_traj.durations_s[0])  # time to the active target from x_j

        costs: dict[bytes, float] = {}

        def final_time(
            x: np.ndarray, s: PlanSample = s, base: Any = base, t_rem: float = t_rem, costs: dict = costs
        ) -> float:
            sol = planner.solve(x, s.target, warm_from=base, t0_s=s.time_s)
            tick()
            costs[x.tobytes()] = float(sol.cost) if sol.status.usable else math.nan
            if not sol.status.usable:
                return math.nan
            tr = sol.trajectory
            final_times.append(float(np.sum(tr.durations_s)))
            # Lemma 1 with re-planning: where the re-planned path is after the nominal
            # remaining time (on the target when it arrives no later).
            if np.array_equal(x, s.state):
                return final_times[-1]
            late = float(tr.durations_s[0]) > t_rem
            miss = np.linalg.norm(tr.state_at(s.time_s + t_rem)[0:3] - targets[s.target]) if late else 0.0
            replan_ratios.append(float(miss) / fd_step)
            return final_times[-1]

        est = final_time_lipschitz(final_time, s.state[None, :], fd_step, lower, upper)
        # The same differences of the optimal cost J*(x), from the same re-solves (no new solve).
        est_j = final_time_lipschitz(
            lambda x, c=costs: c[x.tobytes()], s.state[None, :], fd_step, lower, upper
        )
        cost_grads.append(est_j.value)
        failed += est.details["failed_coordinates"]
        one_sided += est.details["one_sided_coordinates"]
        grads.append(est.value)
        per_point.append({"time_s": s.time_s, "target": s.target, "t_f_s": final_times[-1],
                          "remaining_s": float(np.sum(base_traj.durations_s)), "gradient_norm": est.value,
                          "gradient": est.details["gradients"][0], "cost_gradient_norm": est_j.value,
                          "cost_gradient": est_j.details["gradients"][0]})  # fmt: skip
    l_t = Estimate(
        float(np.nanmax(grads)) if grads else math.nan,
        f"max over {len(per_point)} cycle states of the nominal flight of the 2-norm of the finite-"
        f"difference gradient of t_f*(x) (central; one-sided where a step would leave |phi|,|theta| <= "
        f"{tilt:g}), from warm-started re-solves of the remaining mission (step {fd_step:g} in every "
        "state coordinate; the controller's cost, N and bounds; tol 1e-9)",
        {
            "per_point": per_point,
            "failed_solves": failed,
            "median_gradient_norm": float(np.nanmedian(grads)) if grads else None,
            "one_sided_coordinates": one_sided,
            "not_certified": NOT_CERTIFIED_L_T,
        },
    )
    t_max = Estimate(
        float(max(final_times)) if final_times else math.nan,
        "largest optimal time-to-go t_f* met over the sampled cycle states and every re-solve around them",
        {"solves": len(final_times)},
    )
    l_h_replan = Estimate(
        float(max(replan_ratios)) if replan_ratios else math.nan,
        "re-planned: distance of the re-solved path from the active target after the nominal remaining "
        "time (0 when it arrives no later), divided by the perturbation, over the same re-solves",
        {"evaluations": len(replan_ratios)},
    )
    l_j = Estimate(
        float(np.nanmax(cost_grads)) if cost_grads else math.nan,
        "max over the same cycle states of the 2-norm of the finite-difference gradient of the optimal "
        "cost J*(x) (the NLP objective: time, gamma ||u|| and the torque term), from the re-solves of L_t",
        {
            "median_gradient_norm": float(np.nanmedian(cost_grads)) if cost_grads else None,
            "not_certified": NOT_CERTIFIED_L_J,
        },
    )
    return l_t, t_max, l_h_replan, l_j


def _lipschitz_along_plans(f: Dynamics, samples: Sequence[PlanSample]) -> float:
    """Return max ||df/dx||_2 at the nodes of the sampled plans (a local, not uniform, constant)."""
    model = _BatchModel(f, NX, 4)
    x = np.vstack([s.plan.states.reshape(-1, NX) for s in samples if s.plan is not None])
    u = np.vstack([s.plan.controls.reshape(-1, 4) for s in samples if s.plan is not None])
    return float(np.max(np.linalg.norm(model.jacobian(x, u), ord=2, axis=(1, 2))))


def _inside(extent: dict[str, float], aset: AdmissibleSet) -> bool:
    return bool(
        extent["speed_component_max_mps"] <= aset.state_upper[3]
        and extent["tilt_max_rad"] <= aset.state_upper[6] + 1e-9
        and extent["rate_max_radps"] <= aset.state_upper[9]
    )


def _stage(progress: Progress | None, name: str) -> None:
    if progress is not None:
        progress.stage(name)


def _step(progress: Progress | None, count: int) -> None:
    if progress is not None:
        progress.step(count)
