"""Parameters of the vehicle, its limits, the method and the nodes: one declaration each.

Every parameter is one field of a settings dataclass below, declared with
:func:`param`: its name (the field), type (the annotation), default, range or
choices, unit, description and whether it may change at run time. That one
declaration drives

- the ROS parameters of both nodes (``vhmpc_ros.ros.node_common.declare_settings``
  declares every field with a ``ParameterDescriptor`` built from it),
- validation (:func:`validate`: every range and choice, then the cross-field
  rules such as ``thrust_min_n < m g < thrust_max_n``),
- the parameter table of ``docs/architecture.md`` (``python -m vhmpc_ros.core.params``),
- and ``config/vhmpc.yaml``, whose values test/test_params.py checks against
  the defaults here, key by key in both directions.

To add a parameter: add a field with :func:`param` to the section's dataclass
and the same key with the same value to ``config/vhmpc.yaml``; the nodes
declare it and validation checks it with no other change.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import typing
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

NX = 12  # state dimension [px,py,pz, vx,vy,vz, phi,theta,psi, p,q,r]
NU = 4  # input dimension [Fz, tau_x, tau_y, tau_z]


SOLVER_BACKENDS = ("ipopt", "fatrop")  # the names of vhmpc_ros.core.backends.BACKENDS that ship


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range."""


@dataclasses.dataclass(frozen=True)
class ParamInfo:
    """What one parameter means and which values it accepts (its type is the field's annotation)."""

    description: str
    unit: str = ""
    low: float | None = None  # closed range [low, high]; None: unbounded on that side
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True  # structural: fixed once the node is up
    length: int | None = None  # a list of this many numbers

    def text(self) -> str:
        """Return the description with its unit, as a ROS descriptor states it."""
        return f"{self.description} [{self.unit}]" if self.unit else self.description

    def check(self, name: str, value: Any) -> None:
        """Raise ConfigError unless ``value`` is finite, in range and one of the choices."""
        if self.choices and value not in self.choices:
            raise ConfigError(f"{name} must be one of {list(self.choices)}, got {value!r}")
        if isinstance(value, bool) or isinstance(value, str):
            return
        numbers = np.asarray(value, dtype=float).reshape(-1)
        if self.length is not None and numbers.size != self.length:
            raise ConfigError(f"{name} must be {self.length} numbers, got {value!r}")
        if not np.all(np.isfinite(numbers)):
            raise ConfigError(f"{name} must be finite, got {value!r}")
        if self.low is not None and np.any(numbers < self.low):
            raise ConfigError(f"{name} must be >= {self.low:g}, got {value!r}")
        if self.high is not None and np.any(numbers > self.high):
            raise ConfigError(f"{name} must be <= {self.high:g}, got {value!r}")


def param(
    default: Any,
    description: str,
    unit: str = "",
    low: float | None = None,
    high: float | None = None,
    choices: tuple[str, ...] = (),
    read_only: bool = True,
    length: int | None = None,
) -> Any:
    """Declare one parameter: a dataclass field with its default and :class:`ParamInfo`."""
    info = ParamInfo(description, unit, low, high, choices, read_only, length)
    return dataclasses.field(default=default, metadata={"param": info})


def section(cls: type) -> Any:
    """Declare a nested block of parameters (``disturbance.*``) holding ``cls``'s defaults."""
    return dataclasses.field(default_factory=cls)


@dataclasses.dataclass(frozen=True)
class Declaration:
    """One parameter as the table holds it: dotted name inside its section, type, default, info."""

    name: str
    kind: type
    default: Any
    info: ParamInfo


@functools.cache
def declarations(cls: type) -> tuple[Declaration, ...]:
    """Return every parameter of a settings dataclass, nested blocks flattened to dotted names."""
    hints = typing.get_type_hints(cls)
    out: list[Declaration] = []
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            out += [dataclasses.replace(d, name=f"{f.name}.{d.name}") for d in declarations(kind)]
        elif "param" in f.metadata:
            origin = typing.get_origin(kind) or kind
            out.append(Declaration(f.name, origin, f.default, f.metadata["param"]))
    return tuple(out)


