"""The one parameter table: its defaults, config/vhmpc.yaml, the typed settings, validation, descriptors."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from sim_plant.disturbances import COMPONENTS, PROFILES
from sim_plant.plant import plant_from_config
from vhmpc_ros.core.params import (
    DEFAULT_CONFIG_PATH,
    SECTIONS,
    Config,
    ConfigError,
    DisturbanceSettings,
    all_declarations,
    declarations,
    load_config,
    section_types,
    validate,
)
from vhmpc_ros.tools.simulation import disturbance_from_args

UNITS_BY_SUFFIX = {
    "_s": "s",
    "_m": "m",
    "_hz": "Hz",
    "_rad": "rad",
    "_n": "N",
    "_nm": "N m",
    "_kg": "kg",
    "_kgm2": "kg m^2",
    "_mps": "m/s",
    "_mps2": "m/s^2",
    "_n_per_mps": "N s/m",
    "_nm_per_radps": "N m s/rad",
}


def _flatten(block: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in block.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _yaml_parameters() -> dict[str, dict[str, Any]]:
    """Return each section's parameters as written in config/vhmpc.yaml, by dotted name."""
    raw = yaml.safe_load(DEFAULT_CONFIG_PATH.read_text())
    out = {}
    for name, (block, _prefix) in SECTIONS.items():
        values = raw[block]["ros__parameters"]
        out[name] = _flatten(values[name] if block == "/**" else values)
    return out


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("section", list(SECTIONS))
def test_the_yaml_holds_exactly_the_table_with_its_defaults(section: str) -> None:
    written = _yaml_parameters()[section]
    table = {d.name: d for d in declarations(section_types()[section])}

    assert sorted(written) == sorted(table), f"{section}: YAML keys differ from the table"
    for name, d in table.items():
        value = written[name]
        if d.kind is tuple:
            value = tuple(value)
        assert value == d.default, f"{section} {name}: YAML {value!r} != table {d.default!r}"
        if d.kind is float:  # ROS types 1 as an integer: a float parameter must be written 1.0
            assert isinstance(value, float), f"{section} {name} must be written as a float"
        else:
            assert isinstance(value, d.kind), f"{section} {name} is a {type(value).__name__}"


def test_the_loaded_default_config_equals_the_dataclass_defaults() -> None:
    cfg = load_config()
    for name, cls in section_types().items():
        assert getattr(cfg, name) == cls(), name
    assert cfg.mpc.nodes_per_phase == 8 and cfg.mpc.solve_budget_s == 0.03  # the product's values


def test_every_declaration_is_complete_and_its_default_valid() -> None:
    names = set()
    for section, full, d in all_declarations():
        assert d.info.description, full
        assert d.kind in (bool, int, float, str, tuple), full
        assert (section, full) not in names
        names.add((section, full))
        d.info.check(full, d.default)
        suffix = max((s for s in UNITS_BY_SUFFIX if d.name.endswith(s)), key=len, default=None)
        if suffix is not None and d.kind in (float, tuple):
            assert d.info.unit == UNITS_BY_SUFFIX[suffix], f"{full}: unit {d.info.unit!r}"
        if d.info.choices:
            assert d.kind is str and d.default in d.info.choices, full
    validate(load_config())


def test_choices_agree_with_the_code_that_interprets_them() -> None:
    pytest.importorskip("rclpy")
    from vhmpc_ros.ros.node_common import ClockMode

    table = {(s, full): d for s, full, d in all_declarations()}
    modes = tuple(m.value for m in ClockMode)
    assert table["planner", "clock_mode"].info.choices == modes
    assert table["plant", "clock_mode"].info.choices == modes
    assert table["plant", "disturbance.profile"].info.choices == PROFILES
    assert table["plant", "disturbance.components"].info.choices == tuple(COMPONENTS)


def test_descriptors_come_from_the_table() -> None:
    pytest.importorskip("rclpy")
    from vhmpc_ros.ros.node_common import descriptor

    table = {full: d for _s, full, d in all_declarations()}
    cycle = descriptor("mpc.cycle_period_s", table["mpc.cycle_period_s"])
    assert cycle.read_only and cycle.description.endswith("[s]")
    assert cycle.floating_point_range[0].from_value == 1e-3 and cycle.floating_point_range[0].to_value == 10.0
    nodes = descriptor("mpc.nodes_per_phase", table["mpc.nodes_per_phase"])
    assert (nodes.integer_range[0].from_value, nodes.integer_range[0].to_value) == (2, 60)
    assert not descriptor("odom_timeout_s", table["odom_timeout_s"]).read_only
    assert "lockstep" in descriptor("clock_mode", table["clock_mode"]).additional_constraints


