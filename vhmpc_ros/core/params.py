"""Parameters of the vehicle, its limits and the method, loaded from config/."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

NX = 12  # state dimension [px,py,pz, vx,vy,vz, phi,theta,psi, p,q,r]
NU = 4  # input dimension [Fz, tau_x, tau_y, tau_z]


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range."""


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Rigid-body constants of the quadrotor (thesis Chapter 2)."""

    mass_kg: float = 0.468
    inertia_xx_kgm2: float = 4.856e-3
    inertia_yy_kgm2: float = 4.856e-3
    inertia_zz_kgm2: float = 8.801e-3
    gravity_mps2: float = 9.81

    @property
    def hover_thrust_n(self) -> float:
        """Return the collective thrust that balances gravity."""
        return self.mass_kg * self.gravity_mps2


@dataclasses.dataclass(frozen=True)
class Limits:
    """Input and attitude bounds."""

    thrust_max_n: float = 2.5 * 0.468 * 9.81
    thrust_min_n: float = 0.0
    torque_xy_max_nm: float = 0.3
    torque_z_max_nm: float = 0.1
    tilt_max_rad: float = 1.2

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (lower, upper) bounds of u = [Fz, tau_x, tau_y, tau_z]."""
        upper = np.array(
            [self.thrust_max_n, self.torque_xy_max_nm, self.torque_xy_max_nm, self.torque_z_max_nm]
        )
        lower = np.array(
            [self.thrust_min_n, -self.torque_xy_max_nm, -self.torque_xy_max_nm, -self.torque_z_max_nm]
        )
        return lower, upper

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """Return u saturated to the input box."""
        lower, upper = self.input_bounds()
        return np.clip(u, lower, upper)


@dataclasses.dataclass(frozen=True)
class MpcParams:
    """Settings of the (variable-horizon) MPC, thesis Chapter 4."""

    cycle_period_s: float = 0.1
    waypoint_tolerance_m: float = 0.5
    gamma: float = 1e-4
    nodes_per_phase: int = 12
    lookahead_phases: int = 0
    horizon_mode: str = "variable"
    fixed_horizon_s: float = 3.0
    phase_duration_min_s: float = 0.02
    phase_duration_max_s: float = 30.0
    solve_budget_s: float = 0.09
    plan_max_age_s: float = 0.5
    tracking_feedback: bool = True
    capture_speed_mps: float = 0.5
    torque_regularization: float = 0.1
    capture_hold_s: float = 1.0


