"""``vhmpc demo``: the full two-process flight as a user runs it, and its pieces without ROS."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from ros_harness import ProcessGroup, executable
from test_sim_cli import SIM_FIELDS
from vhmpc_ros.core.json_values import json_safe
from vhmpc_ros.core.params import load_config
from vhmpc_ros.tools.commands import demo as demo_cmd
from vhmpc_ros.tools.demo import DemoOptions, cycle_report, disturbance_choice, node_arguments
from vhmpc_ros.tools.ros_isolation import isolated_env, isolated_process, lease_domain_id

CFG = load_config()
DEMO_TIMEOUT_S = 300.0  # wall time of a lockstep thesis flight plus start-up, on a loaded machine


@pytest.mark.ros
def test_demo_flies_the_thesis_mission_in_lockstep_and_writes_its_summary(
    procs: ProcessGroup, tmp_path: Path
) -> None:
    out = tmp_path / "demo"
    argv = [
        executable("vhmpc"),
        "demo",
        "--lockstep",
        "--disturbance",
        "0.5",
        "--seed",
        "3",
        "--out",
        str(out),
    ]
    proc = procs.start("demo", argv)

    assert proc.wait(timeout=DEMO_TIMEOUT_S) == 0, procs.report()

    summary = json.loads((out / "sim.json").read_text())
    for field, kind in SIM_FIELDS.items():  # the vhmpc sim contract
        assert isinstance(summary[field], kind), (field, summary[field])
    assert summary["success"] is True
    assert len(summary["waypoints"]) == len(CFG.mission.waypoints_m)
    rho = CFG.mpc.waypoint_tolerance_m
    for rec in [*summary["waypoints"], summary["final"]]:
        assert rec["passed"] and rec["min_distance_m"] <= rho and rec["time_s"] > 0
    times = [rec["time_s"] for rec in summary["waypoints"]]
    assert times == sorted(times) and times[-1] < summary["flight_time_s"]
    assert 8.0 < summary["flight_time_s"] < 14.0
    assert summary["final_error_m"] <= rho and summary["final_speed_mps"] <= CFG.mpc.capture_speed_mps
    assert set(summary["solve_ms"]) == {"median", "p95", "p99", "max"}
    assert 0 < summary["solve_ms"]["median"] <= summary["solve_ms"]["max"]
    assert summary["cycles"] == len(summary["cost_history"]) == len(summary["horizon_history_s"]) > 50
    assert 0.25 < summary["max_disturbance_norm"] <= 0.5 + 1e-9
    assert summary["clock_mode"] == "lockstep"
    assert summary["disturbance"] == {"bound": 0.5, "profile": "random", "seed": 3}
    assert summary["exit_codes"] == {"plant": 0, "planner": 0}
    assert summary["diagnostics_missed"] == 0
    assert summary["plant_setpoint_losses"] == 0
    for name in summary["figures"]:
        assert (out / name).stat().st_size > 10_000
    assert (out / "planner.log").read_text().count("mission 1 complete") == 1
    text = proc.output()
    assert "waypoint 1/4 (10.0, 10.0, 15.0)" in text  # progress lines
    assert "mission succeeded (lockstep clock)" in text and "closest [m]" in text


@pytest.mark.parametrize(
    "argv",
    [
        ["--profile", "hurricane"],
        ["--disturbance", "-1"],
        ["--realtime", "--lockstep"],
        ["--config", "/none.yaml"],
    ],
)
def test_bad_arguments_exit_2_before_starting_anything(
    argv: list[str], capsys: pytest.CaptureFixture
) -> None:
    assert demo_cmd.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("vhmpc demo: error:") and err.count("\n") == 1


def test_realtime_is_the_default_clock() -> None:
    parse = demo_cmd.build_parser().parse_args
    assert parse([]).lockstep is False
    assert parse(["--realtime"]).lockstep is False
    assert parse(["--lockstep"]).lockstep is True


def test_node_arguments_follow_the_options() -> None:
    lockstep = DemoOptions(lockstep=True, disturbance_bound=1.0, seed=4, config_path=Path("/x.yaml"))

    plant = node_arguments("plant", lockstep, CFG)
    planner = node_arguments("planner", DemoOptions(), CFG)

    assert plant[:3] == ["--ros-args", "--params-file", "/x.yaml"]
    assert "clock_mode:=lockstep" in plant and "use_sim_time:=true" in plant
    assert "disturbance.bound:=1.0" in plant  # a decimal point: ROS would read "1" as an integer
    assert "disturbance.profile:=random" in plant and "disturbance.seed:=4" in plant
    assert planner == ["--ros-args", "-p", "clock_mode:=realtime"]


def test_disturbance_choice() -> None:
    assert disturbance_choice(DemoOptions(), CFG) == (0.0, "none")
    assert disturbance_choice(DemoOptions(disturbance_bound=0.3), CFG) == (0.3, "random")
    assert disturbance_choice(DemoOptions(disturbance_bound=0.3, profile="gust"), CFG) == (0.3, "gust")
    assert disturbance_choice(DemoOptions(profile="sinusoid"), CFG) == (0.0, "sinusoid")


def test_cycle_reports_are_read_back_from_diagnostics_values() -> None:
    values = {"status": "optimal", "source": "solved", "time_s": "1797000000.250000", "solve_ms": "35.5",
              "iterations": "12", "cost_J": "9.5", "horizon_T_s": "9.4", "active_waypoint": "1",
              "n_phases": "4", "fallback": "false"}  # fmt: skip

    report = cycle_report(values, 1797000000.0)

    assert report.time_s == pytest.approx(0.25, abs=1e-6)
    assert report.solve_time_s == pytest.approx(0.0355)
    assert (report.iterations, report.active_waypoint, report.n_phases, report.fallback) == (12, 1, 4, False)
    assert cycle_report({**values, "status": "none"}, 0.0) is None
    failed = cycle_report({**values, "status": "time_limit", "source": "previous_plan", "cost_J": "nan",
                           "fallback": "true"}, 0.0)  # fmt: skip
    assert failed.fallback and math.isnan(failed.cost)


def test_the_node_environment_is_isolated(monkeypatch: pytest.MonkeyPatch) -> None:
    base = {
        "_ROS_WHEELS_BOOTSTRAP_COMPLETE": "1",
        "ROS_LOCALHOST_ONLY": "1",
        "ROS_STATIC_PEERS": "x",
        "HOME": "/h",
    }

    env = isolated_env(42, Path("/tmp/logs"), base)

    assert env == {"HOME": "/h", "ROS_DOMAIN_ID": "42", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                   "ROS_LOG_DIR": "/tmp/logs", "PYTHONUNBUFFERED": "1",
                   "RCUTILS_LOGGING_BUFFERED_STREAM": "0"}  # fmt: skip
    monkeypatch.setenv("ROS_STATIC_PEERS", "somewhere")
    monkeypatch.setenv("ROS_DOMAIN_ID", "7")
    with isolated_process(env):
        assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
        assert os.environ["ROS_DOMAIN_ID"] == "42" and "ROS_STATIC_PEERS" not in os.environ
    assert os.environ["ROS_STATIC_PEERS"] == "somewhere" and os.environ["ROS_DOMAIN_ID"] == "7"  # restored


def test_domain_leases_are_exclusive(tmp_path: Path) -> None:
    first = lease_domain_id(lock_dir=tmp_path)
    second = lease_domain_id(lock_dir=tmp_path)
    try:
        assert first.domain_id != second.domain_id
        assert 1 <= first.domain_id <= 101 and 1 <= second.domain_id <= 101
    finally:
        first.release()
        second.release()


def test_summary_table_and_strict_json() -> None:
    rec = {"position_m": [10.0, 10.0, 15.0], "passed": True, "time_s": 2.31, "min_distance_m": 0.488}
    missed = {"position_m": [10.0, 10.0, 5.0], "passed": False, "time_s": None, "min_distance_m": None}
    summary = json_safe({
        "success": False, "waypoints": [rec], "final": missed, "final_error_m": 3.0, "final_speed_mps": 0.1,
        "flight_time_s": float("nan"), "cycles": 3, "deadline_misses": 0, "fallbacks": 1,
        "solver_failures": 1,
        "solve_ms": {"median": 30.0, "p95": 40.0, "p99": 41.0, "max": 75.0}, "max_disturbance_norm": 0.0,
        "warm_solve_ms": {"median": 30.0, "p95": 40.0, "p99": 41.0, "max": 42.0}, "cold_solve_ms": [75.0],
        "clock_mode": "realtime", "plant_setpoint_losses": 0, "exit_codes": {"plant": 0, "planner": 0},
        "cost_history": [1.0, float("inf")], "extra": np.float64(2.0).item(),
    })  # fmt: skip

    table = demo_cmd.format_summary(summary)

    assert summary["flight_time_s"] is None and summary["cost_history"] == [1.0, None]
    json.dumps(summary, allow_nan=False)
    assert "mission FAILED" in table and "flight time - s" in table
    assert "       1           (10, 10, 15)     yes      2.31        0.488" in table
    assert "   final            (10, 10, 5)      NO         -            -" in table
    assert "warm median 30.0 ms, p95 40.0, p99 41.0, max 42.0; cold 1: 75 ms" in table
