"""The tests' own judge of a flight and of a plan, sharing no code with the controller.

The controller decides passage from straight segments between the samples it
observes (``vhmpc_ros.core.controller``). This module never imports it: it reads
the plant's states as a continuous path, the cubic Hermite curve through each
pair of consecutive samples with their positions *and* velocities (the curve
RK4 integration actually follows to third order), and finds on it

- the passage of each interior waypoint, in order: the first instant the path
  enters the ball of radius rho around it, searched from the previous passage on;
- the capture of the final rest point: the first sample after the last passage
  within rho of it and slower than the capture speed.

Its closest approach is exact on that curve (the roots of the derivative of the
squared distance, a quintic), not a sampled estimate.

It also holds plans and flown states to the limits the user set (``Limits``):
every node of every plan inside the input box and the tilt bound, every
command inside the input box, every flown attitude within the tilt bound plus
a stated margin.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator

import numpy as np
import pytest

from vhmpc_ros.core.params import Limits, Mission

BOUND_TOLERANCE = 1e-6  # IPOPT's bound_relax_factor is 1e-8 relative; 1e-6 absolute is far above it


# ---------------------------------------------------------------------------------------------
# The continuous path


def _hermite_coefficients(
    p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, dt_s: float
) -> np.ndarray:
    """Return the power-basis coefficients c (4, 3) of the cubic h(s) = sum_k c_k s^k, s in [0, 1].

    h(0) = p0, h(1) = p1, h'(0) = dt v0, h'(1) = dt v1.
    """
    m0, m1 = dt_s * v0, dt_s * v1
    return np.array(
        [
            p0,
            m0,
            3.0 * (p1 - p0) - 2.0 * m0 - m1,
            2.0 * (p0 - p1) + m0 + m1,
        ]
    )


def _squared_distance(coeffs: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Return the ascending coefficients (7,) of |h(s) - target|^2, a degree-6 polynomial."""
    c = coeffs.copy()
    c[0] = c[0] - target
    sq = np.zeros(7)
    for i in range(4):
        for j in range(4):
            sq[i + j] += float(c[i] @ c[j])
    return sq


