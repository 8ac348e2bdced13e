"""``vhmpc sim``: the sim.json contract, exit codes and one-line errors."""

from __future__ import annotations

import json

import pytest

from vhmpc_ros.tools.cli import main

SIM_FIELDS = {
    "success": bool,
    "waypoints": list,
    "final_error_m": float,
    "final_speed_mps": float,
    "flight_time_s": float,
    "cycles": int,
    "solve_ms": dict,
    "deadline_misses": int,
    "fallbacks": int,
    "solver_failures": int,
    "cost_history": list,
    "horizon_history_s": list,
    "max_disturbance_norm": float,
}


def test_short_mission_writes_sim_json_and_figures(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        ["sim", "--waypoints", "2,0,2", "--final", "2,2,1", "--disturbance", "0.5", "--profile", "random",
         "--seed", "3", "--budget-s", "0", "--max-time-s", "15", "--quiet", "--out", str(out)]
    )  # fmt: skip
    assert code == 0, capsys.readouterr()
    summary = json.loads((out / "sim.json").read_text())
    for name, kind in SIM_FIELDS.items():
        assert isinstance(summary[name], kind), name
    assert summary["success"] is True
    assert [set(w) >= {"passed", "time_s", "min_distance_m"} for w in summary["waypoints"]] == [True]
    assert set(summary["solve_ms"]) == {"median", "p95", "p99", "max"}
    # One cold solve, the first; every later one is warm-started.
    assert len(summary["cold_solve_ms"]) == 1
    assert summary["solve_ms"]["max"] == max(summary["warm_solve_ms"]["max"], *summary["cold_solve_ms"])
    assert len(summary["cost_history"]) == len(summary["horizon_history_s"]) == summary["cycles"]
    assert 0 < summary["max_disturbance_norm"] <= 0.5
    for fig in summary["figures"]:
        assert (out / fig).stat().st_size > 1000
    assert "flight time" in capsys.readouterr().out


def test_failed_mission_exits_1(tmp_path):
    # Fixed-horizon MPC cannot reach the first thesis waypoint in 3 s (Case A).
    code = main(
        ["sim", "--horizon", "fixed", "--fixed-horizon-s", "3", "--max-time-s", "3", "--budget-s", "0",
         "--quiet", "--out", str(tmp_path)]
    )  # fmt: skip
    assert code == 1
    summary = json.loads((tmp_path / "sim.json").read_text())
    assert summary["success"] is False and summary["waypoints"][0]["passed"] is False


@pytest.mark.parametrize(
    "args, words",
    [
        (["--waypoints", ""], "no waypoint"),
        (["--waypoints", "1,2"], "3 coordinates"),
        (["--waypoints", "1,2,inf"], "finite"),
        (["--waypoints", "1,1,1;1,1,1"], "coincides"),
        (["--final", "a,b,c"], "final point"),
        (["--disturbance", "-1"], "--disturbance"),
        (["--profile", "hurricane", "--disturbance", "1"], "hurricane"),
        (["--horizon", "sideways"], "--horizon"),
        (["--config", "/nonexistent.yaml"], "config"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, words, tmp_path, capsys):
    code = main(["sim", *args, "--quiet", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("vhmpc sim: error:") and words in err[0]
    assert not (tmp_path / "sim.json").exists()
