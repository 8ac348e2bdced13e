"""vhmpc bounds and vhmpc experiments on reduced sampling: the files, their keys, the helpers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from vhmpc_ros.core.params import load_config
from vhmpc_ros.tools import experiments as exp
from vhmpc_ros.tools import theory
from vhmpc_ros.tools.commands import bounds as bounds_cmd
from vhmpc_ros.tools.commands import experiments as experiments_cmd

CONTRACT = ("L_f", "M", "L_H", "L_t", "sup_u", "t_max_s", "w_max", "gamma_max")


@pytest.fixture(scope="module")
def bounds_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bounds")
    argv = ["--scenario", "first-segment", "--samples", "500", "--refine", "1", "--flight-samples", "2"]
    assert bounds_cmd.main([*argv, "--out", str(out), "--quiet"]) == 0
    return out


def test_bounds_json_has_every_constant_with_value_and_method(bounds_dir: Path) -> None:
    doc = json.loads((bounds_dir / "bounds.json").read_text())
    for name in CONTRACT:
        assert isinstance(doc[name]["value"], float) and math.isfinite(doc[name]["value"]), name
        assert isinstance(doc[name]["method"], str) and doc[name]["method"], name
    v = bounds_cmd.contract_values(doc)
    assert v["w_max"] == pytest.approx(
        theory.disturbance_bound(v["L_f"], v["L_H"], doc["rho_m"], doc["dt_s"])
    )
    gamma = theory.gamma_bound(
        v["L_t"], v["L_H"], v["M"], v["sup_u"], v["t_max_s"], doc["rho_m"], doc["dt_s"]
    )
    assert v["gamma_max"] == pytest.approx(gamma)
    assert v["sup_u"] == pytest.approx(math.hypot(11.47716, 0.3, 0.3, 0.1))
    assert v["L_f"] >= 11.47716 / 0.468  # at least F_max / m (thrust-tilt coupling)
    assert doc["scenario"]["name"] == "first-segment"
    assert doc["extras"]["nominal_flight"]["flight_time_s"] > 0
    assert (bounds_dir / "bounds.png").stat().st_size > 0


def test_bounds_mark_certified_values_and_the_certified_box_holds_the_flight(bounds_dir: Path) -> None:
    doc = json.loads((bounds_dir / "bounds.json").read_text())
    status = {name: doc[name]["status"] for name in (*CONTRACT, *bounds_cmd.CERTIFIED, *bounds_cmd.THEOREM_2)}
    assert status["sup_u"] == "certified" and status["L_f_certified"] == "certified"
    assert status["M_certified"] == status["L_H_certified"] == status["w_max_certified"] == "certified"
    assert status["L_f"] == status["M"] == status["L_H"] == status["L_t"] == status["L_J"] == "estimate"
    for name in ("L_t", "L_J"):  # bounds.json says why they stay estimates
        assert "certified" in doc[name]["details"]["not_certified"], name
        # and that no finite constant exists near the final rest state (Lemma 3 fails there)
        proof = doc[f"{name}_certified"]
        assert proof["status"] == "certified" and proof["value"] is None, name
        assert proof["details"]["infinite"] is True, name
    assert doc["w_max_decrease_certified"]["status"] == "certified"
    assert doc["w_max_decrease_certified"]["value"] == 0.0
    assert status["t_max_certified_s"] == "certified"
    assert doc["t_max_s"]["value"] <= doc["t_max_certified_s"]["value"]  # J(feasible) >= J* >= t_f*
    assert doc["L_f_certified"]["value"] >= doc["L_f"]["value"]
    assert doc["M_certified"]["value"] >= doc["M"]["value"]
    assert doc["L_H_certified"]["details"]["log10_value"] >= math.log10(doc["L_H"]["value"])
    assert doc["w_max_certified"]["details"]["log10_value"] <= math.log10(doc["w_max"]["value"])
    visited = doc["extras"]["visited_states"]
    assert visited["inside_certified_box"]
    assert max(visited["abs_max"][6:8]) > 1.2  # the flight tilts past the OCP bound between nodes
    assert not visited["inside_admissible_set"]
    upper = np.array(doc["extras"]["certified_box"]["state_upper"])
    assert np.all(upper[3:] >= np.array(visited["abs_max"])[3:])
    # Theorem 2 on the cost minimised: at W = 0 J* falls by at least dt, whatever gamma.
    assert doc["extras"]["cost_change_bound_at_w_0"] == pytest.approx(-doc["dt_s"])
    assert 0 < doc["L_J"]["value"] < 10
    report = (bounds_dir / "report.md").read_text()
    assert "| L_f_certified |" in report and "certified |" in report and "`vhmpc bounds --scenario" in report
    assert "| L_t_certified | inf | certified |" in report


def test_bounds_bad_input_is_one_line_and_status_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert bounds_cmd.main(["--rho", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vhmpc bounds: error:")


def test_tiny_experiments_write_report_and_json(bounds_dir: Path, tmp_path: Path) -> None:
    argv = ["--bounds", str(bounds_dir / "bounds.json"), "--seeds", "1", "--w-levels", "1x,3"]
    argv += ["--case-b-variants", "random,adversarial-open-loop"]
    argv += ["--gamma-levels", "1e-4,1x", "--case-c-w", "1x", "--case-a-max-time", "3", "--max-time", "4.5"]
    assert experiments_cmd.main([*argv, "--out", str(tmp_path), "--quiet"]) == 0
    doc = json.loads((tmp_path / "experiments.json").read_text())
    assert set(CONTRACT) <= set(doc["bounds"])
    a = doc["case_a"]["summary"]
    assert set(a) == {"fixed", "variable"}
    assert a["variable"]["first_waypoint_reached"] and not a["fixed"]["first_waypoint_reached"]
    levels = doc["case_b"]["levels"]
    assert doc["case_b"]["target"] == "pass-through"
    assert {r["variant"] for r in levels} == {"random", "adversarial-open-loop"} and len(levels) == 4
    for r in levels:
        assert {"w", "completion_rate", "infeasibility_rate", "runs", "w_over_w_max_decrease"} <= set(r)
    at_bound = [r for r in levels if r["w_over_w_max"] == pytest.approx(1.0)]
    assert len(at_bound) == 2 and all(r["completion_rate"] == 1.0 for r in at_bound)
    runs = doc["case_b"]["runs"]
    assert {r["feedback"] for r in runs if r["variant"] == "adversarial-open-loop"} == {False}
    assert all(r["pass_through"] and r["profile"] in ("random", "adversarial") for r in runs)
    assert set(doc["case_b"]["observed"]) == {"random", "adversarial-open-loop"}
    c = doc["case_c"]["levels"]
    assert sorted(r["gamma"] for r in c)[0] == pytest.approx(1e-4)
    assert all({"gamma", "completion_rate", "j_decrease_fraction_mean"} <= set(r) for r in c)
    report = (tmp_path / "report.md").read_text()
    for heading in ("## Case A", "## Case B", "## Case C", "## Theory against observation"):
        assert heading in report
    for name in doc["figures"]:
        assert (tmp_path / name).stat().st_size > 0 and f"]({name})" in report
    assert (tmp_path / "bounds.json").is_file()


def test_experiments_bad_levels_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert experiments_cmd.main(["--w-levels", "abc"]) == 2
    assert "vhmpc experiments: error:" in capsys.readouterr().err


def test_parse_variants() -> None:
    variants = exp.parse_variants("random, adversarial-open-loop")
    assert [(v.name, v.profile, v.feedback) for v in variants] == [
        ("random", "random", True),
        ("adversarial-open-loop", "adversarial", False),
    ]
    for bad in ("", "none", "storm", "random-closed-loop"):
        with pytest.raises(ValueError):
            exp.parse_variants(bad)


def test_pass_through_run_stops_once_the_first_waypoint_is_passed() -> None:
    cfg = load_config()
    mission = exp.case_mission(cfg, "pass-through")
    np.testing.assert_allclose(mission.waypoints_m, cfg.mission.waypoints_m[:1])
    np.testing.assert_allclose(mission.final_position_m, cfg.mission.waypoints_m[1])
    spec = exp.RunSpec("B", "W=0", "variable", mission, 0.0, cfg.mpc.gamma, 0, "none", "all", 6.0,
                       feedback=False, variant="none-open-loop", pass_through=True)  # fmt: skip
    out = exp.run_spec(cfg, spec)
    assert out["success"] and out["first_target_reached"] and out["stopped"] is None
    assert out["first_target_min_distance_m"] <= cfg.mpc.waypoint_tolerance_m
    # Stopped at the passage (about 2.5 s), not flown on to the rest point.
    assert out["flight_time_s"] == pytest.approx(out["first_target_time_s"])
    assert out["error_times_s"][-1] < out["first_target_time_s"] + 2 * cfg.mpc.cycle_period_s
    assert not out["feedback"]


def test_parse_levels() -> None:
    levels = exp.parse_levels("0.5x, 3,1e-4,3.5/4.5x")
    assert [lv.resolve(10.0) for lv in levels] == [5.0, 3.0, 1e-4, pytest.approx(35 / 4.5)]
    for bad in ("", "x", "-1", "inf", "2y", "1/0x"):
        with pytest.raises(ValueError):
            exp.parse_levels(bad)


def test_cost_decrease_counts_pairs_toward_the_same_target() -> None:
    costs = [(0.0, 0, 3.0), (0.1, 0, 2.9), (0.2, 0, 2.95), (0.3, 0, None), (0.4, 0, 2.7), (0.5, 1, 5.0)]
    out = exp.cost_decrease(costs)
    assert out["pairs"] == 2 and out["fraction"] == 0.5 and not out["monotone"]
    assert out["max_increase"] == pytest.approx(0.05)
    assert exp.cost_decrease([(0.0, 0, 1.0)])["fraction"] is None


def test_observed_thresholds() -> None:
    rows = [
        {
            "w": 1.0,
            "completion_rate": 1.0,
            "infeasibility_rate": 0.0,
            "infeasibility_rate_away_from_target": 0,
        },
        {"w": 5.0, "completion_rate": 1.0, "infeasibility_rate": 0.5},
        {"w": 10.0, "completion_rate": 0.5, "infeasibility_rate": 1.0},
        {
            "w": 20.0,
            "completion_rate": 1.0,
            "infeasibility_rate": 1.0,
            "infeasibility_rate_away_from_target": 1,
        },
    ]
    out = exp.observed_thresholds(rows, "w")
    assert out["largest_w_all_completed_below_first_failure"] == 5.0
    assert out["smallest_w_with_a_failed_run"] == 10.0
    assert out["smallest_w_with_a_solver_failure"] == 5.0
    assert out["smallest_w_with_a_solver_failure_away_from_target"] == 20.0


def test_one_undisturbed_run_completes_with_j_decreasing() -> None:
    cfg = load_config()
    spec = exp.RunSpec("B", "W=0", "variable", exp.first_segment_mission(cfg), 0.0, cfg.mpc.gamma, 0,
                       "random", "all", 5.0)  # fmt: skip
    out = exp.run_spec(cfg, spec)
    assert out["success"] and out["first_target_reached"] and out["stopped"] is None
    assert out["max_disturbance_norm"] == 0.0
    # Converged solves may still report a spurious 'infeasible' in the last half metre.
    assert out["solver_failures_away_from_target"] == 0
    assert len(out["failure_distances_m"]) == out["solver_failures"]
    assert out["cost_decrease"]["fraction"] > 0.9
    assert len(out["error_times_s"]) == len(out["error_to_first_target_m"]) == out["cycles"] + 1
    assert out["error_to_first_target_m"][0] == pytest.approx(np.linalg.norm([10.0, 10.0, 15.0]))
