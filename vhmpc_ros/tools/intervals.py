"""Interval arithmetic over CasADi SX expressions: certified ranges of f and df/dx on a box.

``interval_eval`` runs a CasADi SX Function instruction by instruction on intervals
[lo, hi] (numpy arrays, one entry per sub-box), so every output interval contains
every value the expression takes on the box. Each operation's result is widened
outward by a few units in the last place (``_outward``), which covers the rounding
of IEEE arithmetic and of numpy's sin, cos and sqrt (accurate to about one ulp).

``certified_sup`` splits the box along chosen dimensions into sub-boxes and bounds
sup ||f|| and sup ||df/dx||_2 from the output intervals: for any matrix A with
|A_ij| <= B_ij entrywise, ||A||_2 <= ||B||_2 <= ||B||_F, so the spectral norm of the
entrywise bound B is a certified bound of the spectral norm, and the Euclidean
norm of the entrywise bound of f bounds ||f||. The maximum over sub-boxes bounds
the supremum over the box.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence

import casadi as ca
import numpy as np

ULPS = 4  # outward widening of every operation [units in the last place]


@dataclasses.dataclass(frozen=True)
class Interval:
    """A vector of intervals [lo, hi] (one per sub-box)."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def mag(self) -> np.ndarray:
        """Return max |x| over the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))


def _outward(lo: np.ndarray, hi: np.ndarray, ulps: int = ULPS) -> Interval:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    for _ in range(ulps):
        lo, hi = np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf)
    return Interval(lo, hi)


def i_add(a: Interval, b: Interval) -> Interval:
    """Return a + b."""
    return _outward(a.lo + b.lo, a.hi + b.hi)


def i_sub(a: Interval, b: Interval) -> Interval:
    """Return a - b."""
    return _outward(a.lo - b.hi, a.hi - b.lo)


def i_mul(a: Interval, b: Interval) -> Interval:
    """Return a * b (the extremes are among the four endpoint products)."""
    with np.errstate(invalid="ignore"):
        p = np.stack([a.lo * b.lo, a.lo * b.hi, a.hi * b.lo, a.hi * b.hi])
    p = np.where(np.isnan(p), 0.0, p)  # 0 * inf: the interval product is 0 there
    return _outward(p.min(axis=0), p.max(axis=0))


def i_inv(a: Interval) -> Interval:
    """Return 1 / a ([-inf, inf] where a contains 0)."""
    zero = (a.lo <= 0) & (a.hi >= 0)
    with np.errstate(divide="ignore"):
        lo = np.where(zero, -np.inf, 1.0 / a.hi)
        hi = np.where(zero, np.inf, 1.0 / a.lo)
    return _outward(lo, hi)


def i_div(a: Interval, b: Interval) -> Interval:
    """Return a / b."""
    return i_mul(a, i_inv(b))


def i_sq(a: Interval) -> Interval:
    """Return a^2."""
    lo2, hi2 = a.lo**2, a.hi**2
    zero = (a.lo <= 0) & (a.hi >= 0)
    return _outward(np.where(zero, 0.0, np.minimum(lo2, hi2)), np.maximum(lo2, hi2))


def i_sqrt(a: Interval) -> Interval:
    """Return sqrt(a) (a clipped at 0)."""
    return _outward(np.sqrt(np.maximum(a.lo, 0.0)), np.sqrt(np.maximum(a.hi, 0.0)))


def i_fabs(a: Interval) -> Interval:
    """Return |a| (exact: no rounding)."""
    lo = np.where((a.lo <= 0) & (a.hi >= 0), 0.0, np.minimum(np.abs(a.lo), np.abs(a.hi)))
    return Interval(lo, a.mag)


def i_cos(a: Interval) -> Interval:
    """Return cos(a): the endpoint values, 1 where a contains 2k pi, -1 where it contains (2k+1) pi."""
    lo_c, hi_c = np.cos(a.lo), np.cos(a.hi)
    lo = np.minimum(lo_c, hi_c)
    hi = np.maximum(lo_c, hi_c)
    wide = (a.hi - a.lo) >= 2 * math.pi
    has_max = wide | (np.floor(a.hi / (2 * math.pi)) >= np.ceil(a.lo / (2 * math.pi)))
    has_min = wide | (np.floor((a.hi - math.pi) / (2 * math.pi)) >= np.ceil((a.lo - math.pi) / (2 * math.pi)))
    hi = np.where(has_max, 1.0, hi)
    lo = np.where(has_min, -1.0, lo)
    out = _outward(lo, hi)
    return Interval(np.maximum(out.lo, -1.0), np.minimum(out.hi, 1.0))


def i_sin(a: Interval) -> Interval:
    """Return sin(a) = cos(a - pi/2)."""
    shift = math.pi / 2
    return i_cos(_outward(a.lo - shift, a.hi - shift))


def i_tan(a: Interval) -> Interval:
    """Return tan(a) ([-inf, inf] where a contains a pole)."""
    k_lo = np.floor((a.lo + math.pi / 2) / math.pi)
    k_hi = np.floor((a.hi + math.pi / 2) / math.pi)
    pole = k_lo != k_hi
    return _outward(np.where(pole, -np.inf, np.tan(a.lo)), np.where(pole, np.inf, np.tan(a.hi)))


def interval_eval(fn: ca.Function, inputs: Sequence[Interval]) -> list[list[Interval]]:
    """Evaluate a CasADi SX Function on intervals.

    Parameters
    ----------
    fn : SX Function; its inputs are dense vectors.
    inputs : one Interval per scalar input element, in input order then element order
        (e.g. for f(x[12], u[4]): 16 intervals), each an array over sub-boxes.

    Returns
    -------
    list (per output) of lists (per nonzero of that output's sparsity) of Interval
        Structural zeros are not listed; use the output's sparsity to place them.

    Raises
    ------
    NotImplementedError
        On an operation this evaluator does not know.
    """
    offsets = np.concatenate([[0], np.cumsum([fn.nnz_in(i) for i in range(fn.n_in())])]).astype(int)
    shape = np.shape(inputs[0].lo)
    work: dict[int, Interval] = {}
    outs: list[list[Interval | None]] = [[None] * fn.nnz_out(i) for i in range(fn.n_out())]
    unary = {ca.OP_SIN: i_sin, ca.OP_COS: i_cos, ca.OP_TAN: i_tan, ca.OP_SQ: i_sq, ca.OP_SQRT: i_sqrt,
             ca.OP_INV: i_inv, ca.OP_FABS: i_fabs}  # fmt: skip
    binary = {ca.OP_ADD: i_add, ca.OP_SUB: i_sub, ca.OP_MUL: i_mul, ca.OP_DIV: i_div}
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        ins, outs_k = fn.instruction_input(k), fn.instruction_output(k)
        if op == ca.OP_INPUT:
            work[outs_k[0]] = inputs[offsets[ins[0]] + ins[1]]
        elif op == ca.OP_OUTPUT:
            outs[outs_k[0]][outs_k[1]] = work[ins[0]]
        elif op == ca.OP_CONST:
            c = fn.instruction_constant(k)
            work[outs_k[0]] = Interval(np.full(shape, c), np.full(shape, c))
        elif op == ca.OP_ASSIGN:
            work[outs_k[0]] = work[ins[0]]
        elif op == ca.OP_NEG:
            a = work[ins[0]]
            work[outs_k[0]] = Interval(-a.hi, -a.lo)
        elif op == ca.OP_TWICE:
            a = work[ins[0]]
            work[outs_k[0]] = Interval(2 * a.lo, 2 * a.hi)
        elif op in unary:
            work[outs_k[0]] = unary[op](work[ins[0]])
        elif op in binary:
            work[outs_k[0]] = binary[op](work[ins[0]], work[ins[1]])
        else:
            raise NotImplementedError(f"interval evaluation of CasADi operation {op}")
    zero = Interval(np.zeros(shape), np.zeros(shape))
    return [[v if v is not None else zero for v in out] for out in outs]


@dataclasses.dataclass(frozen=True)
class CertifiedBounds:
    """Certified upper bounds of sup ||f||_2 and sup ||df/dx||_2 over a box."""

    sup_f: float
    sup_jacobian: float  # via the spectral norm of the entrywise bound matrix
    sup_jacobian_frobenius: float  # the looser ||B||_F
    entry_bound: np.ndarray  # (nx, nx) max over sub-boxes of the entrywise |df_i/dx_j| bound
    sub_boxes: int
    splits: dict[int, int]  # dimension of z = [x; u] -> number of pieces


def sub_boxes(lower: np.ndarray, upper: np.ndarray, splits: dict[int, int]) -> list[Interval]:
    """Return the box cut into equal pieces along the given dimensions, one Interval per dimension."""
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    dims = list(range(lower.size))
    grids = []
    for d in dims:
        pieces = splits.get(d, 1) if upper[d] > lower[d] else 1
        edges = np.linspace(lower[d], upper[d], pieces + 1)
        grids.append(list(zip(edges[:-1], edges[1:])))
    cells = list(itertools.product(*grids))
    lo = np.array([[c[d][0] for d in dims] for c in cells])
    hi = np.array([[c[d][1] for d in dims] for c in cells])
    return [Interval(lo[:, d], hi[:, d]) for d in dims]


def certified_sup(
    f: ca.Function, lower: np.ndarray, upper: np.ndarray, nx: int, splits: dict[int, int]
) -> CertifiedBounds:
    """Bound sup ||f(x, u)||_2 and sup ||df/dx||_2 over the box z = [x; u] in [lower, upper].

    Parameters
    ----------
    f : CasADi SX Function f(x[nx], u[nu]) -> xdot[nx].
    lower, upper : the box of z = [x; u].
    nx : state dimension.
    splits : pieces per dimension of z (others are taken whole).
    """
    nu = int(np.asarray(lower).size - nx)
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    expr = f(x, u)
    fn = ca.Function("f_and_jacobian", [x, u], [expr, ca.jacobian(expr, x)])
    boxes = sub_boxes(lower, upper, splits)
    values, jac_nz = interval_eval(fn, boxes)
    f_mag = np.stack([v.mag for v in values])  # (nx, m)
    sup_f = float(np.max(np.sqrt(np.sum(f_mag**2, axis=0))))
    m = f_mag.shape[1]
    sp = fn.sparsity_out(1)
    rows, cols = sp.row(), sp.get_col()
    bound = np.zeros((m, nx, nx))
    for v, r, c in zip(jac_nz, rows, cols):
        bound[:, r, c] = v.mag
    spectral = np.linalg.norm(bound, ord=2, axis=(1, 2))
    frob = np.sqrt(np.sum(bound**2, axis=(1, 2)))
    # Safety margin of the floating-point SVD (the spectral norm of B is computed, not bounded).
    spectral = np.minimum(spectral * (1 + 1e-12), frob)
    return CertifiedBounds(
        sup_f=sup_f,
        sup_jacobian=float(np.max(spectral)),
        sup_jacobian_frobenius=float(np.max(frob)),
        entry_bound=np.max(bound, axis=0),
        sub_boxes=m,
        splits=dict(splits),
    )