def value_at(settings: Any, dotted: str) -> Any:
    """Return the value of ``settings`` at a dotted name (``disturbance.bound``)."""
    for part in dotted.split("."):
        settings = getattr(settings, part)
    return settings


def _coerce(kind: type, name: str, value: Any) -> Any:
    """Return value as the declared type; raise ConfigError on a wrong type."""
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    if kind is tuple:
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
            raise ConfigError(f"{name} must be a list of numbers, got {value!r}")
        return tuple(_coerce(float, name, v) for v in value)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    if kind is int:
        if float(value) != int(value):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return int(value)
    return float(value)


def settings_from_mapping(cls: type, values: Mapping[str, Any], prefix: str = "") -> Any:
    """Build a settings dataclass from nested mappings; missing keys keep their defaults.

    Raises
    ------
    ConfigError
        On an unknown key or a value of the wrong type (ranges are :func:`check_settings`'s).
    """
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(known)
    if unknown:
        raise ConfigError(f"unknown parameters {sorted(prefix + k for k in unknown)}")
    out: dict[str, Any] = {}
    for name, value in values.items():
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{prefix}{name} must be a block of parameters, got {value!r}")
            out[name] = settings_from_mapping(kind, value, f"{prefix}{name}.")
        else:
            out[name] = _coerce(typing.get_origin(kind) or kind, prefix + name, value)
    return cls(**out)


def check_settings(settings: Any, prefix: str = "") -> None:
    """Raise ConfigError if any parameter of ``settings`` is outside its declared range or choices."""
    for d in declarations(type(settings)):
        d.info.check(prefix + d.name, value_at(settings, d.name))


# ---- the sections of config/vhmpc.yaml

