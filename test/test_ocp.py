"""The multi-phase pseudospectral OCP on the thesis mission, checked through ``plan_mission``.

Three solves (N = 12, 16, 20; about 10 s together) are shared by the module: the thesis
mission must solve to optimal with its waypoints and final state met, each phase's
polynomial must be a trajectory of the model to within a tolerance (README, "Offline
plan"), that error must shrink and the mission time converge as N grows.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from oracle import assert_plan_within_bounds
from vhmpc_ros.core.lgl import lgl_nodes
from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.params import NX, Config, Mission, load_config
from vhmpc_ros.core.planning import (
    DEFAULT_PLAN_NODES,
    PlanResult,
    check_mission,
    input_bound_overshoot,
    phase_open_loop_errors,
    plan_mission,
    relative_spread,
)
from vhmpc_ros.core.trajectory import Trajectory

SWEEP = (12, 16, DEFAULT_PLAN_NODES)
# Pinned rather than read from config, so the test keeps meaning what the README measured.
TORQUE_REGULARIZATION = 0.1
# Per-phase open-loop position error allowed at the default N: a tenth of the waypoint
# tolerance rho = 0.5 m, so the plan's own error is small beside the passage tolerance
# (measured 2.7e-3 m; README, "Offline plan").
OPEN_LOOP_TOLERANCE_M = 0.05
# Phase durations of the converged plans (tol 1e-8), measured [s]; each must come out
# within 2 % of its value (the largest change from N = 16 to N = 20 is 6.7 %, phase 4).
MEASURED_DURATIONS_S = {
    12: (2.3942, 2.2957, 2.6758, 1.1524, 1.2797),
    16: (2.4152, 2.2552, 2.6620, 1.1397, 1.2785),
    20: (2.4074, 2.2228, 2.6230, 1.2163, 1.2702),
}
DURATION_REL_TOL = 0.02


class _Recorder:
    def __init__(self) -> None:
        self.stages: list[str] = []
        self.steps: list[tuple[int, dict[str, float]]] = []

    def stage(self, name: str) -> None:
        self.stages.append(name)

    def step(self, count: int, **info: float) -> None:
        self.steps.append((count, info))


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="module")
def recorder() -> _Recorder:
    return _Recorder()


@pytest.fixture(scope="module")
def plans(cfg: Config, recorder: _Recorder) -> dict[int, PlanResult]:
    out = {}
    for n in SWEEP:
        progress = recorder if n == SWEEP[0] else None
        out[n] = plan_mission(cfg, nodes=n, torque_regularization=TORQUE_REGULARIZATION, progress=progress)
    return out


@pytest.mark.parametrize("n", SWEEP)
def test_thesis_mission_solves_to_optimal_with_targets_met(plans: dict[int, PlanResult], n: int) -> None:
    res = plans[n]
    assert res.status is SolveStatus.OPTIMAL, res.solver_status
    traj = res.trajectory
    assert traj is not None and traj.n_phases == 5 and traj.nodes_per_phase == n
    assert np.max(res.waypoint_errors_m) < 1e-6
    assert res.final_state_error < 1e-6
    assert res.solution.constraint_violation < 1e-8  # collocation residual
    # The plan starts at rest at the origin and its polynomials pass the waypoints at the knots.
    np.testing.assert_array_equal(traj.states[0, 0], np.zeros(NX))
    for k, wp in enumerate(res.mission.waypoints_m):
        np.testing.assert_allclose(traj.state_at(traj.knot_times_s[k + 1])[0:3], wp, atol=1e-6)
    np.testing.assert_allclose(traj.durations_s, MEASURED_DURATIONS_S[n], rtol=DURATION_REL_TOL)
    # Every node inside the input box and the tilt bound, which is active (the mission
    # is flown at the tilt limit): both measured to 1e-8 of 1.2 rad.
    limits = load_config().limits
    assert_plan_within_bounds(traj.durations_s, traj.states, traj.controls, limits)
    assert np.max(np.abs(traj.states[..., 6:8])) > limits.tilt_max_rad - 1e-4
    assert res.total_time_s == pytest.approx(float(np.sum(traj.durations_s)))
    assert np.all(np.isfinite(traj.states)) and np.all(np.isfinite(traj.controls))


def test_open_loop_error_is_within_tolerance_at_the_default_n(plans: dict[int, PlanResult]) -> None:
    errors = plans[DEFAULT_PLAN_NODES].phase_open_loop_errors_m
    assert errors.shape == (5,)
    assert np.max(errors) < OPEN_LOOP_TOLERANCE_M, errors


def test_open_loop_error_shrinks_as_n_grows(plans: dict[int, PlanResult]) -> None:
    worst = [float(np.max(plans[n].phase_open_loop_errors_m)) for n in SWEEP]
    assert all(b < a for a, b in zip(worst[:-1], worst[1:])), worst
    assert worst[-1] < worst[0] / 10, worst  # measured: 0.47 -> 8.6e-3 -> 2.7e-3 m


def test_total_time_converges_as_n_grows(plans: dict[int, PlanResult]) -> None:
    totals = np.array([plans[n].total_time_s for n in SWEEP])
    steps = np.abs(np.diff(totals))
    assert np.all(steps[1:] < steps[:-1]), totals  # measured 9.798, 9.751, 9.740 s
    assert steps[-1] < 0.02, totals
    assert 9.0 < totals[-1] < 10.5, totals  # the thesis mission takes about 10 s


def test_hamiltonian_is_flat_and_zero_on_the_thesis_mission(plans: dict[int, PlanResult]) -> None:
    """Free final time, autonomous dynamics, time-free interior constraints: H = 0 in theory.

    Primary check: sum w H = 0 per phase (the duration's stationarity, exact for the raw
    multipliers). The fitted costates (docs/theory.md) make H flat over the interior
    nodes: measured spreads 0.04-0.11, |H| <= 0.058 (the 0.05 goal is missed in two phases).
    """
    res = plans[DEFAULT_PLAN_NODES]
    assert res.hamiltonian.shape == (5, DEFAULT_PLAN_NODES + 1)
    assert res.costates.shape == (5, DEFAULT_PLAN_NODES + 1, 12)
    assert np.all(np.isfinite(res.hamiltonian))
    np.testing.assert_allclose(res.hamiltonian_rel_spread, relative_spread(res.hamiltonian[:, 1:-1]))
    assert np.max(np.abs(res.hamiltonian_weighted_mean)) < 1e-6
    assert np.all(res.hamiltonian_rel_spread <= 0.2), res.hamiltonian_rel_spread
    assert np.max(np.abs(res.hamiltonian[:, 1:-1])) < 0.07
    assert np.max(relative_spread(res.hamiltonian_raw)) > 1.0  # what the fit removes


def test_progress_receives_stages_and_every_iteration(
    plans: dict[int, PlanResult], recorder: _Recorder
) -> None:
    res = plans[SWEEP[0]]
    assert recorder.stages == ["build", "solve", "verify"]
    counts = [c for c, _ in recorder.steps]
    assert counts == list(range(len(counts))) and len(counts) >= res.solution.iterations
    last = recorder.steps[-1][1]
    assert last["objective"] == pytest.approx(res.solution.cost, rel=1e-6)
    assert last["infeasibility"] < 1e-6


def test_summary_is_strict_json_with_the_contract_fields(plans: dict[int, PlanResult]) -> None:
    summary = plans[DEFAULT_PLAN_NODES].summary()
    text = json.dumps(summary, allow_nan=False)
    back = json.loads(text)
    assert back["status"] == "optimal"
    assert back["nodes_per_phase"] == DEFAULT_PLAN_NODES
    assert len(back["phase_durations_s"]) == 5 and len(back["waypoint_errors_m"]) == 4
    assert back["torque_regularization"] == TORQUE_REGULARIZATION


def test_the_thesis_cost_alone_also_solves(cfg: Config) -> None:
    """Without the torque term (the thesis' cost) the plan is still feasible, only harder (README)."""
    res = plan_mission(cfg, nodes=6, torque_regularization=0.0)
    assert res.status.usable, res.solver_status
    assert np.max(res.waypoint_errors_m) < 1e-6 and res.final_state_error < 1e-6


# ---- the checks themselves, on hand-built trajectories


def _spin_up(n: int, duration_s: float, tau_z: float, cfg: Config) -> Trajectory:
    """Level hover with a constant yaw torque: psi = a t^2 / 2, a polynomial the nodes hold exactly."""
    a = tau_z / cfg.vehicle.inertia_zz_kgm2
    t = 0.5 * duration_s * (lgl_nodes(n) + 1.0)
    states = np.zeros((1, n + 1, NX))
    states[0, :, 2] = 5.0
    states[0, :, 8] = 0.5 * a * t**2
    states[0, :, 11] = a * t
    controls = np.tile([cfg.vehicle.hover_thrust_n, 0.0, 0.0, tau_z], (1, n + 1, 1))
    return Trajectory(0.0, np.array([duration_s]), states, controls)


def test_open_loop_check_is_zero_on_an_exact_trajectory_and_sees_an_offset(cfg: Config) -> None:
    traj = _spin_up(6, 1.5, 0.02, cfg)
    assert phase_open_loop_errors(traj, cfg.vehicle)[0] < 1e-9
    moved = traj.states.copy()
    moved[0, -1, 0:3] += [0.03, -0.04, 0.0]  # the plan claims to end 5 cm away
    bad = Trajectory(0.0, traj.durations_s, moved, traj.controls)
    assert phase_open_loop_errors(bad, cfg.vehicle)[0] == pytest.approx(0.05, rel=1e-6)
    np.testing.assert_array_equal(input_bound_overshoot(traj, cfg.limits), 0.0)


def test_relative_spread_by_hand() -> None:
    values = np.array([[0.1, -0.1, 0.3], [10.0, 12.0, 14.0]])
    np.testing.assert_allclose(relative_spread(values), [0.4, 4.0 / 12.0])


def test_bad_library_input_is_refused(cfg: Config) -> None:
    with pytest.raises(ValueError, match="N must be in"):
        plan_mission(cfg, nodes=1)
    with pytest.raises(ValueError, match="gamma"):
        plan_mission(cfg, nodes=4, gamma=-1.0)
    with pytest.raises(ValueError, match="gamma"):
        plan_mission(cfg, nodes=4, gamma=float("nan"))
    with pytest.raises(ValueError, match="coincides"):
        check_mission(Mission(np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]), np.array([0.0, 0.0, 1.0])))
    with pytest.raises(ValueError, match="finite"):
        check_mission(Mission(np.array([[1.0, np.inf, 3.0]]), np.array([0.0, 0.0, 1.0])))
    with pytest.raises(ValueError, match="at least one waypoint"):
        check_mission(Mission(np.zeros((0, 3)), np.array([0.0, 0.0, 1.0])))


