"""Node-layer helpers shared by the planner and plant nodes: parameter declaration, clock modes, running.

Every ROS parameter of both nodes is declared by :func:`declare_settings` from
the one table in :mod:`vhmpc_ros.core.params` (each field of a settings
dataclass: type, default, range or choices, unit, description, read-only),
with the default loaded from ``config/vhmpc.yaml`` (or the installed
``share/vhmpc_ros/config`` copy). A ``--ros-args --params-file`` or ``-p``
override is applied by rclpy when the parameter is declared; the values are
then validated together by :func:`vhmpc_ros.core.params.validate`.
"""

from __future__ import annotations

import dataclasses
import enum
import faulthandler
import math
import signal
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter

from vhmpc_ros.core.params import (
    SECTIONS,
    Config,
    ConfigError,
    Declaration,
    declarations,
    settings_from_mapping,
    validate,
    value_at,
)
from vhmpc_ros.ros.exit_guard import ExitGuard


class ClockMode(enum.Enum):
    """How simulated time relates to wall time (the ``clock_mode`` parameter of both nodes)."""

    REALTIME = "realtime"  # the plant integrates against the wall clock
    LOCKSTEP = "lockstep"  # the plant publishes /clock and steps only once the planner has answered


def descriptor(name: str, declaration: Declaration) -> ParameterDescriptor:
    """Return the ROS descriptor of parameter ``name``: description with unit, range, read-only."""
    info = declaration.info
    desc = ParameterDescriptor(name=name, description=info.text(), read_only=info.read_only)
    if info.low is not None and info.high is not None:
        if declaration.kind is int:
            desc.integer_range = [IntegerRange(from_value=int(info.low), to_value=int(info.high), step=1)]
        elif declaration.kind is float:
            desc.floating_point_range = [
                FloatingPointRange(from_value=float(info.low), to_value=float(info.high), step=0.0)
            ]
    if info.choices:
        desc.additional_constraints = "one of: " + ", ".join(info.choices)
    return desc