_CLOCK_MODE_CHOICES = ("realtime", "lockstep")


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Rigid-body constants of the quadrotor (thesis Chapter 2)."""

    mass_kg: float = param(0.468, "vehicle mass m", "kg", 1e-3, 1e3)
    inertia_xx_kgm2: float = param(4.856e-3, "moment of inertia Ixx", "kg m^2", 1e-7, 1e2)
    inertia_yy_kgm2: float = param(4.856e-3, "moment of inertia Iyy", "kg m^2", 1e-7, 1e2)
    inertia_zz_kgm2: float = param(8.801e-3, "moment of inertia Izz", "kg m^2", 1e-7, 1e2)
    gravity_mps2: float = param(9.81, "gravity g, acting along world -z (ENU)", "m/s^2", 0.1, 100.0)

    @property
    def hover_thrust_n(self) -> float:
        """Return the collective thrust that balances gravity."""
        return self.mass_kg * self.gravity_mps2


@dataclasses.dataclass(frozen=True)
class Limits:
    """Input and attitude bounds."""

    thrust_max_n: float = param(11.47716, "largest collective thrust Fz (2.5 m g)", "N", 0.0, 1e4)
    thrust_min_n: float = param(0.0, "smallest collective thrust Fz", "N", 0.0, 1e4)
    torque_xy_max_nm: float = param(0.3, "bound on |tau_x| and |tau_y|", "N m", 1e-6, 1e2)
    torque_z_max_nm: float = param(0.1, "bound on |tau_z|", "N m", 1e-6, 1e2)
    tilt_max_rad: float = param(
        1.2, "bound on |roll| and |pitch|, clear of the Euler singularity", "rad", 1e-3, 1.57
    )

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

    cycle_period_s: float = param(0.1, "MPC cycle delta t: one re-solve per period", "s", 1e-3, 10.0)
    waypoint_tolerance_m: float = param(0.5, "waypoint tolerance rho: passage within this", "m", 1e-3, 100.0)
    gamma: float = param(1e-4, "weight gamma of ||u|| in the cost integral(1 + gamma ||u||) dt", "", 0.0, 1e3)
    nodes_per_phase: int = param(8, "LGL polynomial degree N per phase (N+1 nodes)", "", 2, 60)
    lookahead_phases: int = param(
        0,
        "phases (waypoints) planned ahead; 0 = all remaining, in a sliding window on long missions",
        "",
        0,
        50,
    )
    horizon_mode: str = param(
        "variable",
        "'variable' (VH-MPC, free phase durations) or 'fixed' (fixed-horizon MPC, Case A)",
        choices=("variable", "fixed"),
    )
    fixed_horizon_s: float = param(3.0, "prediction horizon T_p of the fixed-horizon MPC", "s", 1e-2, 1e2)
    phase_duration_min_s: float = param(0.02, "smallest phase duration", "s", 1e-4, 1e2)
    phase_duration_max_s: float = param(30.0, "largest phase duration", "s", 1e-2, 1e4)
    solve_budget_s: float = param(
        0.03,
        "wall-time budget of one warm solve, guess to plan (a cold one "
        "gets 0.8 cycle); 0 = none (forced in lockstep)",
        "s",
        0.0,
        10.0,
    )
    plan_max_age_s: float = param(
        0.5, "a previous plan is reused after a failed solve while younger than this", "s", 0.0, 10.0
    )
    # Over two namespaces at 100 ms one way the vehicle passed 90 deg of tilt (1.74-2.08 rad) with
    # the full bound: a correction acts a round trip late, while the attitude runs on.
    delay_tilt_rate_radps: float = param(
        2.5,
        "realtime: the node tilt bound shrinks by 2 x this x (the link's one-way delay - 30 ms), the tilt "
        "an attitude turning at this rate adds over the round trip (never below half the limit); 0 = off",
        "rad/s",
        0.0,
        100.0,
    )
    tracking_feedback: bool = param(True, "add LQR feedback toward the plan's x*(t) between solves")
    capture_speed_mps: float = param(
        0.5, "final state captured within rho and below this speed", "m/s", 0.0, 100.0
    )
    capture_hold_s: float = param(1.0, "in-process runs keep flying this long after capture", "s", 0.0, 100.0)
    torque_regularization: float = param(
        0.1,
        "weight of the convex term (T/2) sum w_i ||tau_i/tau_max||^2 added to the running cost",
        "",
        0.0,
        1e3,
    )
    solver_backend: str = param(
        "ipopt", "NLP solver backend of every cycle (vhmpc_ros.core.backends)", choices=SOLVER_BACKENDS
    )
    next_target_box_m: float = param(
        0.0,
        "each cycle's plan may reach the next target anywhere in a box of this half-width around it "
        "(0 = exactly on it, as the thesis); at most rho / (2 sqrt 3), so the box lies within rho / 2",
        "m",
        0.0,
        10.0,
    )


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """Parameters of the ``planner`` node alone (its ROS names have no prefix)."""

    clock_mode: str = param(
        "realtime",
        "clock mode: 'realtime' (against the wall clock) or 'lockstep' "
        "(the plant publishes /clock and steps only once answered; also "
        "use_sim_time:=true)",
        choices=_CLOCK_MODE_CHOICES,
    )
    control_rate_hz: float = param(
        100.0, "rate of cmd_wrench in realtime mode (lockstep answers every odom)", "Hz", 1.0, 1000.0
    )
    odom_timeout_s: float = param(
        0.3,
        "odometry older than this is stale: no setpoint, no new plan",
        "s",
        1e-3,
        10.0,
        read_only=False,
    )
    # 0.18 s sits between what the mission was measured to complete over and what overturned it:
    # over two namespaces (docs/two_hosts.md) 100 ms one way completed and 200 ms overturned while
    # the planner still commanded (the lead, 0.21 s, inside odom_timeout_s). The age on arrival
    # includes the planner's own queueing: 100 ms one way measured 150 ms at load 3-5, 200 ms 219 ms.
    link_delay_max_s: float = param(
        0.18,
        "realtime: odometry arriving older than this (median of the last 50 on arrival: the link's "
        "one-way delay) means the feedback comes too late to stabilise the vehicle: no setpoint, no "
        "new plan, until the median is back under 0.8 of it; the autopilot's failsafe holds the vehicle",
        "s",
        0.001,
        10.0,
        read_only=False,
    )
    latency_compensation: bool = param(
        True,
        "solve from the state predicted over the expected solve latency (realtime mode)",
        read_only=False,
    )
    latency_window: int = param(20, "recent solves whose median is the expected solve latency", "", 1, 1000)
    initial_latency_s: float = param(0.05, "expected solve latency before any solve was timed", "s", 0.0, 1.0)
    plan_late_s: float = param(
        0.05,
        "realtime: a plan handed over this long after the start it was solved for (a solve the CPU "
        "starved) is not flown: braking in place, the next cycle plans cold from where the vehicle is",
        "s",
        0.001,
        10.0,
        read_only=False,
    )
    command_stall_s: float = param(
        0.05,
        "realtime: a control tick this long after the previous one means this process is starved of "
        "CPU (its feedback is too late to stabilise the attitude): no setpoint until the ticks have been "
        "on time for command_resume_s, the autopilot's failsafe holds the vehicle meanwhile",
        "s",
        0.011,
        10.0,
        read_only=False,
    )
    command_resume_s: float = param(
        1.0, "realtime: ticks on time for this long after a stall before commanding again", "s", 0.0, 60.0,
        read_only=False,
    )  # fmt: skip
    # Off by default: at 0.1 s the prediction (ten setpoints a tick) slowed the solves beside it
    # two-fold in the nominal realtime flight (warm median 31.7 ms against 11.9 ms, 13.45 s against
    # 10.01 s); the command_stall_s stop alone kept starved flights upright (docs/faults.md).
    command_ahead_s: float = param(
        0.0,
        "realtime: each control tick also sends the setpoints of this long ahead, one per 10 ms, "
        "predicted under the law, so a planner process stalled that long leaves the vehicle a schedule "
        "instead of one torque held; 0 sends one setpoint per tick",
        "s",
        0.0,
        0.5,
        read_only=False,
    )
    path_samples_per_phase: int = param(10, "poses per phase in vhmpc/predicted_path", "", 2, 200)
    max_waypoints: int = param(500, "most poses (waypoints + final point) in one mission", "", 1, 100000)
    workspace_radius_m: float = param(
        1000.0, "every waypoint within this distance of the odom origin", "m", 1.0, 1e7
    )
    max_mission_time_s: float = param(3600.0, "longest planned total time of a mission", "s", 1.0, 1e6)
    odom_topic: str = param("odom", "odometry input (nav_msgs/Odometry)")
    waypoints_topic: str = param("waypoints", "waypoint list input (geometry_msgs/PoseArray)")
    cmd_topic: str = param("cmd_wrench", "setpoint output (geometry_msgs/WrenchStamped)")
    path_topic: str = param("vhmpc/predicted_path", "predicted path output (nav_msgs/Path)")
    target_topic: str = param("vhmpc/active_target", "active waypoint output (geometry_msgs/PointStamped)")
    odom_frame: str = param(
        "odom", "world frame (REP 105): odometry and waypoints in it accepted; path, target, markers in it"
    )
    base_frame: str = param("base_link", "body frame (REP 105): odometry child accepted; cmd_wrench in it")
    autostart: bool = param(
        True,
        "configure and activate at start, building NLPs per mission (false: a lifecycle node "
        "waiting unconfigured; configure builds every NLP)",
    )


@dataclasses.dataclass(frozen=True)
class DisturbanceSettings:
    """The plant's bounded disturbance w(t) (``disturbance.*``; thesis eq. 4.3)."""

    bound: float = param(0.0, "W: ||w(t)||_2 <= W at every instant", "", 0.0, 1e3)
    profile: str = param(
        "none",
        "disturbance profile",
        choices=("none", "constant", "random", "sinusoid", "gust", "adversarial"),
    )
    components: str = param(
        "all", "components w acts on: all 12, or the velocity derivatives", choices=("all", "translational")
    )
    seed: int = param(0, "seed of the disturbance's random generator", "", 0, 2**31 - 1)
    resample_period_s: float = param(0.5, "period of the random profile", "s", 1e-3, 1e3)
    frequency_hz: float = param(0.5, "frequency of the sinusoid profile", "Hz", 1e-4, 1e3)
    phase_rad: float = param(0.0, "phase of the sinusoid profile", "rad", -1e3, 1e3)
    rotating: bool = param(False, "sinusoid profile: rotate a constant-magnitude vector")
    gust_duration_s: float = param(1.0, "duration of one gust (gust profile)", "s", 1e-3, 1e3)
    mean_gap_s: float = param(2.0, "mean gap between gusts (gust profile)", "s", 1e-3, 1e4)

    def with_overrides(
        self,
        bound: float | None = None,
        profile: str | None = None,
        components: str | None = None,
        seed: int | None = None,
    ) -> DisturbanceSettings:
        """Return these settings with command-line overrides; a bound alone means the random profile."""
        changes = {"bound": bound, "profile": profile, "components": components, "seed": seed}
        out = dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})
        if profile is None and bound is not None and bound > 0 and out.profile == "none":
            out = dataclasses.replace(out, profile="random")
        return out


