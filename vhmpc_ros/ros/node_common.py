"""Node-layer helpers shared by the planner and plant nodes: parameter descriptors and clock modes.

Every ROS parameter of both nodes is declared here from the loaded default
config (``config/vhmpc.yaml``, or the installed ``share/vhmpc_ros/config`` copy),
with a :class:`ParamSpec` giving its description, range and whether it is
read-only. A ``--ros-args --params-file`` or ``-p`` override is applied by rclpy
when the parameter is declared; the values are then validated together by
:func:`vhmpc_ros.core.params.validate`.
"""

from __future__ import annotations

import dataclasses
import enum
import faulthandler
import math
import signal
import threading
from collections.abc import Callable, Mapping
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from vhmpc_ros.core.params import Config, ConfigError, validate


class ClockMode(enum.Enum):
    """How simulated time relates to wall time (DESIGN.md, clock modes)."""

    REALTIME = "realtime"  # the plant integrates against the wall clock
    LOCKSTEP = "lockstep"  # the plant publishes /clock and steps only once the planner has answered


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Descriptor of one parameter: what it is, its range, whether it may change at run time."""

    description: str
    low: float | None = None
    high: float | None = None
    read_only: bool = True
    choices: tuple[str, ...] = ()

    def descriptor(self, name: str, value: Any) -> ParameterDescriptor:
        """Return the ROS descriptor of parameter ``name`` whose default is ``value``."""
        desc = ParameterDescriptor(name=name, description=self.description, read_only=self.read_only)
        if self.low is not None and self.high is not None:
            if isinstance(value, bool):
                pass
            elif isinstance(value, int):
                desc.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
            elif isinstance(value, float):
                desc.floating_point_range = [
                    FloatingPointRange(from_value=float(self.low), to_value=float(self.high), step=0.0)
                ]
        if self.choices:
            desc.additional_constraints = "one of: " + ", ".join(self.choices)
        return desc


CLOCK_MODE_SPEC = ParamSpec(
    "clock mode: 'realtime' (integrate against the wall clock) or 'lockstep' (the plant publishes "
    "/clock and advances one step only after the planner answered it; run with use_sim_time:=true)",
    choices=tuple(m.value for m in ClockMode),
)

VEHICLE_SPECS = {
    "mass_kg": ParamSpec("vehicle mass m [kg]", 1e-3, 1e3),
    "inertia_xx_kgm2": ParamSpec("moment of inertia Ixx [kg m^2]", 1e-7, 1e2),
    "inertia_yy_kgm2": ParamSpec("moment of inertia Iyy [kg m^2]", 1e-7, 1e2),
    "inertia_zz_kgm2": ParamSpec("moment of inertia Izz [kg m^2]", 1e-7, 1e2),
    "gravity_mps2": ParamSpec("gravity g along world -z [m/s^2]", 0.1, 100.0),
}

LIMITS_SPECS = {
    "thrust_max_n": ParamSpec("largest collective thrust Fz [N]", 0.0, 1e4),
    "thrust_min_n": ParamSpec("smallest collective thrust Fz [N]", 0.0, 1e4),
    "torque_xy_max_nm": ParamSpec("bound on |tau_x| and |tau_y| [N m]", 1e-6, 1e2),
    "torque_z_max_nm": ParamSpec("bound on |tau_z| [N m]", 1e-6, 1e2),
    "tilt_max_rad": ParamSpec("bound on |roll| and |pitch| [rad]", 1e-3, 1.57),
}

MPC_SPECS = {
    "cycle_period_s": ParamSpec("MPC cycle delta t: one re-solve per period [s]", 1e-3, 10.0),
    "waypoint_tolerance_m": ParamSpec("waypoint tolerance rho: passage within this [m]", 1e-3, 100.0),
    "gamma": ParamSpec("weight gamma of ||u|| in the cost integral(1 + gamma ||u||) dt", 0.0, 1e3),
    "nodes_per_phase": ParamSpec("LGL polynomial degree N per phase (N+1 nodes)", 2, 60),
    "lookahead_phases": ParamSpec("phases (waypoints) planned ahead; 0 = all remaining", 0, 50),
    "horizon_mode": ParamSpec("'variable' (VH-MPC, free phase durations) or 'fixed' (fixed-horizon MPC)",
                              choices=("variable", "fixed")),
    "fixed_horizon_s": ParamSpec("prediction horizon of the fixed-horizon MPC [s]", 1e-2, 1e2),
    "phase_duration_min_s": ParamSpec("smallest phase duration [s]", 1e-4, 1e2),
    "phase_duration_max_s": ParamSpec("largest phase duration [s]", 1e-2, 1e4),
    "solve_budget_s": ParamSpec("wall-time budget of one warm solve [s]; 0 = none (forced in lockstep)",
                                0.0, 10.0),
    "plan_max_age_s": ParamSpec("a previous plan is reused after a failed solve while younger than this [s]",
                                0.0, 10.0),
    "tracking_feedback": ParamSpec("add LQR feedback toward the plan's x*(t) between solves"),
    "capture_speed_mps": ParamSpec("final state captured within rho and below this speed [m/s]", 0.0, 100.0),
    "capture_hold_s": ParamSpec("in-process runs keep flying this long after capture [s]", 0.0, 100.0),
    "torque_regularization": ParamSpec("weight of the convex torque regulariser in the running cost",
                                       0.0, 1e3),
}  # fmt: skip

PLANNER_SPECS = {
    "clock_mode": CLOCK_MODE_SPEC,
    "control_rate_hz": ParamSpec("rate of cmd_wrench in realtime mode (lockstep answers every odom) [Hz]",
                                 1.0, 1000.0),
    "odom_timeout_s": ParamSpec("odometry older than this is stale: no new plan, hover fallback [s]",
                                1e-3, 10.0, read_only=False),
    "latency_compensation": ParamSpec("solve from the state predicted over the expected solve latency "
                                      "(realtime mode)", read_only=False),
    "latency_window": ParamSpec("recent solves whose median is the expected solve latency", 1, 1000),
    "initial_latency_s": ParamSpec("expected solve latency before any solve was timed [s]", 0.0, 1.0),
    "path_samples_per_phase": ParamSpec("poses per phase in vhmpc/predicted_path", 2, 200),
    "odom_topic": ParamSpec("odometry input (nav_msgs/Odometry)"),
    "waypoints_topic": ParamSpec("waypoint list input (geometry_msgs/PoseArray)"),
    "cmd_topic": ParamSpec("setpoint output (geometry_msgs/WrenchStamped)"),
    "path_topic": ParamSpec("predicted path output (nav_msgs/Path)"),
    "target_topic": ParamSpec("active waypoint output (geometry_msgs/PointStamped)"),
}  # fmt: skip

PLANT_SPECS = {
    "clock_mode": CLOCK_MODE_SPEC,
    "integration_step_s": ParamSpec("RK4 step of the integration [s]", 1e-5, 0.005),
    "odom_rate_hz": ParamSpec("odometry rate, also the setpoint sampling rate (lockstep: step rate) [Hz]",
                              1.0, 1000.0),
    "setpoint_timeout_s": ParamSpec("realtime: cmd_wrench older than this engages the level-hover "
                                    "failsafe [s]", 1e-3, 10.0, read_only=False),
    "lockstep_timeout_s": ParamSpec("lockstep: wall time without the planner's answer after which the "
                                    "failsafe engages and the plant runs on in real time [s]",
                                    1e-2, 600.0, read_only=False),
    "lockstep_resend_s": ParamSpec("lockstep: wall time after which an unanswered step's odometry "
                                   "and clock are sent again [s]", 1e-3, 10.0),
    "diagnostics_period_s": ParamSpec("wall-time period of the plant's diagnostics [s]", 1e-2, 60.0),
    "initial_position_m": ParamSpec("initial position x, y, z in odom, at rest [m]"),
    "initial_yaw_rad": ParamSpec("initial yaw [rad]", -math.pi, math.pi),
    "odom_topic": ParamSpec("odometry output (nav_msgs/Odometry)"),
    "cmd_topic": ParamSpec("setpoint input (geometry_msgs/WrenchStamped)"),
    "target_topic": ParamSpec("active waypoint input, for the adversarial disturbance"),
    "disturbance_topic": ParamSpec("debug output: w applied at the last step (std_msgs/Float64MultiArray)"),
    "disturbance.bound": ParamSpec("W: ||w(t)||_2 <= W at every instant", 0.0, 1e3),
    "disturbance.profile": ParamSpec("disturbance profile",
                                     choices=("none", "constant", "random", "sinusoid", "gust",
                                              "adversarial")),
    "disturbance.components": ParamSpec("components w acts on: all 12, or the velocity derivatives",
                                        choices=("all", "translational")),
    "disturbance.seed": ParamSpec("seed of the disturbance's random generator", 0, 2**31 - 1),
    "disturbance.resample_period_s": ParamSpec("period of the random profile [s]", 1e-3, 1e3),
    "disturbance.frequency_hz": ParamSpec("frequency of the sinusoid profile [Hz]", 1e-4, 1e3),
    "disturbance.phase_rad": ParamSpec("phase of the sinusoid profile [rad]", -1e3, 1e3),
    "disturbance.rotating": ParamSpec("sinusoid profile: rotate a constant-magnitude vector"),
    "disturbance.gust_duration_s": ParamSpec("duration of one gust [s]", 1e-3, 1e3),
    "disturbance.mean_gap_s": ParamSpec("mean gap between gusts [s]", 1e-3, 1e4),
    "mismatch.mass_scale": ParamSpec("true mass / nominal mass", 0.1, 10.0),
    "mismatch.inertia_scale": ParamSpec("true inertia / nominal inertia", 0.1, 10.0),
    "mismatch.linear_drag_n_per_mps": ParamSpec("linear drag F_D = -c v [N s/m]", 0.0, 100.0),
    "mismatch.angular_drag_nm_per_radps": ParamSpec("angular drag tau_D = -c omega [N m s/rad]", 0.0, 100.0),
}  # fmt: skip


def flatten(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Return nested mappings as one level of dotted names (ROS parameter names)."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def unflatten(values: Mapping[str, Any]) -> dict[str, Any]:
    """Return dotted names as nested dicts (the inverse of :func:`flatten`)."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        *parents, leaf = name.split(".")
        block = out
        for part in parents:
            block = block.setdefault(part, {})
        block[leaf] = value
    return out