@dataclasses.dataclass(frozen=True)
class Mission:
    """Interior waypoints (positions) and the final rest point."""

    waypoints_m: np.ndarray  # (n, 3)
    final_position_m: np.ndarray  # (3,)
    final_yaw_rad: float = 0.0

    def final_state(self) -> np.ndarray:
        """Return the fully specified 12-state rest point at the end of the mission."""
        x = np.zeros(NX)
        x[0:3] = self.final_position_m
        x[8] = self.final_yaw_rad
        return x

    def targets(self) -> np.ndarray:
        """Return all phase-end positions: the waypoints then the final point, shape (n+1, 3)."""
        return np.vstack([self.waypoints_m.reshape(-1, 3), self.final_position_m.reshape(1, 3)])


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything the core needs, as loaded from one parameter file."""

    vehicle: VehicleParams
    limits: Limits
    mpc: MpcParams
    mission: Mission
    plant: dict[str, Any]
    planner: dict[str, Any]


DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[2] / "config" / "vhmpc.yaml"


def _installed_config_path() -> Path | None:
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory("vhmpc_ros")) / "config" / "vhmpc.yaml"
    except Exception:  # noqa: BLE001 - not installed through ament
        return None


def default_config_path() -> Path:
    """Return the path of the default parameter file (source tree or install)."""
    if DEFAULT_CONFIG_PATH.is_file():
        return DEFAULT_CONFIG_PATH
    installed = _installed_config_path()
    if installed is not None and installed.is_file():
        return installed
    raise ConfigError(f"default config not found at {DEFAULT_CONFIG_PATH}")


def _section(raw: dict[str, Any], key: str) -> dict[str, Any]:
    block = raw.get(key, {}) or {}
    return dict(block.get("ros__parameters", {}) or {})


def _build(cls: type, values: dict[str, Any]) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(known)
    if unknown:
        raise ConfigError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    out = {}
    for name, value in values.items():
        default = known[name].default
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{name} must be true or false, got {value!r}")
        elif isinstance(default, (int, float)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ConfigError(f"{name} must be finite, got {value!r}")
            value = type(default)(value)
        out[name] = value
    return cls(**out)


def validate(cfg: Config) -> None:
    """Raise ConfigError if a value is out of its physical range."""
    v, lim, mpc = cfg.vehicle, cfg.limits, cfg.mpc
    for name in ("mass_kg", "inertia_xx_kgm2", "inertia_yy_kgm2", "inertia_zz_kgm2", "gravity_mps2"):
        if getattr(v, name) <= 0:
            raise ConfigError(f"vehicle.{name} must be positive")
    if not 0 <= lim.thrust_min_n < v.hover_thrust_n < lim.thrust_max_n:
        raise ConfigError("limits must satisfy 0 <= thrust_min_n < m g < thrust_max_n")
    if lim.torque_xy_max_nm <= 0 or lim.torque_z_max_nm <= 0:
        raise ConfigError("torque limits must be positive")
    if not 0 < lim.tilt_max_rad < math.pi / 2:
        raise ConfigError("limits.tilt_max_rad must be in (0, pi/2)")
    if not 0 < mpc.cycle_period_s <= 10:
        raise ConfigError("mpc.cycle_period_s must be in (0, 10]")
    if mpc.waypoint_tolerance_m <= 0:
        raise ConfigError("mpc.waypoint_tolerance_m must be positive")
    if mpc.gamma < 0:
        raise ConfigError("mpc.gamma must be >= 0")
    if not 2 <= mpc.nodes_per_phase <= 60:
        raise ConfigError("mpc.nodes_per_phase must be in [2, 60]")
    if mpc.lookahead_phases < 0:
        raise ConfigError("mpc.lookahead_phases must be >= 0 (0 = all)")
    if mpc.horizon_mode not in ("variable", "fixed"):
        raise ConfigError("mpc.horizon_mode must be 'variable' or 'fixed'")
    if not 0 < mpc.phase_duration_min_s < mpc.phase_duration_max_s:
        raise ConfigError("need 0 < phase_duration_min_s < phase_duration_max_s")
    wps = cfg.mission.waypoints_m
    if wps.ndim != 2 or wps.shape[1] != 3 or not np.all(np.isfinite(wps)):
        raise ConfigError("mission.waypoints_m must be finite x,y,z triples")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a parameter file (ROS params format); None loads the default."""
    path = Path(path) if path is not None else default_config_path()
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from exc
    base = _section(raw, "/**")
    planner = _section(raw, "planner")
    plant = _section(raw, "plant")
    # A node section may override a shared block, as ROS would.
    for key in ("vehicle", "limits", "mpc", "mission"):
        for node_block in (planner,):
            if key in node_block:
                base.setdefault(key, {}).update(node_block.pop(key))
    mission_raw = dict(base.get("mission", {}))
    try:
        wps = np.asarray(mission_raw.pop("waypoints_m", []), dtype=float).reshape(-1, 3)
        final = np.asarray(mission_raw.pop("final_position_m", [0, 0, 0]), dtype=float).reshape(3)
    except ValueError as exc:
        raise ConfigError(f"mission: {exc}") from exc
    cfg = Config(
        vehicle=_build(VehicleParams, dict(base.get("vehicle", {}))),
        limits=_build(Limits, dict(base.get("limits", {}))),
        mpc=_build(MpcParams, dict(base.get("mpc", {}))),
        mission=Mission(wps, final, float(mission_raw.pop("final_yaw_rad", 0.0))),
        plant=plant,
        planner=planner,
    )
    validate(cfg)
    return cfg
