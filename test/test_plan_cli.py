"""``vhmpc plan`` end to end (in-process and as a process) and the shared CLI helpers."""

from __future__ import annotations

import datetime
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vhmpc_ros.core.params import Mission
from vhmpc_ros.tools import cli
from vhmpc_ros.tools.cli_common import (
    CliError,
    ProgressDisplay,
    command_parser,
    mission_from_args,
    output_dir,
    parse_point,
    parse_points,
    run_command,
)

CONTRACT_TYPES = {
    "status": str,
    "phase_durations_s": list,
    "total_time_s": float,
    "waypoint_errors_m": list,
    "final_state_error": float,
    "hamiltonian_rel_spread": list,
    "phase_open_loop_errors_m": list,
    "solve_time_s": float,
    "iterations": int,
    "nodes_per_phase": int,
}
FIGURES = {"trajectory_3d", "hamiltonian", "costates", "thrust", "torques", "positions", "angles"}


def test_plan_of_the_thesis_mission_writes_the_contract_and_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "plan"
    assert cli.main(["plan", "--nodes", "8", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "optimal" in captured.out and "plan.json" in captured.out
    assert "solve" in captured.err  # the progress display
    plan = json.loads((out / "plan.json").read_text())
    for field, kind in CONTRACT_TYPES.items():
        assert isinstance(plan[field], kind), field
    assert plan["status"] == "optimal"
    assert plan["nodes_per_phase"] == 8
    assert len(plan["phase_durations_s"]) == 5
    assert len(plan["waypoint_errors_m"]) == 4
    assert len(plan["hamiltonian_rel_spread"]) == 5 and len(plan["phase_open_loop_errors_m"]) == 5
    for field in (
        "phase_durations_s",
        "waypoint_errors_m",
        "hamiltonian_rel_spread",
        "phase_open_loop_errors_m",
    ):
        assert all(isinstance(v, float) for v in plan[field]), field
    assert plan["total_time_s"] == pytest.approx(sum(plan["phase_durations_s"]))
    assert max(plan["waypoint_errors_m"]) < 1e-6 and plan["final_state_error"] < 1e-6
    assert plan["iterations"] > 0 and plan["solve_time_s"] > 0
    assert plan["gamma"] == 1e-4
    for name in FIGURES:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert set(plan["figures"]) == {f"{name}.png" for name in FIGURES}


def test_plan_of_a_custom_mission(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["plan", "--waypoints", " 2, 0, 2 ; 2,2,3", "--final", "0,0,2", "--nodes", "6", "--gamma", "0.01"]
    assert cli.main(args + ["--out", str(tmp_path), "--no-figures", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["status"] == "optimal"
    assert plan["waypoints_m"] == [[2.0, 0.0, 2.0], [2.0, 2.0, 3.0]]
    assert plan["final_state"][0:3] == [0.0, 0.0, 2.0]
    assert len(plan["phase_durations_s"]) == 3 and plan["gamma"] == 0.01
    assert plan["figures"] == []


BAD_ARGS = {
    "empty waypoints": (["--waypoints", ""], "no waypoint"),
    "blank waypoints": (["--waypoints", "  "], "no waypoint"),
    "two coordinates": (["--waypoints", "1,2"], "3 coordinates"),
    "four coordinates": (["--waypoints", "1,2,3,4"], "3 coordinates"),
    "empty item": (["--waypoints", "1,2,3;;4,5,6"], "waypoint 2 is empty"),
    "not a number": (["--waypoints", "1,a,3"], "not a number"),
    "nan": (["--waypoints", "1,nan,3"], "not finite"),
    "inf": (["--waypoints", "1,2,3;inf,0,0"], "not finite"),
    "duplicate": (["--waypoints", "1,1,1;1,1,1"], "coincides"),
    "at the start": (["--waypoints", "0,0,0;1,1,1"], "coincides with the start"),
    "final on last": (["--waypoints", "1,1,1", "--final", "1,1,1"], "coincides"),
    "bad final": (["--final", "1,2"], "final point"),
    "nodes too small": (["--nodes", "1"], "--nodes"),
    "nodes too large": (["--nodes", "61"], "--nodes"),
    "nodes not integer": (["--nodes", "eight"], "--nodes"),
    "negative gamma": (["--gamma", "-1"], "--gamma"),
    "nan gamma": (["--gamma", "nan"], "--gamma"),
    "missing config": (["--config", "/nonexistent/vhmpc.yaml"], "cannot read config"),
    "unknown option": (["--bogus"], "unrecognized"),
}


@pytest.mark.parametrize("name", sorted(BAD_ARGS))
def test_bad_input_gives_one_error_line_and_exit_2(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args, expected = BAD_ARGS[name]
    out = tmp_path / "out"
    assert cli.main(["plan", *args, "--out", str(out)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("vhmpc plan: error: ")
    assert expected in lines[0]
    assert captured.out == ""
    assert not out.exists()  # nothing is written before the input is known to be good


def test_invalid_config_values_give_one_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("/**:\n  ros__parameters:\n    vehicle:\n      mass_kg: -1.0\n")
    assert cli.main(["plan", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "vehicle.mass_kg must be >= 0.001, got -1.0" in err[0]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    return env


@pytest.mark.parametrize("args", [["--waypoints", "1,2"], ["--nodes", "0"]])
def test_bad_input_as_a_process_has_no_traceback(args: list[str], tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "vhmpc_ros.tools.cli", "plan", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env=_env(),
    )
    assert proc.returncode == 2
    assert len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("vhmpc plan: error: ")
    assert not (tmp_path / "runs").exists()


def test_help_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["plan", "--help"]) == 0
    assert "--waypoints" in capsys.readouterr().out


# ---- cli_common


def test_parse_points() -> None:
    np.testing.assert_array_equal(parse_points("1,2,3; -4.5, 0, 1e1"), [[1, 2, 3], [-4.5, 0, 10]])
    np.testing.assert_array_equal(parse_point(" 0,0,5 "), [0, 0, 5])
    for text in ("", "1,2", "1,2,x", "1,2,3;", "1,2,-inf"):
        with pytest.raises(CliError):
            parse_points(text)


def test_mission_from_args_defaults_and_overrides() -> None:
    default = Mission(np.array([[1.0, 0.0, 1.0]]), np.array([0.0, 0.0, 2.0]), final_yaw_rad=0.5)
    same = mission_from_args(default, None, None)
    np.testing.assert_array_equal(same.waypoints_m, default.waypoints_m)
    new = mission_from_args(default, "3,3,3", "4,4,4")
    np.testing.assert_array_equal(new.waypoints_m, [[3, 3, 3]])
    np.testing.assert_array_equal(new.final_position_m, [4, 4, 4])
    assert new.final_yaw_rad == 0.5
    with pytest.raises(CliError, match="coincides with the start"):
        mission_from_args(default, "2,2,2", None, start_m=np.array([2.0, 2.0, 2.0]))


def test_output_dir_default_is_fresh_per_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    now = datetime.datetime(2025, 1, 2, 3, 4, 5)
    first = output_dir(None, "plan", now)
    second = output_dir(None, "plan", now)
    assert first == Path("runs/plan-20250102-030405") and first.is_dir()
    assert second == Path("runs/plan-20250102-030405-2") and second.is_dir()
    given = output_dir(str(tmp_path / "a" / "b"), "plan")
    assert given.is_dir() and output_dir(str(given), "plan") == given


def test_progress_display_plain_lines() -> None:
    stream = io.StringIO()
    with ProgressDisplay("vhmpc x", stream=stream, every=2) as progress:
        progress.stage("solve")
        for i in range(5):
            progress.step(i, objective=1.5)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "vhmpc x: solve ..."
    assert lines[1:] == [f"vhmpc x: solve iteration {i} objective=1.5" for i in (0, 2, 4)]
    quiet = io.StringIO()
    silent = ProgressDisplay("vhmpc x", stream=quiet, enabled=False)
    silent.stage("solve")
    silent.step(0)
    silent.close()
    assert quiet.getvalue() == ""


def test_run_command_turns_value_errors_into_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    def body(argv: list[str]) -> int:
        parser = command_parser("demo", "a test command")
        parser.add_argument("--n", type=int, required=True)
        args = parser.parse_args(argv)
        if args.n < 0:
            raise ValueError("n must be\n non-negative")
        return 0

    assert run_command("demo", body, ["--n", "3"]) == 0
    assert run_command("demo", body, ["--n", "-3"]) == 2
    assert capsys.readouterr().err == "vhmpc demo: error: n must be non-negative\n"
    assert run_command("demo", body, []) == 2
    assert capsys.readouterr().err.startswith("vhmpc demo: error: the following arguments are required")


def test_core_modules_import_without_rclpy() -> None:
    code = (
        "import sys; sys.modules['rclpy'] = None\n"
        "import vhmpc_ros.core.planning, vhmpc_ros.tools.plotting\n"
        "import vhmpc_ros.tools.cli_common, vhmpc_ros.tools.commands.plan\n"
        "print('ok')"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=_env()
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ok"