def _ros_value(value: Any) -> Any:
    """Return a YAML default as a value rclpy can declare (lists of numbers as float lists)."""
    if isinstance(value, (list, tuple)):
        return [float(v) for v in value]
    return value


def declare_specified(
    node: Node, prefix: str, defaults: Mapping[str, Any], specs: Mapping[str, ParamSpec]
) -> dict[str, Any]:
    """Declare ``prefix + name`` for every default, with its spec's descriptor; return the values.

    Raises
    ------
    ConfigError
        A default has no spec, an override has the wrong type or is out of range,
        or a string is not one of its choices.
    """
    values: dict[str, Any] = {}
    for name, default in flatten(defaults).items():
        spec = specs.get(name)
        if spec is None:
            raise ConfigError(f"parameter {prefix}{name} has no descriptor (add it to node_common)")
        full = f"{prefix}{name}"
        default = _ros_value(default)
        try:
            value = node.declare_parameter(full, default, spec.descriptor(full, default)).value
        except ParameterException as exc:
            raise ConfigError(f"parameter {full}: {exc}") from exc
        if spec.choices and value not in spec.choices:
            raise ConfigError(f"parameter {full} must be one of {list(spec.choices)}, got {value!r}")
        values[name] = value
    return values


def declare_model_parameters(node: Node, cfg: Config, with_mpc: bool) -> Config:
    """Declare the shared vehicle and limits blocks (and mpc) and return the config they make.

    Raises
    ------
    ConfigError
        On a bad override or a combination of values that fails validation.
    """
    blocks: list[tuple[str, Any, Mapping[str, ParamSpec]]] = [
        ("vehicle", cfg.vehicle, VEHICLE_SPECS),
        ("limits", cfg.limits, LIMITS_SPECS),
    ]
    if with_mpc:
        blocks.append(("mpc", cfg.mpc, MPC_SPECS))
    replaced = {}
    for block, current, specs in blocks:
        values = declare_specified(node, f"{block}.", dataclasses.asdict(current), specs)
        replaced[block] = dataclasses.replace(current, **values)
    cfg = dataclasses.replace(cfg, **replaced)
    validate(cfg)
    return cfg