@dataclasses.dataclass(frozen=True)
class MismatchSettings:
    """Differences between the simulated plant and the planner's nominal model (``mismatch.*``)."""

    mass_scale: float = param(1.0, "true mass / nominal mass", "", 0.1, 10.0)
    inertia_scale: float = param(1.0, "true inertia / nominal inertia", "", 0.1, 10.0)
    linear_drag_n_per_mps: float = param(0.0, "linear drag F_D = -c v", "N s/m", 0.0, 100.0)
    angular_drag_nm_per_radps: float = param(0.0, "angular drag tau_D = -c omega", "N m s/rad", 0.0, 100.0)


@dataclasses.dataclass(frozen=True)
class FaultSettings:
    """Fault injection of the plant (``faults.*``), all off by default; times are simulated, from t = 0."""

    odom_drop_windows_s: tuple[float, ...] = param(
        (0.0, 0.0),
        "odometry lost in windows [start, end, start, end, ...] of simulated time; [0, 0] = none",
        "s",
        0.0,
        1e6,
        read_only=False,
    )
    odom_delay_s: float = param(
        0.0, "odometry published this much later, its own stamp kept (realtime only)", "s", 0.0, 10.0
    )
    odom_noise_std: tuple[float, ...] = param(
        (0.0, 0.0, 0.0, 0.0),
        "Gaussian odometry noise std: position [m], velocity [m/s], Euler angles [rad], body rates [rad/s]",
        "",
        0.0,
        100.0,
        length=4,
    )
    setpoint_drop_windows_s: tuple[float, ...] = param(
        (0.0, 0.0),
        "incoming cmd_wrench lost in windows [start, end, ...] of simulated time; [0, 0] = none",
        "s",
        0.0,
        1e6,
        read_only=False,
    )
    seed: int = param(0, "seed of the odometry noise", "", 0, 2**31 - 1)


