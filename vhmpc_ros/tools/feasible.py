"""A certified feasible trajectory of the quadrotor through a mission, and the bound on t*_max it gives.

Any trajectory that is feasible for the problem the controller solves costs at least
the optimum: J*(x_0) <= J(feasible). Since the running cost is at least 1,
t_f*(x) <= J*(x); along the optimal undisturbed flight from x_0 the principle of
optimality gives J*(x(t)) = J*(x_0) - int_0^t L <= J*(x_0). Hence

    t*_max (over the optimal flight from x_0) <= J*(x_0) <= J(feasible).

The feasible trajectory is built from the model's differential flatness (eq. 2.6 with
yaw held at 0): on each segment, rest at one point to rest at the next, the position
follows p(t) = A + (B - A) s(t / T) with s the degree-9 smoothstep (its derivatives of
orders 1-4 vanish at both ends, so the vehicle is at rest, level, with zero rates and
torques at every waypoint). The thrust, attitude, rates and torques follow in closed
form from p'' .. p'''' (``flat_trajectory``). Feasibility is certified by interval
arithmetic (``vhmpc_ros.tools.intervals``) over sub-intervals of time covering each
segment: the thrust and torques within their bounds and |phi|, |theta| within the
tilt bound at every instant (via |sin phi| and |tan theta|), and the cost integral
bounded from above by the sum of the certified maxima of L times the sub-interval
widths. T is the shortest passing duration of a 5 % geometric grid starting at the
bang-bang time at full spare thrust (found by exponential search and bisection).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import casadi as ca
import numpy as np

from vhmpc_ros.core.ocp import running_cost
from vhmpc_ros.core.params import NX, Config, Mission
from vhmpc_ros.tools.intervals import Interval, interval_eval

# Degree-9 smoothstep: s(0) = 0, s(1) = 1, s^(k)(0) = s^(k)(1) = 0 for k = 1..4 (Horner coefficients of
# tau^5 (126 - 420 tau + 540 tau^2 - 315 tau^3 + 70 tau^4), highest power first).
SMOOTHSTEP9 = (70.0, -315.0, 540.0, -420.0, 126.0, 0.0, 0.0, 0.0, 0.0, 0.0)
TIME_PIECES = 4000  # sub-intervals of each segment for the interval check
DURATION_START_S = 0.5  # shortest duration tried per segment
DURATION_GROWTH = 1.05  # ratio of neighbouring durations on the grid searched


@dataclasses.dataclass(frozen=True)
class FeasibleSegment:
    """One certified rest-to-rest segment."""

    start_m: np.ndarray
    end_m: np.ndarray
    duration_s: float
    cost_upper: float  # certified upper bound of int L dt over the segment
    thrust_max_n: float  # certified upper bounds over the segment
    torque_abs_max_nm: np.ndarray  # (3,)
    tilt_sin_phi_max: float
    tilt_tan_theta_max: float


@dataclasses.dataclass(frozen=True)
class FeasibleTrajectory:
    """A mission flown rest to rest at every waypoint, certified feasible, and its cost bound."""

    segments: list[FeasibleSegment]

    @property
    def duration_s(self) -> float:
        """Return the total time [s]."""
        return float(sum(s.duration_s for s in self.segments))

    @property
    def cost_upper(self) -> float:
        """Return the certified upper bound of J over the whole mission."""
        return float(sum(s.cost_upper for s in self.segments))

    def describe(self) -> dict[str, Any]:
        """Return JSON-ready data."""
        return {
            "segments": [
                {
                    "start_m": s.start_m.tolist(),
                    "end_m": s.end_m.tolist(),
                    "duration_s": s.duration_s,
                    "cost_upper": s.cost_upper,
                    "thrust_max_n": s.thrust_max_n,
                    "torque_abs_max_nm": s.torque_abs_max_nm.tolist(),
                    "sin_phi_abs_max": s.tilt_sin_phi_max,
                    "tan_theta_abs_max": s.tilt_tan_theta_max,
                }
                for s in self.segments
            ],
            "duration_s": self.duration_s,
            "cost_upper": self.cost_upper,
            "time_pieces_per_segment": TIME_PIECES,
        }


def _horner(coeffs: tuple[float, ...], x: Any) -> Any:
    out = coeffs[0] * ca.SX.ones(1)
    for c in coeffs[1:]:
        out = out * x + c
    return out


def flat_trajectory(cfg: Config, start_m: np.ndarray, end_m: np.ndarray, duration_s: float) -> ca.Function:
    """Return the CasADi SX Function t -> (x[12], u[4]) of one rest-to-rest flat segment.

    Parameters
    ----------
    cfg : the vehicle (mass, inertia, gravity) and the running cost's parameters.
    start_m, end_m : (3,) rest points A and B [m].
    duration_s : T [s]; t runs over [0, T].

    Returns
    -------
    ca.Function
        ``traj(t) -> [x, u, sin_phi, tan_theta, lift_mps2]``: the state (yaw 0) and input
        that make the model follow p(t) = A + (B - A) s(t / T) exactly (up to rounding),
        and the quantities the tilt check bounds (lift_mps2 = z'' + g).
    """
    vp = cfg.vehicle
    t = ca.SX.sym("t")
    tau = t / duration_s
    s = _horner(SMOOTHSTEP9, tau)
    delta = ca.DM(np.asarray(end_m, float) - np.asarray(start_m, float))
    pos = ca.DM(np.asarray(start_m, float)) + delta * s
    vel = ca.jacobian(pos, t)
    acc = ca.jacobian(vel, t)
    c = acc + ca.DM([0.0, 0.0, vp.gravity_mps2])  # F/m along the body z axis
    jerk = ca.jacobian(c, t)
    cx, cy, cz = c[0], c[1], c[2]
    jx, jy, jz = jerk[0], jerk[1], jerk[2]
    rho = ca.sqrt(cx * cx + cz * cz)
    norm = ca.sqrt(cx * cx + cy * cy + cz * cz)
    thrust = vp.mass_kg * norm
    sphi, cphi = -cy / norm, rho / norm  # b = c / |c| = [s_theta c_phi, -s_phi, c_theta c_phi]
    sth, cth = cx / rho, cz / rho
    rho_dot = (cx * jx + cz * jz) / rho
    phi_dot = -(jy * rho - cy * rho_dot) / (rho * rho + cy * cy)  # phi = -atan(c_y / rho)
    theta_dot = (jx * cz - cx * jz) / (cx * cx + cz * cz)  # theta = atan(c_x / c_z)
    # psi = 0 and psi' = 0: the inverse Euler kinematics give the body rates.
    p_rate, q_rate, r_rate = phi_dot, cphi * theta_dot, -sphi * theta_dot
    rates = ca.vertcat(p_rate, q_rate, r_rate)
    rates_dot = ca.jacobian(rates, t)
    ixx, iyy, izz = vp.inertia_xx_kgm2, vp.inertia_yy_kgm2, vp.inertia_zz_kgm2
    torque = ca.vertcat(
        ixx * rates_dot[0] - (iyy - izz) * q_rate * r_rate,
        iyy * rates_dot[1] - (izz - ixx) * p_rate * r_rate,
        izz * rates_dot[2] - (ixx - iyy) * p_rate * q_rate,
    )
    phi = -ca.atan2(cy, rho)
    theta = ca.atan2(cx, cz)
    x = ca.vertcat(pos, vel, phi, theta, ca.SX.zeros(1), rates)
    u = ca.vertcat(thrust, torque)
    return ca.Function(
        "flat_segment",
        [t],
        [x, u, sphi, sth / cth, cz],
        ["t"],
        ["x", "u", "sin_phi", "tan_theta", "lift_mps2"],
    )


def _certified_segment_checks(cfg: Config, start_m: np.ndarray, end_m: np.ndarray, duration_s: float) -> dict:
    """Return certified bounds over [0, T]: thrust, |torques|, |sin phi|, |tan theta|, c_z, the cost integral.

    |sin phi| and |tan theta| bound the tilt because phi = -atan(c_y / rho) lies in
    (-pi/2, pi/2) always and theta = atan(c_x / c_z) does while c_z = z'' + g > 0.
    """
    full = flat_trajectory(cfg, start_m, end_m, duration_s)
    t = ca.SX.sym("t")
    _, u, sphi, tth, lift = full(t)
    lim = cfg.limits
    cost = running_cost(u, cfg.mpc.gamma, cfg.mpc.torque_regularization, lim)
    fn = ca.Function("flat_checks", [t], [u, sphi, tth, cost, lift])
    edges = np.linspace(0.0, duration_s, TIME_PIECES + 1)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):  # unbounded pieces fail the check
        (u_iv, sphi_iv, tth_iv, cost_iv, lift_iv) = interval_eval(fn, [Interval(edges[:-1], edges[1:])])
    widths = np.diff(edges)
    return {
        "thrust_lo": float(np.min(u_iv[0].lo)),
        "thrust_hi": float(np.max(u_iv[0].hi)),
        "torque_abs": np.array([float(np.max(v.mag)) for v in u_iv[1:4]]),
        "sin_phi": float(np.max(sphi_iv[0].mag)),
        "tan_theta": float(np.max(tth_iv[0].mag)),
        "lift_lo": float(np.min(lift_iv[0].lo)),
        "cost_upper": float(np.sum(cost_iv[0].hi * widths) * (1 + 1e-12)),
    }


def _segment_feasible(cfg: Config, checks: dict) -> bool:
    lim = cfg.limits
    torque_max = np.array([lim.torque_xy_max_nm, lim.torque_xy_max_nm, lim.torque_z_max_nm])
    tilt = lim.tilt_max_rad
    return bool(
        checks["thrust_lo"] >= lim.thrust_min_n
        and checks["thrust_hi"] <= lim.thrust_max_n
        and np.all(checks["torque_abs"] <= torque_max)
        and checks["sin_phi"] <= math.sin(tilt)
        and checks["tan_theta"] <= math.tan(tilt)
        and checks["lift_lo"] > 0.0  # c_z > 0: theta = atan(c_x / c_z) within (-pi/2, pi/2)
        and all(math.isfinite(v) for v in (checks["thrust_hi"], checks["cost_upper"]))
    )


def certified_feasible_trajectory(
    cfg: Config, mission: Mission, initial_state: np.ndarray
) -> FeasibleTrajectory:
    """Return a certified feasible rest-to-rest trajectory through the mission from ``initial_state``.

    Raises
    ------
    ValueError
        When the start is not at rest and level with yaw 0, the final yaw is not 0, or no
        duration up to the phase-duration bound passes the check on some segment.
    """
    x0 = np.asarray(initial_state, float).reshape(NX)
    if np.any(np.abs(x0[3:]) > 0.0) or mission.final_yaw_rad != 0.0:
        raise ValueError("the flat construction starts at rest, level, yaw 0, and ends at yaw 0")
    points = np.vstack([x0[0:3], mission.targets()])
    return FeasibleTrajectory([_certified_segment(cfg, a, b) for a, b in zip(points[:-1], points[1:])])


def _certified_segment(cfg: Config, start_m: np.ndarray, end_m: np.ndarray) -> FeasibleSegment:
    """Return the flat segment of the shortest passing duration on the grid T_0 DURATION_GROWTH^k.

    Exponential search then bisection over k: where the check passes for every duration
    beyond the first that passes (as it does once the accelerations shrink with T), this
    is the first passing grid point; otherwise still a passing (certified) one.
    """
    t_min, t_max = cfg.mpc.phase_duration_min_s, cfg.mpc.phase_duration_max_s
    vp, lim = cfg.vehicle, cfg.limits
    # No rest-to-rest flight is faster than bang-bang at the full spare acceleration.
    spare_mps2 = max(lim.thrust_max_n / vp.mass_kg - vp.gravity_mps2, 1e-9)
    distance_m = float(np.linalg.norm(np.asarray(end_m) - np.asarray(start_m)))
    first = max(2.0 * math.sqrt(distance_m / spare_mps2), DURATION_START_S, t_min)
    refusal = f"no certified flat segment from {list(start_m)} to {list(end_m)} within {t_max:g} s"
    if first > t_max:
        raise ValueError(refusal)
    last_k = int(math.floor(math.log(t_max / first) / math.log(DURATION_GROWTH) + 1e-12))
    results: dict[int, dict | None] = {}

    def passing(k: int) -> bool:
        if k not in results:
            checks = _certified_segment_checks(cfg, start_m, end_m, first * DURATION_GROWTH**k)
            results[k] = checks if _segment_feasible(cfg, checks) else None
        return results[k] is not None

    failing, step, k = -1, 1, 0
    while not passing(k):
        failing = k
        if k == last_k:
            raise ValueError(refusal)
        k, step = min(k + step, last_k), 2 * step
    while k - failing > 1:
        mid = (failing + k) // 2
        if passing(mid):
            k = mid
        else:
            failing = mid
    checks = results[k]
    assert checks is not None
    return FeasibleSegment(
        np.array(start_m, float), np.array(end_m, float), first * DURATION_GROWTH**k, checks["cost_upper"],
        checks["thrust_hi"], checks["torque_abs"], checks["sin_phi"], checks["tan_theta"],
    )  # fmt: skip