def choice_guard(specs: Mapping[str, ParamSpec]) -> Callable[[list[Parameter]], SetParametersResult]:
    """Return an on-set-parameters callback refusing non-finite numbers and strings outside their choices."""

    def check(params: list[Parameter]) -> SetParametersResult:
        for param in params:
            spec = specs.get(param.name)
            if spec is not None and spec.choices and param.value not in spec.choices:
                return SetParametersResult(
                    successful=False, reason=f"{param.name} must be one of {list(spec.choices)}"
                )
            if isinstance(param.value, float) and not math.isfinite(param.value):
                return SetParametersResult(successful=False, reason=f"{param.name} must be finite")
        return SetParametersResult(successful=True)

    return check


def quiet_sigint() -> threading.Event:
    """Make SIGINT set a flag instead of raising KeyboardInterrupt; call before ``rclpy.init``.

    rclpy's own handler, installed by ``rclpy.init``, shuts the context down on
    SIGINT (the executor then raises ExternalShutdownException) and chains to the
    handler found before it. Python's default one raises KeyboardInterrupt at an
    arbitrary point, also inside rclpy's conversion of a message being taken,
    where it surfaces as a RuntimeError and turns a clean stop into a crash.
    """
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    return stop


def dump_stacks_on_sigterm() -> None:
    """On SIGTERM, print every thread's stack to stderr before rclpy's handler runs.

    SIGINT stops a healthy node; a SIGTERM only arrives when it did not (the test
    harness and ``vhmpc demo`` escalate), and the stacks then say where it hung.
    """
    faulthandler.register(signal.SIGTERM, all_threads=True, chain=True)


