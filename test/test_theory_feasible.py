"""The certified feasible trajectory behind t_max_certified_s: it flies the model, its checks hold.

A flat rest-to-rest segment must be a trajectory of eq. 2.6 (its state derivative equals
f(x, u) at every instant), start and end at rest, and the interval bounds of thrust,
torques, tilt and cost must contain a dense sample of the same quantities while staying
close to it. Its cost bounds the optimum from above: checked against the offline plan.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from vhmpc_ros.core.model import dynamics_numpy
from vhmpc_ros.core.ocp import running_cost
from vhmpc_ros.core.params import NX, Mission, load_config
from vhmpc_ros.tools import feasible as fz
from vhmpc_ros.tools.intervals import Interval, i_fabs
from vhmpc_ros.tools.theory import PlanSolver

CFG = load_config()
START_M = np.zeros(3)
END_M = np.array([10.0, 10.0, 15.0])  # the thesis mission's first waypoint


def _dense(
    traj: ca.Function, duration_s: float, count: int = 4001
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts = np.linspace(0.0, duration_s, count)
    x, u, sphi, tth, lift = traj.map(count)(ts.reshape(1, -1))
    return ts, np.asarray(x), np.vstack([np.asarray(u), np.asarray(sphi), np.asarray(tth), np.asarray(lift)])


def test_a_flat_segment_is_a_trajectory_of_the_model_from_rest_to_rest() -> None:
    duration = 5.0
    traj = fz.flat_trajectory(CFG, START_M, END_M, duration)
    t = ca.SX.sym("t")
    x, u, *_ = traj(t)
    xdot = ca.Function("xdot", [t], [ca.jacobian(x, t), x, u])
    worst = 0.0
    for ti in np.linspace(0.05, duration - 0.05, 57):
        dx, xi, ui = (np.asarray(v).ravel() for v in xdot(ti))
        worst = max(worst, float(np.max(np.abs(dx - dynamics_numpy(xi, ui, CFG.vehicle)))))
    assert worst < 1e-9
    hover = np.array([CFG.vehicle.hover_thrust_n, 0.0, 0.0, 0.0])
    for ti, point in ((0.0, START_M), (duration, END_M)):
        xi, ui = (np.asarray(v).ravel() for v in traj(ti)[:2])
        np.testing.assert_allclose(xi[0:3], point, atol=1e-12)
        np.testing.assert_allclose(xi[3:], np.zeros(NX - 3), atol=1e-12)
        np.testing.assert_allclose(ui, hover, atol=1e-9)


def test_the_certified_checks_contain_a_dense_sample_and_are_tight() -> None:
    duration = 5.0
    checks = fz._certified_segment_checks(CFG, START_M, END_M, duration)
    ts, _, out = _dense(fz.flat_trajectory(CFG, START_M, END_M, duration), duration)
    u, sphi, tth, lift = out[0:4], out[4], out[5], out[6]
    assert checks["thrust_lo"] <= np.min(u[0]) and np.max(u[0]) <= checks["thrust_hi"]
    assert np.all(np.max(np.abs(u[1:4]), axis=1) <= checks["torque_abs"])
    assert np.max(np.abs(sphi)) <= checks["sin_phi"] and np.max(np.abs(tth)) <= checks["tan_theta"]
    assert 0 < checks["lift_lo"] <= np.min(lift)
    cost = running_cost(u, CFG.mpc.gamma, CFG.mpc.torque_regularization, CFG.limits)
    integral = float(np.sum(0.5 * (cost[1:] + cost[:-1]) * np.diff(ts)))
    assert integral <= checks["cost_upper"] <= 1.01 * integral
    assert checks["thrust_hi"] <= 1.1 * np.max(u[0])
    # The torques (fourth derivatives through several quotients) are bounded more loosely, which
    # only makes the chosen durations longer; the cost bound is what t_max_certified_s reports.


def test_a_segment_too_fast_for_the_thrust_fails_the_check() -> None:
    # 20.6 m in 1 s needs far more than the 2.5 g of thrust available.
    assert not fz._segment_feasible(CFG, fz._certified_segment_checks(CFG, START_M, END_M, 1.0))
    short = dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, phase_duration_max_s=1.5))
    with pytest.raises(ValueError, match="no certified flat segment"):
        fz.certified_feasible_trajectory(short, Mission(np.zeros((0, 3)), END_M), np.zeros(NX))
    moving = np.zeros(NX)
    moving[3] = 1.0
    with pytest.raises(ValueError, match="at rest"):
        fz.certified_feasible_trajectory(CFG, Mission(np.zeros((0, 3)), END_M), moving)


def test_the_feasible_cost_bounds_the_optimal_plan() -> None:
    mission = Mission(np.zeros((0, 3)), END_M)
    feasible = fz.certified_feasible_trajectory(CFG, mission, np.zeros(NX))
    seg = feasible.segments[0]
    assert fz._segment_feasible(CFG, fz._certified_segment_checks(CFG, START_M, END_M, seg.duration_s))
    sol = PlanSolver(CFG, mission).solve(np.zeros(NX), 0)  # the controller's own NLP
    assert sol.status.usable
    t_f = float(np.sum(sol.trajectory.durations_s))
    assert t_f <= sol.cost <= feasible.cost_upper  # t_f* <= J* <= J(feasible)


def test_interval_abs_contains_every_value() -> None:
    rng = np.random.default_rng(3)
    lo = rng.uniform(-3, 3, 200)
    hi = lo + rng.uniform(0, 3, 200)
    out = i_fabs(Interval(lo, hi))
    for a, b, c, d in zip(lo, hi, out.lo, out.hi):
        values = np.abs(np.linspace(a, b, 101))
        assert c <= values.min() and values.max() <= d
        assert c == pytest.approx(values.min(), abs=0.03 * (b - a) + 1e-12) and d == pytest.approx(
            values.max()
        )