@dataclasses.dataclass(frozen=True)
class PlantSettings:
    """Parameters of the ``plant`` node and of every in-process plant (their ROS names have no prefix)."""

    clock_mode: str = param(
        "realtime",
        "clock mode: 'realtime' (integrate against the wall clock) or "
        "'lockstep' (publish /clock, step only once the planner answered)",
        choices=_CLOCK_MODE_CHOICES,
    )
    integration_step_s: float = param(0.005, "RK4 step of the integration", "s", 1e-5, 0.005)
    odom_rate_hz: float = param(
        100.0, "odometry rate = setpoint sampling rate (lockstep: step rate)", "Hz", 1.0, 1000.0
    )
    setpoint_hold_s: float = param(
        0.05,
        "a cmd_wrench is held at most this long (wall time since receipt and plant time since its stamp), "
        "then the failsafe flies",
        "s",
        1e-3,
        10.0,
        read_only=False,
    )
    failsafe_release_s: float = param(
        0.2,
        "the failsafe releases after this long of setpoints with no gap over setpoint_hold_s "
        "(lockstep: consecutive answered steps)",
        "s",
        0.0,
        60.0,
        read_only=False,
    )
    # Above every tilt a healthy flight of the thesis mission reaches (1.41-1.66 rad measured in
    # real time, between collocation nodes) and short of what a planner fed late over a slow link did to
    # the vehicle (1.70-3.10 rad): the autopilot's attitude failure detection.
    failsafe_tilt_rad: float = param(
        1.7,
        "the failsafe takes over at once when the vehicle tilts past this (body z from up), whatever "
        "the setpoints; it then releases only once upright (tilt <= 0.5 rad, body rates <= 0.5 rad/s) "
        "and on a steady stream",
        "rad",
        0.1,
        3.2,
        read_only=False,
    )
    failsafe_action: str = param(
        "hold", "what the failsafe does once the vehicle is at rest: hold the position or land",
        choices=("hold", "land"),
    )  # fmt: skip
    failsafe_land_speed_mps: float = param(0.5, "failsafe land: descent speed", "m/s", 0.05, 5.0)
    failsafe_land_altitude_m: float = param(
        0.0, "failsafe land: altitude of the ground in odom", "m", -1e4, 1e4
    )
    lockstep_timeout_s: float = param(
        5.0,
        "lockstep: wall time without the planner's answer after which "
        "the failsafe engages and the plant runs on in real time",
        "s",
        1e-2,
        600.0,
        read_only=False,
    )
    lockstep_resend_s: float = param(
        0.1,
        "lockstep: wall time after which an unanswered step's odometry and clock are sent again",
        "s",
        1e-3,
        10.0,
    )
    diagnostics_period_s: float = param(0.5, "wall time between plant diagnostics", "s", 1e-2, 60.0)
    initial_position_m: tuple[float, ...] = param(
        (0.0, 0.0, 0.0),
        "initial position x, y, z in odom, at rest (the thesis starts at the origin)",
        "m",
        length=3,
    )
    initial_yaw_rad: float = param(0.0, "initial yaw", "rad", -math.pi, math.pi)
    odom_topic: str = param("odom", "odometry output (nav_msgs/Odometry)")
    cmd_topic: str = param("cmd_wrench", "setpoint input (geometry_msgs/WrenchStamped)")
    target_topic: str = param("vhmpc/active_target", "active waypoint input, for the adversarial disturbance")
    disturbance_topic: str = param(
        "plant/disturbance", "debug output: w applied at the last step (std_msgs/Float64MultiArray)"
    )
    odom_frame: str = param("odom", "world frame (REP 105) of the odometry pose")
    base_frame: str = param("base_link", "body frame (REP 105): odometry child; cmd_wrench accepted in it")
    disturbance: DisturbanceSettings = section(DisturbanceSettings)
    faults: FaultSettings = section(FaultSettings)
    mismatch: MismatchSettings = section(MismatchSettings)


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
    """Everything the core, the nodes and the tools need, as loaded from one parameter file."""

    vehicle: VehicleParams
    limits: Limits
    mpc: MpcParams
    mission: Mission
    plant: PlantSettings = dataclasses.field(default_factory=PlantSettings)
    planner: PlannerSettings = dataclasses.field(default_factory=PlannerSettings)


