"""The fast solve path (FAST_PROFILE) and a fully converged solve give the same first control.

The fast path stops at IPOPT's first acceptable iterate (tol 1e-4) and solves the
later phases with fewer nodes; the reference solves every phase at N to 1e-8 from
the same warm start. They must agree on what is flown next: the control averaged
over the first cycle and the state the plan predicts one cycle ahead. No timing
is asserted here; the benchmark (vhmpc bench) is the measure of speed.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vhmpc_ros.core.controller import FAST_PROFILE, REFERENCE_PROFILE, VhMpc
from vhmpc_ros.core.ocp import OcpSettings, WaypointOcp
from vhmpc_ros.core.params import load_config
from vhmpc_ros.core.trajectory import Trajectory

CYCLES_FLOWN = 12  # about 1.2 s into the thesis mission: at speed, thrust saturated


def _deterministic_config():
    cfg = load_config()
    return dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))


@pytest.fixture(scope="module")
def flown():
    """Fly the thesis mission a few cycles on the fast path; return the controller and state."""
    from sim_plant.plant import plant_from_config

    cfg = _deterministic_config()
    ctrl = VhMpc(cfg, cfg.mission)
    plant = plant_from_config(cfg)
    dt = cfg.mpc.cycle_period_s
    for _ in range(CYCLES_FLOWN):
        ctrl.cycle(plant.time_s, plant.state)  # an iteration-capped cycle may fly the previous plan
        for _ in range(10):
            u = ctrl.command(plant.time_s, plant.state)
            plant.advance_dense(u, dt / 10, target=ctrl.active_target)
    return cfg, ctrl, plant


def _first_cycle(traj: Trajectory, t0: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    times = t0 + np.linspace(0.0, dt, 21)
    mean_u = np.mean([traj.control_at(t) for t in times], axis=0)
    return mean_u, traj.state_at(t0 + dt)


def test_fast_and_converged_first_control_agree(flown):
    cfg, ctrl, plant = flown
    t, x = plant.time_s, plant.state.copy()
    k, terminal = ctrl._window()
    interior, final = ctrl._targets(k, terminal)
    fast_ocp = ctrl.solver(k, terminal, warm=True)
    guess = ctrl._guess(t, fast_ocp, x)
    assert guess is not None
    fast = fast_ocp.solve(x, interior, final, cfg.mpc.gamma, guess=guess, t0_s=t)
    assert fast.status.usable
    assert fast_ocp.settings.nodes_later_phases == FAST_PROFILE.nodes_later_phases

    ref_settings = OcpSettings(
        n_phases=k,
        nodes_per_phase=cfg.mpc.nodes_per_phase,
        terminal=terminal,
        warm_start=True,
        tol=REFERENCE_PROFILE.tol,
        acceptable_tol=REFERENCE_PROFILE.acceptable_tol,
        max_iter=REFERENCE_PROFILE.max_iter,
        torque_regularization=cfg.mpc.torque_regularization,
    )
    ref_ocp = WaypointOcp(cfg.vehicle, cfg.limits, ref_settings)
    ref = ref_ocp.solve(x, interior, final, cfg.mpc.gamma, guess=guess, t0_s=t)
    assert ref.status.value == "optimal"

    dt = cfg.mpc.cycle_period_s
    u_fast, x_fast = _first_cycle(fast.trajectory, t, dt)
    u_ref, x_ref = _first_cycle(ref.trajectory, t, dt)
    lower, upper = cfg.limits.input_bounds()
    span = upper - lower
    # Measured here: 8.5 % of the range at most (thrust 5.4 %), position 9 mm, velocity
    # 0.13 m/s; over a whole mission (README, Performance) the p95 of the first-cycle mean
    # control difference is 13 % of the range, of the one-cycle position 7 mm.
    assert np.all(np.abs(u_fast - u_ref) <= 0.25 * span), (u_fast, u_ref)
    assert abs(u_fast[0] - u_ref[0]) <= 0.1 * span[0]  # collective thrust: 10 % of its range
    assert np.linalg.norm(x_fast[0:3] - x_ref[0:3]) <= 0.05  # [m]
    assert np.linalg.norm(x_fast[3:6] - x_ref[3:6]) <= 0.2  # [m/s]
    # The time to go, what the variable horizon minimises: N = 5 on the later phases
    # predicts them slower (measured +2.5 % here, +2.6 % for the whole mission at rest);
    # they are re-solved at N once they become the first phase.
    t_fast, t_ref = float(np.sum(fast.trajectory.durations_s)), float(np.sum(ref.trajectory.durations_s))
    assert 0.0 <= t_fast - t_ref <= 0.04 * t_ref


def test_later_phases_with_fewer_nodes_round_trip_exactly():
    """A trajectory on the uniform grid packs onto per-phase grids and back unchanged."""
    cfg = load_config()
    mission = cfg.mission
    settings = OcpSettings(n_phases=3, nodes_per_phase=8, nodes_later_phases=5, torque_regularization=0.1)
    ocp = WaypointOcp(cfg.vehicle, cfg.limits, settings)
    assert ocp.phase_nodes == (8, 5, 5)
    guess = ocp.initial_guess(np.zeros(12), mission.targets()[:2], np.r_[mission.targets()[2], np.zeros(9)])
    w = ocp.pack(guess)
    assert w.shape == (ocp.n_vars,)
    back = ocp.unpack(w)
    # Phase 0 is on its own grid; phases 1-2 hold degree-5 polynomials, so a second
    # round trip is exact.
    assert np.allclose(ocp.pack(back), w, atol=1e-12)
    assert np.allclose(back.states[0], guess.states[0])


def test_multipliers_carry_over_to_the_window_after_a_passage():
    """Dropping the first phase maps the remaining phases' multipliers one to one."""
    cfg = load_config()
    big = WaypointOcp(
        cfg.vehicle, cfg.limits, OcpSettings(n_phases=3, nodes_per_phase=6, nodes_later_phases=4)
    )
    small = WaypointOcp(
        cfg.vehicle, cfg.limits, OcpSettings(n_phases=2, nodes_per_phase=6, nodes_later_phases=4)
    )
    rng = np.random.default_rng(3)
    lam_g = rng.normal(size=big._n_g)
    lam_x = rng.normal(size=big.n_vars)
    g, xm = small.carry_multipliers(big, lam_g, lam_x, first_phase=1)
    src_rows, dst_rows = big._phase_rows(lam_g), small._phase_rows(g)
    assert np.array_equal(dst_rows[1], src_rows[2])  # same N: copied
    # Big phase 1 (N = 4) moved onto small phase 0 (N = 6): knots exact, shape (7, 12).
    assert dst_rows[0].shape == (7, 12)
    assert np.array_equal(dst_rows[0][[0, -1]], src_rows[1][[0, -1]])
    t_src, _, u_src = big._phase_vars(lam_x)
    t_dst, _, u_dst = small._phase_vars(xm)
    assert np.array_equal(t_dst, t_src[1:])
    assert np.array_equal(u_dst[1], u_src[2])