@pytest.mark.parametrize(
    ("node", "body", "reason"),
    [
        ("/**", "mpc: {nodes_per_phase: 100}", r"mpc\.nodes_per_phase must be <= 60"),
        ("/**", "mpc: {gamma: -1.0}", r"mpc\.gamma must be >= 0"),
        ("/**", "mpc: {horizon_mode: sometimes}", r"mpc\.horizon_mode must be one"),
        ("/**", "mpc: {nodes_per_phase: 8.5}", r"must be an integer"),
        ("/**", "mpc: {tracking_feedback: 1}", r"true or false"),
        ("/**", "mpc: {nodes: 8}", r"unknown parameters \['mpc\.nodes'\]"),
        ("/**", "vehicle: {mass_kg: .nan}", r"vehicle\.mass_kg must be finite"),
        ("/**", "limits: {thrust_max_n: 4.0}", r"thrust_min_n < m g < thrust_max_n"),
        ("/**", "mission: {waypoint_m: [1, 2, 3]}", r"mission\.waypoint_m"),
        ("planner", "clock_mode: fast", r"planner: clock_mode must be one of"),
        ("planner", "mpc: {lookahead_phases: -1}", r"mpc\.lookahead_phases must be >= 0"),
        ("plant", "initial_position_m: [1.0, 2.0]", r"initial_position_m must be 3"),
        ("plant", "disturbance: {profile: hurricane}", r"disturbance\.profile"),
        ("plant", "mismatch: {mas_scale: 1.0}", r"mismatch\.mas_scale"),
        ("plant", "disturbance: 3.0", r"disturbance must be a block"),
    ],
)
def test_a_bad_value_in_a_file_is_refused_with_its_name(
    tmp_path: Path, node: str, body: str, reason: str
) -> None:
    path = _write(tmp_path, f"{node}:\n  ros__parameters:\n    {body}\n")
    with pytest.raises(ConfigError, match=reason):
        load_config(path)


def test_a_file_overrides_only_what_it_names(tmp_path: Path) -> None:
    cfg = load_config(
        _write(
            tmp_path,
            "/**:\n  ros__parameters:\n    mpc:\n      gamma: 0.002\n"
            "planner:\n  ros__parameters:\n    odom_timeout_s: 1\n    mpc:\n      nodes_per_phase: 10\n"
            "plant:\n  ros__parameters:\n    disturbance:\n      bound: 1.5\n",
        )
    )
    default = Config(vehicle=cfg.vehicle, limits=cfg.limits, mpc=type(cfg.mpc)(), mission=cfg.mission)
    assert cfg.mpc == dataclasses.replace(default.mpc, gamma=0.002, nodes_per_phase=10)
    assert cfg.planner == dataclasses.replace(default.planner, odom_timeout_s=1.0)
    assert isinstance(cfg.planner.odom_timeout_s, float)
    assert cfg.plant.disturbance == DisturbanceSettings(bound=1.5)
    assert cfg.mission.targets().shape == (1, 3)  # no mission in this file: only the origin


def test_validate_applies_the_table_to_modified_settings() -> None:
    cfg = load_config()
    with pytest.raises(ConfigError, match=r"mpc\.fixed_horizon_s must be >= 0\.01"):
        validate(dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, fixed_horizon_s=0.0)))
    bad = dataclasses.replace(cfg.plant, disturbance=DisturbanceSettings(bound=math.inf))
    with pytest.raises(ConfigError, match=r"plant: disturbance\.bound must be finite"):
        validate(dataclasses.replace(cfg, plant=bad))


def test_bound_alone_selects_the_random_profile_everywhere() -> None:
    d = DisturbanceSettings()
    assert d.with_overrides() == d
    assert d.with_overrides(bound=0.3).profile == "random"
    assert d.with_overrides(bound=0.3, profile="gust").profile == "gust"
    assert d.with_overrides(bound=0.0).profile == "none"
    assert DisturbanceSettings(profile="sinusoid").with_overrides(bound=1.0).profile == "sinusoid"


@pytest.mark.parametrize("profile", ["sinusoid", "gust", "random"])
def test_sim_and_the_plant_build_one_disturbance_from_one_config(tmp_path: Path, profile: str) -> None:
    # The profile options (frequency, phase, rotation, gust timing, resampling) reach both.
    cfg = load_config(
        _write(
            tmp_path,
            "plant:\n  ros__parameters:\n    disturbance:\n"
            f"      profile: {profile}\n      bound: 1.0\n      seed: 3\n      frequency_hz: 2.0\n"
            "      phase_rad: 0.7\n      rotating: true\n      gust_duration_s: 0.3\n      mean_gap_s: 0.4\n"
            "      resample_period_s: 0.1\n",
        )
    )
    times = np.linspace(0.0, 5.0, 401)
    plant_w = plant_from_config(cfg).disturbance
    sim_w = disturbance_from_args(cfg, None, None, None, None)
    default_w = disturbance_from_args(load_config(), 1.0, profile, None, 3)
    sampled = np.array([plant_w(t) for t in times])
    np.testing.assert_array_equal(sampled, np.array([sim_w(t) for t in times]))
    assert np.max(np.abs(sampled - np.array([default_w(t) for t in times]))) > 0.1  # the options matter


def test_the_architecture_doc_holds_the_generated_table() -> None:
    from vhmpc_ros.core.params import parameter_table

    text = (DEFAULT_CONFIG_PATH.parents[1] / "docs" / "architecture.md").read_text()
    start = "<!-- parameter table: generated by python -m vhmpc_ros.core.params -->\n"
    end = "<!-- end of the parameter table -->"
    assert start in text and end in text
    table = text.split(start, 1)[1].split(end, 1)[0]
    assert table == parameter_table(), (
        "docs/architecture.md: replace the parameter table by the output of "
        "`.venv/bin/python -m vhmpc_ros.core.params`"
    )
