"""The offline plan refined at its thrust switches (``plan_mission(switch_knots=True)``).

What a user of the refinement relies on: a knot is placed where the thrust crosses from
one bound to the other, the refined plan still meets its waypoints and final state, each
interval's free duration satisfies its stationarity (sum w H = 0), the held thrust is the
bound the minimum principle picks, and the refinement does not cost more than the plan it
starts from (the same problem, a finer representation of a bang-bang input).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vhmpc_ros.core.lgl import lgl_nodes
from vhmpc_ros.core.params import Mission, load_config
from vhmpc_ros.core.planning import plan_mission, split_at_switches, switch_points, tilt_bound_side
from vhmpc_ros.core.trajectory import Trajectory
from vhmpc_ros.tools.commands import plan as plan_cmd


def test_a_switch_point_lies_between_the_two_arcs_and_same_bound_arcs_give_none() -> None:
    tau = lgl_nodes(20)
    thrust = np.where(tau < 0.3, 10.0, 0.0)
    (point,) = switch_points(thrust, tau, 0.0, 10.0)
    first_low = int(np.argmax(tau >= 0.3))
    assert tau[first_low - 1] < point < tau[first_low]
    dip = np.where(np.abs(tau) < 0.2, 6.0, 10.0)  # max, an unsaturated stretch, max again
    assert switch_points(dip, tau, 0.0, 10.0) == []
    assert switch_points(np.full(21, 5.0), tau, 0.0, 10.0) == []


def test_split_trajectory_keeps_the_states_and_the_phase_time() -> None:
    cfg = load_config()
    n = 12
    tau = lgl_nodes(n)
    states = np.zeros((1, n + 1, 12))
    states[0, :, 0] = tau**3  # a smooth state, reproduced exactly by the resampling
    controls = np.zeros((1, n + 1, 4))
    controls[0, :, 0] = np.where(tau < -0.1, cfg.limits.thrust_max_n, cfg.limits.thrust_min_n)
    traj = Trajectory(0.0, np.array([2.0]), states, controls)
    refined, phase_of = split_at_switches(traj, np.array([0]), cfg.limits, nodes=6)
    assert phase_of.tolist() == [0, 0] and refined.nodes_per_phase == 6
    assert np.sum(refined.durations_s) == pytest.approx(2.0)
    knot_tau = -1.0 + refined.durations_s[0]  # T = 2 s: the knot's tau is -1 + its time
    assert refined.states[0, -1, 0] == pytest.approx(knot_tau**3) == refined.states[1, 0, 0]
    middle = 0.5 * (cfg.limits.thrust_min_n + cfg.limits.thrust_max_n)
    assert np.mean(refined.controls[0, :, 0]) > middle > np.mean(refined.controls[1, :, 0])
    lower, upper = cfg.limits.input_bounds()
    assert np.all((refined.controls >= lower) & (refined.controls <= upper))  # clipped to the bounds
    none = Trajectory(0.0, np.array([2.0]), states, np.zeros((1, n + 1, 4)))
    assert split_at_switches(none, np.array([0]), cfg.limits) is None


@pytest.fixture(scope="module")
def knotted() -> tuple:
    cfg = load_config()
    # Up and across, then down and across: max-min thrust in the first phase, min-max in the second.
    mission = Mission(waypoints_m=np.array([[4.0, 0.0, 3.0]]), final_position_m=np.array([8.0, 0.0, 0.0]))
    coarse = plan_mission(cfg, mission, nodes=12)
    refined = plan_mission(cfg, mission, nodes=12, switch_knots=True, interval_nodes=8)
    return coarse, refined


def test_the_refined_plan_meets_its_targets_with_knots_at_the_switches(knotted: tuple) -> None:
    coarse, refined = knotted
    summary = refined.summary()
    assert summary["mesh_passes"][0]["status"] in ("optimal", "acceptable"), summary["mesh_passes"]
    assert refined.interval_phase is not None and refined.interval_phase.size > 2  # knots were placed
    assert summary["intervals_per_phase"] == [int(np.sum(refined.interval_phase == k)) for k in (0, 1)]
    assert len(summary["phase_durations_s"]) == 2 and len(summary["hamiltonian_rel_spread"]) == 2
    assert max(summary["waypoint_errors_m"]) < 1e-6 and summary["final_state_error"] < 1e-6
    assert summary["total_time_s"] == pytest.approx(sum(summary["phase_durations_s"]))
    # Each switching time is free: its stationarity is sum w H = 0 on every interval.
    assert max(abs(v) for v in summary["hamiltonian_weighted_mean_intervals"]) < 1e-6
    # The same problem on a finer mesh: no dearer than the single polynomial's approximation.
    assert refined.solution.cost <= coarse.solution.cost * (1 + 1e-3)
    assert summary["hamiltonian_spread_nodes"].startswith("interior nodes 1..N-1 of every interval")


def test_the_held_thrust_is_the_minimum_principles_choice(knotted: tuple) -> None:
    _, refined = knotted
    checks = refined.summary()["switching_function_check"]
    assert [c["thrust"] for c in checks] == ["max", "min", "min", "max"]  # every interval held
    largest = max(c["max_abs"] for c in checks)
    assert max(c["max_violation"] for c in checks) < 0.05 * largest


def test_switch_knots_rejects_a_bad_interval_degree() -> None:
    with pytest.raises(ValueError, match="nodes per interval"):
        plan_mission(load_config(), nodes=8, switch_knots=True, interval_nodes=1)
    with pytest.raises(ValueError, match="tilt_arc_tol_rad"):
        plan_mission(load_config(), nodes=8, tilt_arc_tol_rad=float("nan"))


def test_the_nodes_on_the_tilt_bound_are_marked_with_its_side() -> None:
    states = np.zeros((5, 12))
    states[:, 6] = [1.2, 1.1995, 1.19, -1.2, 0.0]  # phi
    states[:, 7] = [-1.2, -1.2, 0.0, 1.2 - 2e-3, 1.2]  # theta
    states[:, 3] = 1.2  # a velocity of 1.2 m/s is no tilt
    side = tilt_bound_side(states, 1.2, 1e-3)
    assert side[:, 6].tolist() == [1, 1, 0, -1, 0]
    assert side[:, 7].tolist() == [-1, -1, 0, 0, 1]
    assert not np.any(np.delete(side, [6, 7], axis=1))


def test_the_plan_command_reports_the_refinement(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "--switch-knots",
        "--nodes",
        "12",
        "--interval-nodes",
        "8",
        "--waypoints",
        "4,0,3",
        "--final",
        "8,0,0",
    ]
    code = plan_cmd.main([*argv, "--no-figures", "--out", str(tmp_path)])  # with the progress display
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert code == (0 if plan["status"] == "optimal" else 1) and plan["status"] in ("optimal", "acceptable")
    assert "solve" in capsys.readouterr().err  # the progress display followed both solves
    assert plan["switch_knots"] and plan["intervals_per_phase"] == [2, 2]
    assert len(plan["interval_knot_times_s"]) == 5 and len(plan["knot_times_s"]) == 3
    assert plan["knot_times_s"][-1] == pytest.approx(plan["interval_knot_times_s"][-1])
    report = (tmp_path / "report.md").read_text()
    assert report.startswith("# vhmpc plan") and "Command: `vhmpc plan --switch-knots --nodes 12" in report
    assert "Knots at the thrust switches: 4 intervals x N = 8 (per phase: 2 2)" in report
    assert report.count("| max |") + report.count("| min |") == 4  # one row per held interval
