"""Parameter files a user gets wrong, refused with the reason and the name (make coverage: unrun).

test_params.py covers ranges, choices and unknown keys; these are the type errors, the
unreadable files, the mission block and the checks of values that must fit together.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from vhmpc_ros.core import params
from vhmpc_ros.core.params import ConfigError, Mission, load_config, validate


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("node", "body", "reason"),
    [
        ("/**", "mpc: {horizon_mode: 3}", r"^mpc\.horizon_mode must be a string, got 3$"),
        ("planner", "odom_topic: [a, b]", r"odom_topic must be a string, got \['a', 'b'\]"),
        ("plant", "initial_position_m: 1.0", r"initial_position_m must be a list of numbers, got 1.0"),
        ("plant", "initial_position_m: abc", r"initial_position_m must be a list of numbers, got 'abc'"),
        ("plant", "initial_position_m: {x: 1}", r"initial_position_m must be a list of numbers"),
        ("plant", "initial_position_m: [1, x, 2]", r"initial_position_m must be a number, got 'x'"),
        ("/**", "vehicle: {mass_kg: heavy}", r"^vehicle\.mass_kg must be a number, got 'heavy'$"),
        ("/**", "vehicle: {mass_kg: true}", r"^vehicle\.mass_kg must be a number, got True$"),
        ("/**", "mpc: {phase_duration_min_s: 5.0, phase_duration_max_s: 4.0}",
         r"^need mpc\.phase_duration_min_s < mpc\.phase_duration_max_s$"),
        ("/**", "limits: {thrust_min_n: 4.7}", r"0 <= thrust_min_n < m g < thrust_max_n"),
        ("/**", "mpc: {next_target_box_m: 0.15}",
         r"^mpc\.next_target_box_m = 0\.15 m puts the box's corners past rho / 2: at most "
         r"waypoint_tolerance_m / \(2 sqrt 3\) = 0\.1443 m$"),
        ("/**", "mission: {waypoints_m: [1, 2]}", r"^mission: cannot reshape"),
        ("/**", "mission: {final_position_m: [1, 2, 3, 4]}", r"^mission: cannot reshape"),
        ("/**", "mission: {final_yaw_rad: north}", r"^mission: could not convert string to float"),
        ("/**", "mission: {waypoints_m: [1, 2, .nan]}",
         r"^mission\.waypoints_m must be finite x,y,z triples$"),
        ("/**", "mission: {final_yaw_rad: .inf}",
         r"^mission\.final_position_m and final_yaw_rad must be finite$"),
    ],
)  # fmt: skip
def test_a_wrong_type_or_misfit_is_refused_with_its_name(
    tmp_path: Path, node: str, body: str, reason: str
) -> None:
    with pytest.raises(ConfigError, match=reason):
        load_config(write(tmp_path, f"{node}:\n  ros__parameters:\n    {body}\n"))


def test_a_file_that_is_not_a_parameter_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^cannot read config .*missing\.yaml"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match=r"^cannot read config .*params\.yaml: "):
        load_config(write(tmp_path, "planner: [unclosed\n"))
    with pytest.raises(ConfigError, match=r"^config .*params\.yaml is not a mapping of node names$"):
        load_config(write(tmp_path, "- planner\n- plant\n"))
    empty = load_config(write(tmp_path, ""))  # an empty file: every declared default, no mission
    assert empty.mpc == params.MpcParams() and empty.planner == params.PlannerSettings()
    assert empty.mission.waypoints_m.shape == (0, 3) and empty.mission.final_position_m.tolist() == [0, 0, 0]


def test_the_mission_block_is_read_and_its_finite_values_kept(tmp_path: Path) -> None:
    cfg = load_config(
        write(
            tmp_path,
            "/**:\n  ros__parameters:\n    mission:\n      waypoints_m: [1, 2, 3, 4, 5, 6]\n"
            "      final_position_m: [7, 8, 9]\n      final_yaw_rad: 0.5\n",
        )
    )
    np.testing.assert_array_equal(cfg.mission.waypoints_m, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(cfg.mission.final_position_m, [7, 8, 9])
    assert cfg.mission.final_yaw_rad == 0.5


def test_validate_refuses_a_mission_built_in_code_that_is_not_finite() -> None:
    cfg = load_config()
    bad = dataclasses.replace(cfg, mission=Mission(np.array([[0.0, math.nan, 1.0]]), np.zeros(3)))
    with pytest.raises(ConfigError, match="waypoints_m must be finite x,y,z triples"):
        validate(bad)
    flat = dataclasses.replace(cfg, mission=Mission(np.zeros(3), np.zeros(3)))
    with pytest.raises(ConfigError, match="waypoints_m must be finite x,y,z triples"):
        validate(flat)
    far = dataclasses.replace(cfg, mission=Mission(np.zeros((0, 3)), np.array([0.0, math.inf, 0.0])))
    with pytest.raises(ConfigError, match="final_position_m and final_yaw_rad must be finite"):
        validate(far)


def test_without_the_source_tree_the_installed_config_is_used_or_its_absence_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    installed = tmp_path / "share" / "vhmpc.yaml"
    installed.parent.mkdir()
    installed.write_text(params.DEFAULT_CONFIG_PATH.read_text())
    monkeypatch.setattr(params, "DEFAULT_CONFIG_PATH", tmp_path / "nowhere" / "vhmpc.yaml")
    monkeypatch.setattr(params, "_installed_config_path", lambda: installed)
    assert params.default_config_path() == installed
    np.testing.assert_array_equal(
        load_config().mission.waypoints_m, load_config(installed).mission.waypoints_m
    )
    monkeypatch.setattr(params, "_installed_config_path", lambda: None)
    with pytest.raises(ConfigError, match=r"^default config not found at .*nowhere"):
        params.default_config_path()


def test_the_installed_config_is_looked_up_through_ament_when_it_is_there() -> None:
    # No colcon install here: ament's index either is not importable or does not know the package.
    assert params._installed_config_path() is None
