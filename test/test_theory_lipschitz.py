"""Lemma 3 fails at a rest target: t_f* grows like sqrt(distance), checked against the product's own NLP.

The derivation (docs/theory.md, "L_t and L_J are infinite"): the height of every admissible
quadrotor trajectory is a double integrator with z'' in [-a_down, a_up], so from the final
rest state displaced vertically by d every trajectory lasts at least c sqrt(d), and level
bang-bang thrust attains it when F_min = 0. These tests solve that problem with the
controller's WaypointOcp (the minimum-time cost: gamma = 0, no torque term) and compare.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from vhmpc_ros.core.controller import MUMPS_OPTIONS
from vhmpc_ros.core.lgl import lgl_nodes
from vhmpc_ros.core.ocp import OcpSettings, WaypointOcp
from vhmpc_ros.core.params import NX, load_config
from vhmpc_ros.core.trajectory import Trajectory
from vhmpc_ros.tools import theory

ROOT = Path(__file__).resolve().parents[1]
CFG = load_config()
N_NODES = 12
NLP_REL_TOL = 0.02  # the LGL polynomial cannot switch the thrust sharply: t* is 1.2 % long at N = 12
NO_INTERIOR = np.zeros((0, 3))


@pytest.fixture(scope="module")
def ocp() -> WaypointOcp:
    settings = OcpSettings.from_mpc(
        CFG.mpc, 1, terminal="rest", torque_regularization=0.0, nodes_per_phase=N_NODES, tol=1e-10,
        extra_options=MUMPS_OPTIONS,
    )  # fmt: skip
    return WaypointOcp(CFG.vehicle, CFG.limits, settings)


def _time_constant() -> float:
    a_up, a_down = theory.vertical_acceleration_range(CFG.vehicle, CFG.limits)
    return theory.double_integrator_time_constant(a_up, a_down)


def _minimum_time(
    ocp: WaypointOcp, x0: np.ndarray, guess: Trajectory | None = None
) -> tuple[float, Trajectory]:
    sol = ocp.solve(x0, NO_INTERIOR, np.zeros(NX), 0.0, guess=guess)
    assert sol.status.usable, sol.solver_status
    return float(np.sum(sol.trajectory.durations_s)), sol.trajectory


def test_the_time_constant_by_hand() -> None:
    # |u| <= a_max both ways: rest to rest over d in 2 sqrt(d / a_max).
    rest_to_rest = theory.double_integrator_time_constant(4.0, 4.0) * math.sqrt(9.0)
    assert rest_to_rest == pytest.approx(2 * math.sqrt(9 / 4))
    a_up, a_down = theory.vertical_acceleration_range(CFG.vehicle, CFG.limits)
    g = CFG.vehicle.gravity_mps2
    assert a_up == pytest.approx(1.5 * g, rel=2e-4) and a_down == g  # F_max = 2.5 m g, F_min = 0
    assert _time_constant() == pytest.approx(math.sqrt(10 / (3 * g)), rel=1e-4)


def test_rest_to_rest_vertical_minimum_time_of_the_nlp_is_c_sqrt_d(ocp: WaypointOcp) -> None:
    c = _time_constant()
    distances = [1.0, 0.25, 0.0625, 0.015625]  # the last: 0.074 s, above the 0.02 s duration floor
    times = []
    for d in distances:
        x0 = np.zeros(NX)
        x0[2] = -d  # at rest d below the final rest state
        t, traj = _minimum_time(ocp, x0)
        assert np.max(np.abs(traj.states[..., 6:12])) < 1e-6  # level all the way: the vertical problem
        assert t == pytest.approx(c * math.sqrt(d), rel=NLP_REL_TOL)
        assert t >= c * math.sqrt(d)  # the certified lower bound
        times.append(t)
    # The difference quotient between d and d/4 is (2/3) c / sqrt(d): it grows like d^-1/2 without bound.
    quotients = [(times[i] - times[i + 1]) / (0.75 * distances[i]) for i in range(3)]
    for d, q in zip(distances, quotients):
        assert q * math.sqrt(d) == pytest.approx(2 / 3 * c, rel=NLP_REL_TOL)
    assert quotients[-1] / quotients[0] == pytest.approx(4.0, rel=1e-3)  # d 16 times smaller: sqrt(16)


def test_a_braking_arc_is_not_lipschitz_and_its_time_to_go_does_not_help(ocp: WaypointOcp) -> None:
    a_up, a_down = theory.vertical_acceleration_range(CFG.vehicle, CFG.limits)
    c = theory.double_integrator_time_constant(a_up, a_down)
    v = 3.0  # descending at 3 m/s from where full thrust stops it exactly at the target
    base = np.zeros(NX)
    base[2], base[5] = v * v / (2 * a_up), -v
    t_base_exact, _ = theory.braking_arc_minimum_time(v, 0.0, a_up, a_down)
    # The full-thrust arc, as a guess: the NLP keeps it (IPOPT from its default guess stops at 0.224 s).
    nodes = (lgl_nodes(N_NODES) + 1) / 2 * t_base_exact
    states = np.zeros((1, N_NODES + 1, NX))
    states[0, :, 2] = base[2] - v * nodes + a_up * nodes**2 / 2
    states[0, :, 5] = -v + a_up * nodes
    controls = np.zeros((1, N_NODES + 1, 4))
    controls[0, :, 0] = CFG.limits.thrust_max_n
    t_base, _ = _minimum_time(ocp, base, Trajectory(0.0, np.array([t_base_exact]), states, controls))
    assert t_base == pytest.approx(t_base_exact, rel=1e-6)
    for delta in (0.1, 0.01, 0.001):
        closer = base.copy()
        closer[2] -= delta
        _, lower = theory.braking_arc_minimum_time(v, delta, a_up, a_down)
        t, _ = _minimum_time(ocp, closer)  # from the default guess (from the braking arc IPOPT fails)
        assert t >= lower - 1e-9  # the NLP never beats the certified bound
        assert (t - t_base) / delta >= c / math.sqrt(delta)  # unbounded as delta -> 0


def test_the_braking_arc_bound_is_attained_by_bang_bang() -> None:
    a_up, a_down = theory.vertical_acceleration_range(CFG.vehicle, CFG.limits)
    v, delta = 3.0, 0.04
    _, t_closer = theory.braking_arc_minimum_time(v, delta, a_up, a_down)
    # Full thrust past the stop, then none: z'' = a_up for t1, -a_down for t2, ending at rest at z = 0.
    s = math.sqrt(2 * delta * a_down / (a_up * (a_up + a_down)))
    t1 = v / a_up + s
    w = -v + a_up * t1
    t2 = w / a_down
    z = v * v / (2 * a_up) - delta - v * t1 + a_up * t1**2 / 2 + w * t2 - a_down * t2**2 / 2
    assert abs(z) < 1e-12 and t1 + t2 == pytest.approx(t_closer, rel=1e-12)


def test_a_vehicle_that_cannot_lift_is_refused() -> None:
    weak = dataclasses.replace(CFG.limits, thrust_max_n=0.9 * CFG.vehicle.hover_thrust_n)
    with pytest.raises(ValueError, match="F_max > m g"):
        theory.vertical_acceleration_range(CFG.vehicle, weak)
    with pytest.raises(ValueError):
        theory.braking_arc_minimum_time(0.0, 0.1, 1.0, 1.0)


def test_bounds_mark_L_t_and_L_J_certified_infinite_with_the_reason() -> None:
    for quantity in ("t_f*", "J*"):
        doc = theory.final_time_not_lipschitz(CFG, quantity).to_json()
        assert doc["status"] == "certified" and doc["value"] is None  # JSON has no inf
        assert doc["details"]["infinite"] is True and doc["details"]["exponent"] == 0.5
        assert f"{quantity}(x_f) = 0" in doc["method"] and "sqrt(d)" in doc["method"]
        quotients = doc["details"]["quotient_lower_bounds"]
        assert quotients["0.01"] == pytest.approx(_time_constant() / 0.1)
    for name in ("bounds_mission", "bounds_pass_through", "bounds_reduced"):
        report = (ROOT / "docs" / "theory_reports" / f"{name}.md").read_text()
        assert "| L_t_certified | inf | certified |" in report, name
        assert "| L_J_certified | inf | certified |" in report, name
        assert "| w_max_decrease_certified | 0 | certified |" in report, name


def test_horizontal_minimum_time_of_the_nlp_respects_the_quarter_power_bound(ocp: WaypointOcp) -> None:
    c4 = theory.horizontal_time_constant(CFG.vehicle, CFG.limits)
    times = []
    for d in (1 / 16, 1 / 256, 1 / 4096):
        x0 = np.zeros(NX)
        x0[0] = -d  # at rest d behind the final rest state along x
        t, _ = _minimum_time(ocp, x0)
        assert t >= c4 * d**0.25  # the certified lower bound (tilt through rate through torque)
        times.append(t)
    # The NLP's t* follows the bound's power: 16 times closer takes half the time (d^1/4), not a quarter.
    for longer, shorter in zip(times, times[1:]):
        assert longer / shorter == pytest.approx(2.0, rel=0.02)


def test_the_horizontal_bound_needs_a_symmetric_vehicle() -> None:
    lopsided = dataclasses.replace(CFG.vehicle, inertia_yy_kgm2=2 * CFG.vehicle.inertia_xx_kgm2)
    with pytest.raises(ValueError, match="I_xx = I_yy"):
        theory.horizontal_time_constant(lopsided, CFG.limits)
    details = theory.final_time_not_lipschitz(dataclasses.replace(CFG, vehicle=lopsided)).details
    assert details["horizontal_time_constant_s_per_m_quarter"] is None and details["infinite"] is True
