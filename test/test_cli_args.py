"""Every command takes a value that starts with a minus: negative coordinates, negative numbers.

argparse alone reads ``--waypoints "-3,2,1;4,4,4"`` as two options and fails with
``expected one argument``; ``cli_common.CommandParser`` attaches such a value to its option.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vhmpc_ros.core.params import load_config
from vhmpc_ros.tools import cli
from vhmpc_ros.tools.cli_common import CliError, attach_negative_values, mission_from_args
from vhmpc_ros.tools.commands import bench, bounds, demo, experiments, montecarlo, plan, record, sim

CFG = load_config()


def test_a_negative_value_is_attached_to_its_option() -> None:
    argv = ["--waypoints", "-3,2,1;4,4,4", "--final", "-1,-2,3", "--gamma", "-.5", "--quiet", "--out", "x"]
    assert attach_negative_values(argv) == [
        "--waypoints=-3,2,1;4,4,4", "--final=-1,-2,3", "--gamma=-.5", "--quiet", "--out", "x",
    ]  # fmt: skip
    assert attach_negative_values(["--out", "-x"]) == ["--out", "-x"]  # not a number: left to argparse
    assert attach_negative_values(["-3,2,1"]) == ["-3,2,1"]  # no option before it


@pytest.mark.parametrize("command", [plan, sim, demo])
def test_mission_options_take_negative_coordinates(command) -> None:
    args = command.build_parser().parse_args(["--waypoints", "-3,2,1;4,4,4", "--final", "-1,-2,3"])
    mission = mission_from_args(CFG.mission, args.waypoints, args.final, start_m=np.zeros(3))
    np.testing.assert_array_equal(mission.waypoints_m, [[-3.0, 2.0, 1.0], [4.0, 4.0, 4.0]])
    np.testing.assert_array_equal(mission.final_position_m, [-1.0, -2.0, 3.0])
    # The negative value must not swallow the option after it, nor be swallowed.
    args = command.build_parser().parse_args(["--final", "-1,-2,3", "--waypoints", "-0.5,0,1"])
    assert (args.final, args.waypoints) == ("-1,-2,3", "-0.5,0,1")


def test_sim_takes_a_negative_start_state_and_yaw() -> None:
    args = sim.build_parser().parse_args(
        ["--initial-state", "-1,0,2,0,0,0,0,0,-0.3,0,0,0", "--final-yaw-rad", "-1"]
    )
    assert args.initial_state.startswith("-1,") and args.final_yaw_rad == -1.0


@pytest.mark.parametrize(
    ("command", "argv", "reason"),
    [
        (plan, ["--gamma", "-1"], "must be >= 0"),
        (sim, ["--gamma", "-1"], "must be >= 0"),
        (record, ["--out", "f.mcap", "--duration", "-2"], "must be >= 0"),
        (demo, ["--disturbance", "-0.5"], "must be >= 0"),
        (demo, ["--timeout-s", "-5"], "must be >= 0"),
        (bounds, ["--rho", "-0.5"], "must be >= 0"),
        (bounds, ["--dt", "-.1"], "must be >= 0"),
        (experiments, ["--max-time", "-3"], "must be >= 0"),
        (montecarlo, ["--position-offset-m", "-1"], "must be >= 0"),
    ],
)
def test_a_negative_number_out_of_range_is_refused_for_what_it_is(command, argv, reason) -> None:
    # The error names the range, not "expected one argument".
    with pytest.raises(CliError, match=reason):
        command.build_parser().parse_args(argv)


def test_experiments_and_montecarlo_lists_may_start_with_a_minus() -> None:
    assert experiments.build_parser().parse_args(["--w-levels", "-1,2"]).w_levels == "-1,2"
    assert montecarlo.build_parser().parse_args(["--bounds", "-1,0"]).bounds == "-1,0"


def test_bench_passes_an_absolute_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert bench.absolute_out(["--out", "runs/b", "--cycles", "3"]) == ["--out", str(tmp_path / "runs/b"),
                                                                       "--cycles", "3"]  # fmt: skip
    assert bench.absolute_out(["--out=r"]) == [f"--out={tmp_path / 'r'}"]


def test_sim_flies_through_a_negative_waypoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    code = cli.main(
        ["sim", "--waypoints", "-2,1,1", "--final", "-2,-1,2", "--budget-s", "0", "--max-time-s", "12",
         "--quiet", "--out", str(out)]
    )  # fmt: skip
    assert code == 0, capsys.readouterr()
    summary = json.loads((out / "sim.json").read_text())
    rho = CFG.mpc.waypoint_tolerance_m
    assert summary["success"] is True
    assert summary["waypoints"][0]["passed"] and summary["waypoints"][0]["min_distance_m"] <= rho
    assert summary["final_error_m"] <= rho