def _lawnmower(n: int):
    from bench.length_sweep import lawnmower

    return lawnmower(n)


def test_a_long_mission_is_solved_in_a_bounded_window_of_prepared_nlps():
    from vhmpc_ros.core.controller import WINDOW_PHASES, WINDOW_TERMINAL

    cfg = _deterministic_config()
    ctrl = VhMpc(cfg, _lawnmower(200))
    windows = ctrl.windows()
    # The sliding window, then one per phase count as the mission's end comes into view.
    assert windows == [(WINDOW_PHASES, WINDOW_TERMINAL)] + [(k, "rest") for k in range(WINDOW_PHASES, 0, -1)]
    ctrl.prepare()
    assert len(ctrl.problems) == len(windows) + 1  # and the cold first solve's
    assert max(p.settings.n_phases for p in ctrl.problems) == WINDOW_PHASES


def test_a_survey_longer_than_the_window_is_flown_to_the_end_with_no_nlp_built_in_flight():
    from vhmpc_ros.core.controller import WINDOW_PHASES
    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = _deterministic_config()
    mission = _lawnmower(WINDOW_PHASES + 4)
    ctrl = VhMpc(cfg, mission)
    ctrl.prepare()
    built = ctrl.problems
    result = run_closed_loop(cfg, mission, max_time_s=40.0, controller=ctrl)
    summary = result.summary()
    assert summary["success"], summary["final_error_m"]
    assert all(r["passed"] for r in summary["waypoints"])
    assert summary["final_error_m"] <= cfg.mpc.waypoint_tolerance_m
    assert max(r.n_phases for r in result.reports) == WINDOW_PHASES
    assert ctrl.problems == built
