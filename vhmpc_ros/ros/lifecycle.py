"""The planner as a managed (lifecycle) node: what each transition does to the runtime and the vehicle.

With ``autostart: false`` the ``planner`` starts *unconfigured* and is driven
through the standard ROS 2 node lifecycle (``lifecycle_msgs/srv/ChangeState`` on
``~/change_state``, ``ros2 lifecycle set /planner configure``):

- **unconfigured**: parameters declared, odometry taken, every mission refused
  with a reason (``planner: waypoints``), no NLP built, nothing commanded.
- **configure**: builds, warm and cold, every NLP a mission of any length can
  need (:meth:`PlannerRuntime.prepare_all`), so no mission builds one later
  (``mission_nlps_built`` 0 in the diagnostics), then accepts missions.
- **inactive**: missions accepted (one published now starts at ``activate``),
  nothing commanded: there is no ``cmd_wrench`` publisher on the graph at all, so
  another planner sees no second commander.
- **activate**: creates the ``cmd_wrench`` publisher and starts the setpoint
  stream; a mission that was flying is replanned from where the vehicle is now
  (braking in place until that plan).
- **deactivate**: stops commanding at once and removes the publisher, keeping
  the mission. The vehicle's own failsafe takes over, as it does when the planner
  dies or odometry goes stale (``sim_plant.failsafe``: levels the vehicle, arrests
  the velocity, holds where it came to rest). The planner does not brake first:
  a transition runs in the executor's thread, so braking inside it would stop
  the setpoint stream it brakes with; a stream that simply ends is the one
  hand-over every autopilot already handles.
- **cleanup**: drops the missions and every NLP (:meth:`PlannerRuntime.release`);
  back to unconfigured.
- **shutdown**: releases as cleanup does, then the process exits with status 0.

With ``autostart: true`` (the default) the node configures and activates itself
at start, as the plain node always did: NLPs are built when a mission needs them.
Every transition logs a line and publishes a ``planner: lifecycle`` status on
``/diagnostics``.
"""

from __future__ import annotations

import functools
import time
import traceback
from collections.abc import Callable
from typing import Any, Protocol

from rclpy.lifecycle import LifecycleState, ManagedEntity, TransitionCallbackReturn

from vhmpc_ros.core.runtime import Level, PlannerRuntime, Status

LIFECYCLE_STATUS = "planner: lifecycle"
UNCONFIGURED_REASON = "the planner is unconfigured: configure it first (ros2 lifecycle set <node> configure)"
EXIT_DELAY_S = 0.2  # after shutdown, time for the ChangeState answer to leave before the process exits


class ManagedPlanner(Protocol):
    """What the lifecycle needs of the planner node."""

    runtime: PlannerRuntime

    def get_logger(self) -> Any: ...  # noqa: D102
    def open_command_stream(self) -> None: ...  # noqa: D102
    def close_command_stream(self) -> None: ...  # noqa: D102
    def publish_status(self, name: str, status: Status) -> None: ...  # noqa: D102
    def exit_soon(self, delay_s: float) -> None: ...  # noqa: D102


def _guarded(step: Callable[..., TransitionCallbackReturn]) -> Callable[..., TransitionCallbackReturn]:
    """Make a transition that raises fail with its traceback logged (rclpy would swallow it)."""

    @functools.wraps(step)
    def run(self: PlannerLifecycle, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return step(self, state)
        except Exception as exc:  # noqa: BLE001 - a failed transition is an answer, not a crash
            text = "".join(traceback.format_exception(exc)).rstrip()
            self.node.get_logger().error(f"lifecycle: {step.__name__} failed: {exc!r}\n{text}")
            self._report(Level.ERROR, f"{step.__name__} failed: {exc!r}", state.label)
            return TransitionCallbackReturn.FAILURE

    return run


class PlannerLifecycle(ManagedEntity):
    """The planner's transitions, added to its lifecycle node as a managed entity.

    Parameters
    ----------
    node : ManagedPlanner
        The planner node (its runtime, command stream, status publisher).
    prepare_all : bool
        Build every NLP at ``configure`` (a managed start); False: per mission (autostart).
    """

    def __init__(self, node: ManagedPlanner, prepare_all: bool) -> None:
        self.node = node
        self.prepare_all = prepare_all
        self.nlps_prepared = 0
        self.prepare_s = 0.0
        node.runtime.suspend()
        node.runtime.close_door(UNCONFIGURED_REASON)

    @property
    def runtime(self) -> PlannerRuntime:
        """Return the planner's runtime."""
        return self.node.runtime

    def _done(self, state: str, message: str) -> TransitionCallbackReturn:
        """Log and report a transition that succeeded, ending in ``state``."""
        self.node.get_logger().info(f"lifecycle: {message}")
        self._report(Level.OK, message, state)
        return TransitionCallbackReturn.SUCCESS

    def _report(self, level: Level, message: str, state: str) -> None:
        values = {"state": state, "nlps_prepared": self.nlps_prepared, "prepare_s": self.prepare_s}
        self.node.publish_status(LIFECYCLE_STATUS, Status(level, message, values))

    def _stop_commanding(self) -> str:
        """Suspend the runtime and remove the command publisher; return what the runtime said."""
        answer = self.runtime.suspend()
        self.node.close_command_stream()
        return answer.message

    @_guarded
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Build every NLP (managed start) and accept missions; nothing is commanded yet."""
        if self.prepare_all:
            self.nlps_prepared, self.prepare_s = self.runtime.prepare_all()
            built = f"{self.nlps_prepared} NLPs built in {self.prepare_s:.2f} s (every window of any mission)"
        else:
            built = "NLPs built per mission (autostart)"
        self.runtime.close_door(None)
        message = f"configured: {built}; missions accepted, not commanding until activate"
        return self._done("inactive", message)

    @_guarded
    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Create the command publisher and start the setpoint stream."""
        self.node.open_command_stream()
        return self._done("active", f"active: {self.runtime.wake().message}")

    @_guarded
    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop commanding at once (the vehicle's failsafe takes over) and remove the publisher."""
        said = self._stop_commanding()
        return self._done("inactive", f"inactive: {said}; the vehicle's failsafe holds it, activate replans")

    @_guarded
    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the missions and the NLPs; refuse missions until configured again."""
        return self._done("unconfigured", f"unconfigured: {self._release()}")

    @_guarded
    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop commanding, release everything, and let the process exit."""
        self._stop_commanding()
        answer = self._done("finalized", f"finalized: {self._release()}; exiting")
        self.node.exit_soon(EXIT_DELAY_S)
        return answer

    def _release(self) -> str:
        self.runtime.close_door(UNCONFIGURED_REASON)
        start = time.perf_counter()
        answer = self.runtime.release()
        self.nlps_prepared, self.prepare_s = 0, 0.0
        return f"{answer.message} ({time.perf_counter() - start:.2f} s)"


def start_automatically(node: Any) -> None:
    """Configure and activate a lifecycle node now (``autostart``); raise if a transition fails."""
    for name, trigger in (("configure", node.trigger_configure), ("activate", node.trigger_activate)):
        if trigger() != TransitionCallbackReturn.SUCCESS:
            raise RuntimeError(f"autostart: {name} failed (the log says why)")


__all__ = ["LIFECYCLE_STATUS", "UNCONFIGURED_REASON", "PlannerLifecycle", "start_automatically"]