def unflatten(values: Mapping[str, Any]) -> dict[str, Any]:
    """Return dotted names as nested dicts (``disturbance.bound`` -> {"disturbance": {"bound": ..}})."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        *parents, leaf = name.split(".")
        block = out
        for part in parents:
            block = block.setdefault(part, {})
        block[leaf] = value
    return out


def _ros_value(value: Any) -> Any:
    """Return a default as a value rclpy can declare (a tuple of numbers as a list of floats)."""
    if isinstance(value, (list, tuple)):
        return [float(v) for v in value]
    return value


def declare_settings(node: Node, cfg: Config, sections: Iterable[str]) -> Config:
    """Declare every parameter of the named sections of ``cfg``; return the config they make.

    Each parameter gets its descriptor from the table in
    :mod:`vhmpc_ros.core.params` and its default from ``cfg``; overrides given
    with ``--params-file`` or ``-p`` are applied by rclpy at declaration. A
    callback installed on the node refuses, at run time, a value outside the
    table's range or choices.

    Parameters
    ----------
    node : Node
    cfg : Config
        The loaded defaults (``load_config()``).
    sections : names of :data:`vhmpc_ros.core.params.SECTIONS`
        e.g. ("vehicle", "limits", "mpc", "planner").

    Raises
    ------
    ConfigError
        On an override of the wrong type, out of range, not one of its choices,
        or a combination of values that fails validation.
    """
    replaced: dict[str, Any] = {}
    guarded: dict[str, Declaration] = {}
    for section in sections:
        current = getattr(cfg, section)
        prefix = SECTIONS[section][1]
        values: dict[str, Any] = {}
        for d in declarations(type(current)):
            full = prefix + d.name
            default = _ros_value(value_at(current, d.name))
            try:
                values[d.name] = node.declare_parameter(full, default, descriptor(full, d)).value
            except ParameterException as exc:
                raise ConfigError(f"parameter {full}: {exc}") from exc
            guarded[full] = d
        replaced[section] = settings_from_mapping(type(current), unflatten(values), prefix)
    cfg = dataclasses.replace(cfg, **replaced)
    validate(cfg)
    node.add_on_set_parameters_callback(parameter_guard(guarded))
    return cfg


def parameter_guard(
    table: Mapping[str, Declaration],
) -> Callable[[list[Parameter]], SetParametersResult]:
    """Return an on-set-parameters callback refusing values outside their declared range or choices."""

    def check(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            d = table.get(p.name)
            try:
                if d is not None:
                    d.info.check(p.name, p.value)
                elif isinstance(p.value, float) and not math.isfinite(p.value):
                    raise ConfigError(f"{p.name} must be finite")
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    return check


# Longest single wait of run_node's executor: the latest a signal is seen after it arrived.
SPIN_POLL_S = 0.1
# Time the middleware teardown gets beyond the executor's shutdown wait before the process exits anyway.
TEARDOWN_MARGIN_S = 2.0


class StopFlag:
    """A flag that a signal handler sets by plain assignment.

    A handler that takes a lock (``threading.Event.set`` does) can deadlock: a
    second signal runs the handler again inside the first, which still holds the
    lock. Assigning an attribute takes none, so any number of signals in quick
    succession is safe.
    """

    def __init__(self) -> None:
        self.raised = False

    def set(self) -> None:
        """Raise the flag (safe inside a signal handler)."""
        self.raised = True

    def is_set(self) -> bool:
        """Return True once the flag was raised."""
        return self.raised


def stop_on_signals() -> StopFlag:
    """Make SIGINT and SIGTERM raise a flag; call before ``rclpy.init``, which must not install its own.

    The flag is polled by :func:`run_node` between bounded waits. rclpy's own handler
    (``rclpy.init`` with the default options) shuts the context down from a helper
    thread and wakes the executor through a guard condition, so a stop depends on
    that thread and that wake-up (a test process under it once ignored SIGINT for 20 s
    and SIGTERM for 5 s; 60 start-and-interrupt cycles did not reproduce it). Here the
    main thread alone shuts down, after its loop saw the flag. Python's default SIGINT handler
    raises KeyboardInterrupt at an arbitrary point, also inside rclpy's conversion
    of a message being taken, where it surfaces as a RuntimeError and turns a clean
    stop into a crash. This handler only assigns an attribute.
    """
    stop = StopFlag()

    def handler(signum: int, frame: object) -> None:
        stop.raised = True  # no lock, no call that could take one

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def dump_stacks_on_sigterm() -> None:
    """On SIGTERM, print every thread's stack to stderr, then run the flag handler.

    SIGINT stops a healthy node; the test harness and ``vhmpc demo`` escalate to
    SIGTERM only when it did not, and the stacks then say where it hung. Call after
    :func:`stop_on_signals` so that the dump chains to its handler.
    """
    faulthandler.register(signal.SIGTERM, all_threads=True, chain=True)


def run_node(
    name: str, build: Callable[[], Node], args: list[str] | None, shutdown_wait_s: float = 5.0
) -> int:
    """Spin the node ``build()`` makes until SIGINT, SIGTERM or its shutdown; return the exit status.

    0 after a signal or a shutdown, 2 on bad parameters (ConfigError), 1 when the
    node set its ``crashed`` attribute or raised. The executor waits at most
    ``SPIN_POLL_S`` at a time and the loop looks at the signal flag between waits,
    so a stop never depends on a wake-up reaching the wait. A node's ``close()``, if
    it has one, runs before it is destroyed, with the context still up and the
    executor still there for a bounded wait. The middleware teardown after it is
    bounded by an :class:`ExitGuard`: if it has not finished ``shutdown_wait_s +
    TEARDOWN_MARGIN_S`` later, every thread's stack goes to stderr and the process
    exits with the status it would have returned.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = stop_on_signals()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    dump_stacks_on_sigterm()
    node = None
    status = 1  # until the loop ends without an error of the node's own
    executor = SingleThreadedExecutor()
    try:
        if not stop.is_set():  # else interrupted before the node was built
            node = build()
            executor.add_node(node)
            while not stop.is_set() and node.context.ok():
                executor.spin_once(timeout_sec=SPIN_POLL_S)
        status = 0
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 0
    except ConfigError as exc:
        rclpy.logging.get_logger(name).fatal(f"bad parameters: {exc}")
        status = 2
    except Exception:
        if node is None or (node.context.ok() and not stop.is_set()):
            raise  # an error of its own, not one of a callback cut short by a stop
        status = 0
    finally:
        if node is not None and hasattr(node, "close"):
            node.close()
        if getattr(node, "crashed", None) is not None:
            status = 1
        guard = ExitGuard(shutdown_wait_s + TEARDOWN_MARGIN_S, status)
        executor.shutdown(timeout_sec=shutdown_wait_s)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        guard.cancel()
    return status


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