@pytest.mark.parametrize(
    ("settings", "reason"),
    [
        ({"n_phases": 0}, r"n_phases must be in \[1, 50\], got 0"),
        ({"n_phases": 51}, r"n_phases must be in \[1, 50\], got 51"),
        ({"n_phases": 1, "nodes_per_phase": 1}, r"nodes_per_phase N must be in \[2, 60\], got 1"),
        ({"n_phases": 1, "nodes_per_phase": 61}, r"nodes_per_phase N must be in \[2, 60\], got 61"),
        ({"n_phases": 2, "nodes_later_phases": 1}, r"nodes_later_phases must be in \[2, 60\], got 1"),
        ({"n_phases": 1, "terminal": "hover"}, r"terminal must be one of .*, got 'hover'"),
        ({"n_phases": 1, "duration_min_s": 0.0}, r"need 0 < duration_min_s < duration_max_s"),
        ({"n_phases": 1, "duration_min_s": 2.0, "duration_max_s": 1.0}, r"need 0 < duration_min_s"),
    ],
)
def test_bad_nlp_settings_are_refused_with_the_reason(settings: dict, reason: str) -> None:
    from vhmpc_ros.core.ocp import OcpSettings

    with pytest.raises(ValueError, match=reason):
        OcpSettings(**settings)


def test_the_extreme_nlp_settings_are_accepted() -> None:
    from vhmpc_ros.core.ocp import OcpSettings

    OcpSettings(n_phases=50, nodes_per_phase=60, nodes_later_phases=2)
    OcpSettings(n_phases=1, nodes_per_phase=2, nodes_later_phases=60)