def _closest_on_cubic(coeffs: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Return (distance [m], s in [0, 1]) of the point of a cubic closest to target (exact)."""
    # The derivative's real roots in (0, 1) and the ends are the candidates.
    sq = _squared_distance(coeffs, target)
    deriv = np.array([k * sq[k] for k in range(1, 7)])  # ascending powers, degree 5
    candidates = [0.0, 1.0]
    if np.any(deriv != 0.0):
        roots = np.roots(deriv[::-1])
        candidates += [float(r.real) for r in roots if abs(r.imag) < 1e-9 and 0.0 < r.real < 1.0]
    s_all = np.array(candidates)
    dist = np.sqrt(np.maximum(np.polyval(sq[::-1], s_all), 0.0))
    k = int(np.argmin(dist))
    return float(dist[k]), float(s_all[k])


def _entry_on_cubic(coeffs: np.ndarray, target: np.ndarray, radius_m: float) -> float | None:
    """Return the smallest s in [0, 1] with |h(s) - target| <= radius, or None."""
    sq = _squared_distance(coeffs, target)
    if sq[0] <= radius_m**2:
        return 0.0
    sq[0] -= radius_m**2
    roots = np.roots(sq[::-1])
    real = sorted(float(r.real) for r in roots if abs(r.imag) < 1e-7 and 0.0 <= r.real <= 1.0)
    return real[0] if real else None


def closest_approach(
    times_s: np.ndarray, states: np.ndarray, target_m: np.ndarray, start: int = 0
) -> tuple[float, float]:
    """Return (distance [m], time [s]) of the closest approach of the continuous path to a point.

    Parameters
    ----------
    times_s : (n,) array
        Sample times [s], increasing.
    states : (n, 12) array
        Sampled states (positions 0:3, velocities 3:6).
    target_m : (3,) array
        The point [m].
    start : int
        First sample of the stretch searched.
    """
    best, when = math.inf, math.nan
    for i in _candidate_segments(times_s, states, target_m, math.inf, start):
        d, s = _closest_on_cubic(_segment(times_s, states, i), target_m)
        if d < best:
            best, when = d, times_s[i] + s * (times_s[i + 1] - times_s[i])
    if len(times_s) == 1 or start >= len(times_s) - 1:
        d = float(np.linalg.norm(states[-1, 0:3] - target_m))
        if d < best:
            best, when = d, float(times_s[-1])
    return best, when


def _segment(times_s: np.ndarray, states: np.ndarray, i: int) -> np.ndarray:
    dt = float(times_s[i + 1] - times_s[i])
    return _hermite_coefficients(states[i, 0:3], states[i, 3:6], states[i + 1, 0:3], states[i + 1, 3:6], dt)


def _candidate_segments(
    times_s: np.ndarray, states: np.ndarray, target_m: np.ndarray, radius_m: float, start: int
) -> Iterator[int]:
    """Yield, in order, the segments from ``start`` on whose cubic may come within radius of target.

    h(s) = p0 + H01(s) (p1 - p0) + H10(s) dt v0 + H11(s) dt v1 with H01 in [0, 1] and
    |H10|, |H11| <= 4/27: the curve stays within half the chord plus 4/27 dt (|v0| + |v1|)
    of the chord's midpoint, so segments farther than that plus radius are skipped.
    """
    p = states[:, 0:3]
    if len(p) < 2:
        return
    mid = 0.5 * (p[start:-1] + p[start + 1 :])
    half = 0.5 * np.linalg.norm(p[start + 1 :] - p[start:-1], axis=1)
    dt = np.diff(times_s[start:])
    speeds = np.linalg.norm(states[start:-1, 3:6], axis=1) + np.linalg.norm(states[start + 1 :, 3:6], axis=1)
    reach = half + 4.0 / 27.0 * dt * speeds + 1e-9
    gap = np.linalg.norm(mid - target_m, axis=1) - reach
    for k in np.flatnonzero(gap <= radius_m):
        yield start + int(k)


@dataclasses.dataclass(frozen=True)
class Passage:
    """One waypoint's reading: first entry into its ball, and the closest approach of that visit."""

    target_m: np.ndarray
    passed: bool
    entry_time_s: float  # nan when never passed
    closest_m: float  # over the visit (or over the whole searched path when never passed)
    segment: int  # where the search for the next waypoint resumes (-1 when never passed)


@dataclasses.dataclass(frozen=True)
class FlightVerdict:
    """The oracle's reading of a flight."""

    passages: list[Passage]
    capture_time_s: float | None
    final_error_m: float  # at the last sample
    final_speed_mps: float

    @property
    def passed(self) -> list[bool]:
        """Return, per interior waypoint, whether it was passed in order."""
        return [p.passed for p in self.passages]

    @property
    def closest_m(self) -> list[float]:
        """Return each interior waypoint's closest approach [m]."""
        return [p.closest_m for p in self.passages]

    @property
    def success(self) -> bool:
        """Return True when every waypoint was passed in order and the rest point captured."""
        return all(self.passed) and self.capture_time_s is not None


def judge(
    times_s: np.ndarray,
    states: np.ndarray,
    mission: Mission,
    rho_m: float,
    capture_speed_mps: float,
) -> FlightVerdict:
    """Judge a flight from the plant's states.

    Parameters
    ----------
    times_s : (n,) array
        Sample times [s], increasing.
    states : (n, 12) array
        The plant's states.
    mission : Mission
        Interior waypoints (passed within rho_m, in order) and the final rest point.
    rho_m : float
        Waypoint tolerance [m].
    capture_speed_mps : float
        Capture: within rho_m of the final point and no faster than this [m/s].
    """
    times_s = np.asarray(times_s, float)
    states = np.asarray(states, float).reshape(-1, 12)
    if times_s.shape[0] != states.shape[0] or times_s.shape[0] == 0:
        raise ValueError("need as many sample times as states, at least one")
    if np.any(np.diff(times_s) <= 0) or not np.all(np.isfinite(states)):
        raise ValueError("sample times must increase and states be finite")
    passages: list[Passage] = []
    seg = 0
    for w in mission.waypoints_m.reshape(-1, 3):
        entry = None
        for i in _candidate_segments(times_s, states, w, rho_m, seg):
            s = _entry_on_cubic(_segment(times_s, states, i), w, rho_m)
            if s is not None:
                entry = (i, float(times_s[i] + s * (times_s[i + 1] - times_s[i])))
                break
        if entry is None:
            closest, _ = closest_approach(times_s, states, w, seg)
            passages.append(Passage(w, False, math.nan, closest, -1))
            break
        i, t_in = entry
        # The visit: from the entry to where the path leaves the ball again.
        out = i
        while out + 1 < len(times_s) - 1 and np.linalg.norm(states[out + 1, 0:3] - w) <= rho_m:
            out += 1
        closest, _ = closest_approach(times_s[: out + 2], states[: out + 2], w, i)
        passages.append(Passage(w, True, t_in, closest, i))
        seg = i
    while len(passages) < len(mission.waypoints_m):
        w = mission.waypoints_m[len(passages)]
        passages.append(Passage(w, False, math.nan, math.inf, -1))
    capture = None
    if all(p.passed for p in passages):
        p = states[:, 0:3]
        near = np.linalg.norm(p - mission.final_position_m, axis=1) <= rho_m
        slow = np.linalg.norm(states[:, 3:6], axis=1) <= capture_speed_mps
        ok = np.flatnonzero(near & slow & (np.arange(len(p)) >= seg))
        capture = float(times_s[ok[0]]) if ok.size else None
    return FlightVerdict(
        passages,
        capture,
        float(np.linalg.norm(states[-1, 0:3] - mission.final_position_m)),
        float(np.linalg.norm(states[-1, 3:6])),
    )


# ---------------------------------------------------------------------------------------------
# Bounds on plans and on flown states


def assert_plan_within_bounds(
    durations_s: np.ndarray,
    states: np.ndarray,
    controls: np.ndarray,
    limits: Limits,
    duration_range_s: tuple[float, float] | None = None,
    what: str = "plan",
) -> None:
    """Assert every node of a plan inside the input box and the tilt bound.

    The tilt bound holds at the nodes from node 2 of the first phase on; node 0 is
    the measured state and node 1 may stay as tilted as it is (``WaypointOcp.bounds``).

    Parameters
    ----------
    durations_s : (K,) array
        Phase durations [s].
    states : (K, N+1, 12) array
    controls : (K, N+1, 4) array
    limits : Limits
    duration_range_s : (min, max), optional
        Bounds on each phase's duration [s].
    """
    durations_s, states, controls = (np.asarray(a, float) for a in (durations_s, states, controls))
    assert (
        np.all(np.isfinite(durations_s)) and np.all(np.isfinite(states)) and np.all(np.isfinite(controls))
    ), f"{what}: non-finite values"
    lower, upper = limits.input_bounds()
    low_by = np.max(lower - controls)
    high_by = np.max(controls - upper)
    assert max(low_by, high_by) <= BOUND_TOLERANCE, (
        f"{what}: controls outside the input box by {max(low_by, high_by):.3g}"
    )
    tilt = np.abs(states[..., 6:8]).copy()
    x0_tilt = np.max(tilt[0, 0])
    tilt[0, 0:2] = np.minimum(tilt[0, 0:2], limits.tilt_max_rad)  # checked against x0 below
    worst = float(np.max(tilt))
    assert worst <= limits.tilt_max_rad + BOUND_TOLERANCE, (
        f"{what}: tilt {worst:.4f} rad beyond {limits.tilt_max_rad}"
    )
    first_two = float(np.max(np.abs(states[0, 0:2, 6:8])))
    assert first_two <= max(limits.tilt_max_rad, x0_tilt) + BOUND_TOLERANCE, f"{what}: node 1 tilted past x0"
    if duration_range_s is not None:
        lo, hi = duration_range_s
        assert np.all(durations_s >= lo - BOUND_TOLERANCE) and np.all(durations_s <= hi + BOUND_TOLERANCE), (
            f"{what}: phase durations {durations_s} outside [{lo}, {hi}]"
        )


def assert_commands_within_bounds(commands: np.ndarray, limits: Limits, what: str = "commands") -> None:
    """Assert every command (m, 4) finite and inside the input box, exactly."""
    u = np.asarray(commands, float).reshape(-1, 4)
    assert u.shape[0] > 0, f"{what}: none"
    assert np.all(np.isfinite(u)), f"{what}: non-finite"
    lower, upper = limits.input_bounds()
    assert np.all(u >= lower) and np.all(u <= upper), (
        f"{what}: outside the input box by {max(np.max(lower - u), np.max(u - upper)):.3g}"
    )


def max_tilt_rad(states: np.ndarray) -> float:
    """Return the largest |phi| or |theta| over flown states (n, 12) [rad]."""
    return float(np.max(np.abs(np.asarray(states, float).reshape(-1, 12)[:, 6:8])))


def assert_flown_within_tilt(
    states: np.ndarray, limits: Limits, margin_rad: float, what: str = "flight"
) -> None:
    """Assert every flown |phi|, |theta| within the tilt bound plus a stated margin.

    The planner bounds tilt at its nodes only; the flown path may exceed it a little
    between nodes and under a disturbance. Each caller states its margin and why.
    """
    tilt = max_tilt_rad(states)
    assert np.all(np.isfinite(states)), f"{what}: non-finite state"
    assert tilt <= limits.tilt_max_rad + margin_rad, (
        f"{what}: tilted to {tilt:.3f} rad, beyond {limits.tilt_max_rad} + {margin_rad} rad"
    )


# ---------------------------------------------------------------------------------------------
# Every plan an in-process test produces


def lobatto_nodes(n: int) -> np.ndarray:
    """Return the n+1 Legendre-Gauss-Lobatto points on [-1, 1]: -1, the roots of P_n', 1.

    Computed here from numpy's Legendre class, not with the product's ``lgl`` module.
    """
    inner = np.polynomial.legendre.Legendre.basis(n).deriv().roots()
    return np.concatenate([[-1.0], np.sort(inner.real), [1.0]])


def resample_phase(values: np.ndarray, to_nodes: int) -> np.ndarray:
    """Return a phase's polynomial, given at its N+1 LGL points, at the to_nodes+1 LGL points.

    Parameters
    ----------
    values : (N+1, m) array
        Values at the LGL points of degree N.
    to_nodes : int
        Degree of the target grid.
    """
    values = np.asarray(values, float)
    src = lobatto_nodes(values.shape[0] - 1)
    dst = lobatto_nodes(to_nodes)
    # Lagrange basis of the source grid evaluated at the destination points.
    basis = np.ones((dst.size, src.size))
    for j in range(src.size):
        for m in range(src.size):
            if m != j:
                basis[:, j] *= (dst - src[m]) / (src[j] - src[m])
    return basis @ values


@dataclasses.dataclass
class PlanAudit:
    """What :func:`audit_plans` checked."""

    limits: Limits
    duration_range_s: tuple[float, float] | None
    checked: int = 0
    max_control_overshoot: float = -math.inf  # max over plans of (u - bound) at the nodes, <= 0 inside
    max_tilt_rad: float = 0.0  # largest node tilt beyond node 1 of the first phase


@contextlib.contextmanager
def audit_plans(limits: Limits, duration_range_s: tuple[float, float] | None = None) -> Iterator[PlanAudit]:
    """Check every trajectory any ``WaypointOcp.solve`` returns while the block runs.

    Every solution with a trajectory is checked, whatever its status: IPOPT keeps
    variable bounds through its iterations, so a limited iterate must honour them too.
    The bounds hold at the NLP's own nodes: a later phase solved with fewer nodes
    (``OcpSettings.nodes_later_phases``) is checked at its own LGL points, the
    returned trajectory's N-point samples of it being interpolations in between.
    """
    from vhmpc_ros.core.ocp import WaypointOcp

    audit = PlanAudit(limits, duration_range_s)
    original = WaypointOcp.solve
    lower, upper = limits.input_bounds()

    def checked_solve(self, *args, **kwargs):
        sol = original(self, *args, **kwargs)
        traj = sol.trajectory
        if traj is not None:
            nodes = self.phase_nodes
            states = [resample_phase(traj.states[k], n) for k, n in enumerate(nodes)]
            controls = [resample_phase(traj.controls[k], n) for k, n in enumerate(nodes)]
            what = f"plan {audit.checked} ({sol.status.value})"
            for k in range(len(nodes)):
                first = k == 0
                st = states[k] if first else np.concatenate([states[0][:2], states[k]])
                ctl = controls[k] if first else np.concatenate([controls[0][:2], controls[k]])
                assert_plan_within_bounds(
                    traj.durations_s[k : k + 1], st[None], ctl[None], limits, duration_range_s,
                    what=f"{what}, phase {k}",
                )  # fmt: skip
                over = max(float(np.max(lower - controls[k])), float(np.max(controls[k] - upper)))
                audit.max_control_overshoot = max(audit.max_control_overshoot, over)
                tilt = np.abs(states[k][:, 6:8])
                if first:
                    tilt[0:2] = 0.0
                audit.max_tilt_rad = max(audit.max_tilt_rad, float(np.max(tilt)))
            audit.checked += 1
        return sol

    with pytest.MonkeyPatch.context() as mp:  # undone on exit, also in module-scoped fixtures
        mp.setattr(WaypointOcp, "solve", checked_solve)
        yield audit