# Where each section lives: its YAML block (the shared ``/**`` or a node's) and its ROS name prefix.
SECTIONS: dict[str, tuple[str, str]] = {
    "vehicle": ("/**", "vehicle."),
    "limits": ("/**", "limits."),
    "mpc": ("/**", "mpc."),
    "planner": ("planner", ""),
    "plant": ("plant", ""),
}


def section_types() -> dict[str, type]:
    """Return the settings dataclass of every section of :data:`SECTIONS`."""
    hints = typing.get_type_hints(Config)
    return {name: hints[name] for name in SECTIONS}


def all_declarations() -> Iterator[tuple[str, str, Declaration]]:
    """Yield (section, ROS parameter name, declaration) of every parameter, in table order."""
    for name, cls in section_types().items():
        prefix = SECTIONS[name][1]
        for d in declarations(cls):
            yield name, prefix + d.name, d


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


def _block(raw: dict[str, Any], key: str) -> dict[str, Any]:
    block = raw.get(key, {}) or {}
    return dict(block.get("ros__parameters", {}) or {})


def _where(name: str) -> str:
    """Return the prefix naming a section's parameters in messages (the ROS name, with the node)."""
    prefix = SECTIONS[name][1]
    return prefix if prefix else f"{name}: "


def validate(cfg: Config) -> None:
    """Raise ConfigError if a value is outside its declared range or the values do not fit together."""
    for name in SECTIONS:
        check_settings(getattr(cfg, name), _where(name))
    v, lim, mpc = cfg.vehicle, cfg.limits, cfg.mpc
    if not 0 <= lim.thrust_min_n < v.hover_thrust_n < lim.thrust_max_n:
        raise ConfigError("limits must satisfy 0 <= thrust_min_n < m g < thrust_max_n")
    if not mpc.phase_duration_min_s < mpc.phase_duration_max_s:
        raise ConfigError("need mpc.phase_duration_min_s < mpc.phase_duration_max_s")
    box_max = mpc.waypoint_tolerance_m / (2.0 * math.sqrt(3.0))
    if mpc.next_target_box_m > box_max:
        raise ConfigError(
            f"mpc.next_target_box_m = {mpc.next_target_box_m:g} m puts the box's corners past rho / 2: "
            f"at most waypoint_tolerance_m / (2 sqrt 3) = {box_max:.4g} m"
        )
    wps = cfg.mission.waypoints_m
    if wps.ndim != 2 or wps.shape[1] != 3 or not np.all(np.isfinite(wps)):
        raise ConfigError("mission.waypoints_m must be finite x,y,z triples")
    final = cfg.mission.final_position_m
    if final.shape != (3,) or not np.all(np.isfinite(final)) or not math.isfinite(cfg.mission.final_yaw_rad):
        raise ConfigError("mission.final_position_m and final_yaw_rad must be finite")


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a parameter file (ROS params format); None loads the default.

    A key the file leaves out keeps the declared default; an unknown key, a
    wrong type or a value out of range raises ConfigError.
    """
    path = Path(path) if path is not None else default_config_path()
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from exc
    if not isinstance(raw, dict):
        raise ConfigError(f"config {path} is not a mapping of node names")
    blocks = {key: _block(raw, key) for key in ("/**", "planner", "plant")}
    # A node section may override a shared block, as ROS would for that node.
    for key in ("vehicle", "limits", "mpc", "mission"):
        if key in blocks["planner"]:
            blocks["/**"].setdefault(key, {}).update(blocks["planner"].pop(key))
    sections: dict[str, Any] = {}
    for name, cls in section_types().items():
        block = SECTIONS[name][0]
        values = blocks[block].get(name, {}) if block == "/**" else blocks[block]
        sections[name] = settings_from_mapping(cls, values or {}, _where(name))
    mission_raw = dict(blocks["/**"].get("mission", {}) or {})
    try:
        wps = np.asarray(mission_raw.pop("waypoints_m", []), dtype=float).reshape(-1, 3)
        final = np.asarray(mission_raw.pop("final_position_m", [0, 0, 0]), dtype=float).reshape(3)
        yaw = float(mission_raw.pop("final_yaw_rad", 0.0))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"mission: {exc}") from exc
    if mission_raw:
        raise ConfigError(f"unknown parameters {sorted('mission.' + k for k in mission_raw)}")
    cfg = Config(mission=Mission(wps, final, yaw), **sections)
    validate(cfg)
    return cfg


def parameter_table() -> str:
    """Return every parameter as a Markdown table (docs/architecture.md holds this output)."""
    lines = [
        "| parameter | node | type | default | range or choices | unit | run time | description |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, full, d in all_declarations():
        node = {"vehicle": "planner, plant", "limits": "planner, plant", "mpc": "planner"}.get(name, name)
        if d.info.choices:
            accepted = " \\| ".join(d.info.choices)
        elif d.info.low is not None or d.info.high is not None:
            low = "-inf" if d.info.low is None else f"{d.info.low:g}"
            high = "inf" if d.info.high is None else f"{d.info.high:g}"
            accepted = f"[{low}, {high}]"
        else:
            accepted = ""
        default = list(d.default) if isinstance(d.default, tuple) else d.default
        kind = f"{d.info.length} floats" if d.kind is tuple else d.kind.__name__
        writable = "" if d.info.read_only else "writable"
        description = d.info.description.replace("|", "\\|")
        lines.append(
            f"| `{full}` | {node} | {kind} | `{default}` | {accepted} | {d.info.unit} | {writable} "
            f"| {description} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(parameter_table(), end="")