def run_node(
    name: str, build: Callable[[], Node], args: list[str] | None, shutdown_wait_s: float = 5.0
) -> int:
    """Spin the node ``build()`` makes until shutdown; return the process exit status.

    0 after SIGINT, 2 on bad parameters (ConfigError), 1 when the node set its
    ``crashed`` attribute. A node's ``close()``, if it has one, runs before it is
    destroyed, with the executor still there for a bounded wait.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    stop = quiet_sigint()
    rclpy.init(args=args)
    dump_stacks_on_sigterm()
    if stop.is_set():  # interrupted before rclpy's handler was in place
        rclpy.try_shutdown()
        return 0
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = build()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ConfigError as exc:
        rclpy.logging.get_logger(name).fatal(f"bad parameters: {exc}")
        return 2
    except Exception:
        if not stop.is_set():
            raise  # an error of its own, not one of a callback cut short by the shutdown
    finally:
        if node is not None and hasattr(node, "close"):
            node.close()
        executor.shutdown(timeout_sec=shutdown_wait_s)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 1 if getattr(node, "crashed", None) is not None else 0


def publish_if_up(node: Node, publisher: Any, msg: Any) -> bool:
    """Publish unless the node's context is shutting down; return whether it was published.

    On SIGINT rclpy shuts the context down from its own thread, possibly while a
    callback is about to publish; that publish fails, and must not end the
    process with an error in the middle of a clean stop.
    """
    if not node.context.ok():
        return False
    try:
        publisher.publish(msg)
    except Exception:  # noqa: BLE001 - re-raised unless the context went away meanwhile
        if node.context.ok():
            raise
        return False
    return True
