"""The ``plant`` node: the simulated quadrotor of thesis eq. 4.3 over ROS 2.

Subscribes to ``cmd_wrench`` (collective thrust and body torques), integrates
:class:`sim_plant.plant.Plant` with the configured bounded disturbance at a
fixed step (``1 / odom_rate_hz``, the setpoint held over each step) and
publishes ``odom`` (REP 105), the disturbance applied (``plant/disturbance``)
and ``diagnostics``.

Clock modes (parameter ``clock_mode``):

- ``realtime``: a wall-clock timer steps the plant so that simulated time keeps
  up with the wall clock; odometry is stamped with ROS time. A setpoint older
  than ``setpoint_timeout_s`` (or none yet) engages the level-hover failsafe.
- ``lockstep``: the plant publishes ``/clock`` and the odometry of step k, then
  waits for a ``cmd_wrench`` stamped at or after t_k before integrating step k.
  Simulated time therefore stands still while the planner computes, whatever the
  machine's load. An unanswered step is re-sent every ``lockstep_resend_s`` (odom
  is best effort); after ``lockstep_timeout_s`` of wall time without an answer
  the planner counts as lost: the failsafe engages and the plant runs on in real
  time until an answer for the current step arrives again. Before the first
  answer ever, the plant only waits.

The failsafe is a level hover: LQR on the hover linearisation toward the level,
motionless state at the position and heading where it engaged (the plant knows
its true state and parameters, as an autopilot's own position hold would).
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from msg_adapters import (
    AdapterError,
    DiagnosticLevel,
    control_from_wrench,
    diagnostics_from_report,
    odometry_from_state,
    seconds_from_time,
    time_from_seconds,
)
from sim_plant.plant import InputStatus, NonFiniteStateError, plant_from_config
from vhmpc_ros.core.feedback import TrackingFeedback
from vhmpc_ros.core.model import hover_input
from vhmpc_ros.core.params import NX, load_config
from vhmpc_ros.ros import qos
from vhmpc_ros.ros.node_common import (
    ClockMode,
    declare_settings,
    publish_if_up,
    run_node,
)

DIAGNOSTIC_NAME = "plant: simulation"
MAX_CATCH_UP_STEPS = 25  # a late timer integrates at most this many steps at once (0.25 s)
STAMP_EPS_S = 1e-9


class PlantNode(Node):
    """Simulated quadrotor: thrust and torque setpoints in, odometry out."""

    def __init__(self) -> None:
        super().__init__("plant")
        base = load_config()
        self.cfg = declare_settings(self, base, ("vehicle", "limits", "plant"))
        section = self.cfg.plant
        self.mode = ClockMode(section.clock_mode)
        self.step_s = 1.0 / section.odom_rate_hz
        x0 = np.zeros(NX)
        x0[0:3] = section.initial_position_m  # three finite numbers: checked by declare_settings
        x0[8] = section.initial_yaw_rad
        self.plant = plant_from_config(self.cfg, x0=x0)
        self.failsafe = TrackingFeedback(self.plant.vehicle, self.cfg.limits)
        self.hover_u = hover_input(self.plant.vehicle)

        self.failsafe_active = False
        self.failsafe_engagements = 0
        self.setpoint_losses = 0  # engagements after setpoints had arrived (not the wait for the first)
        self.failsafe_reason = ""
        self._hold = self.plant.state
        self._target: np.ndarray | None = None
        self._setpoint_wall_s: float | None = None  # receipt of the last valid setpoint
        self._setpoint_stamp_s = -np.inf
        self.setpoints_received = 0
        self.rejected_setpoints = 0
        self.saturated_setpoints = 0
        self.late_setpoints = 0
        self.resends = 0
        self.skipped_s = 0.0
        self._diverged = False
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._wall_start_s = time.monotonic()
        self._steps = 0
        # Realtime stamps follow ROS time; lockstep stamps are the simulated time itself.
        self._epoch_s = self.get_clock().now().nanoseconds * 1e-9 if self.mode is ClockMode.REALTIME else 0.0
        # Lockstep bookkeeping.
        self._answered_once = False
        self._free_running = False
        self._wait_start_s = time.monotonic()
        self._last_send_s = -np.inf

        self.odom_pub = self.create_publisher(Odometry, section.odom_topic, qos.ODOM)
        self.disturbance_pub = self.create_publisher(
            Float64MultiArray, section.disturbance_topic, qos.DIAGNOSTICS
        )
        self.diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", qos.DIAGNOSTICS)
        self.clock_pub = (
            self.create_publisher(ClockMsg, "/clock", qos.CLOCK) if self.mode is ClockMode.LOCKSTEP else None
        )
        self.create_subscription(WrenchStamped, section.cmd_topic, self._on_setpoint, qos.CMD_WRENCH)
        self.create_subscription(PointStamped, section.target_topic, self._on_target, qos.PREDICTED_PATH)
        tick = self._realtime_tick if self.mode is ClockMode.REALTIME else self._lockstep_tick
        self.create_timer(self.step_s, tick, clock=self._wall)
        self.create_timer(section.diagnostics_period_s, self._publish_diagnostics, clock=self._wall)
        if self.mode is ClockMode.LOCKSTEP:
            self._publish_step()
        dist = self.cfg.plant.disturbance
        self.get_logger().info(
            f"plant node up: {self.mode.value} clock, step {self.step_s * 1e3:.1f} ms, "
            f"disturbance {dist.profile} W={dist.bound:g} ({dist.components}), "
            f"setpoint timeout {section.setpoint_timeout_s:g} s"
        )

    # ---- time
    def _stamp_s(self) -> float:
        return self._epoch_s + self.plant.time_s

    def _param(self, name: str) -> float:
        return float(self.get_parameter(name).value)

    # ---- inputs
    def _on_target(self, msg: PointStamped) -> None:
        """Take the planner's active waypoint (used by the adversarial disturbance)."""
        p = np.array([msg.point.x, msg.point.y, msg.point.z])
        self._target = p if np.all(np.isfinite(p)) else None

    def _on_setpoint(self, msg: WrenchStamped) -> None:
        """Validate a setpoint: reject non-finite ones, saturate out-of-range ones, hold it."""
        try:
            u = control_from_wrench(msg)
        except AdapterError as exc:
            self._reject(str(exc))
            return
        stamp_s = seconds_from_time(msg.header.stamp)
        if self.mode is ClockMode.LOCKSTEP:
            # The answer for the current step (the previous one too while free running).
            slack = self.step_s if self._free_running else 0.0
            if stamp_s < self.plant.time_s - slack - STAMP_EPS_S:
                self.late_setpoints += 1
                return
        if not self._hold_setpoint(u):
            return
        self._setpoint_wall_s = time.monotonic()
        self._setpoint_stamp_s = stamp_s
        if self.failsafe_active:
            self._set_failsafe(False, "setpoints are back")
        if self.mode is ClockMode.LOCKSTEP:
            self._answered_once = True
            self._free_running = False
            self._advance()
            self._publish_step()

    def _hold_setpoint(self, u: np.ndarray) -> bool:
        status = self.plant.set_input(u)
        self.setpoints_received += 1
        if status is InputStatus.REJECTED:
            self._reject(f"plant refused {u.tolist()}")
            return False
        if status is InputStatus.SATURATED:
            self.saturated_setpoints += 1
            self.get_logger().warn(
                f"setpoint {np.round(u, 4).tolist()} outside the input limits: saturated "
                f"({self.saturated_setpoints} so far)",
                throttle_duration_sec=1.0,
            )
        return True

    def _reject(self, reason: str) -> None:
        self.rejected_setpoints += 1
        self.get_logger().error(
            f"setpoint rejected, previous input held: {reason} ({self.rejected_setpoints} so far)",
            throttle_duration_sec=1.0,
        )
        if self.rejected_setpoints == 1:
            self._publish_diagnostics()

    # ---- failsafe
    def _set_failsafe(self, active: bool, reason: str) -> None:
        if active == self.failsafe_active:
            return
        self.failsafe_active = active
        self.failsafe_reason = reason if active else ""
        if active:
            self.failsafe_engagements += 1
            self.setpoint_losses += int(self._setpoint_wall_s is not None)
            x = self.plant.state
            self._hold = np.zeros(NX)
            self._hold[0:3] = x[0:3]
            self._hold[8] = x[8]
            p = np.round(x[0:3], 2).tolist()
            text = f"failsafe engaged: {reason}; level hover at {p} m"
            if self._setpoint_wall_s is None:
                self.get_logger().info(text)  # waiting for the first setpoint
            else:
                self.get_logger().error(text)  # rclpy wants one severity per call site
        else:
            self.get_logger().info(f"failsafe released: {reason}")
        self._publish_diagnostics()

    def _apply_failsafe(self) -> None:
        if self.failsafe_active:
            self.plant.set_input(self.failsafe.command(self.hover_u, self._hold, self.plant.state))

    # ---- stepping
    def _advance(self) -> None:
        """Integrate one step with the held input."""
        try:
            self.plant.advance(None, self.step_s, target=self._target)
        except NonFiniteStateError as exc:
            if not self._diverged:
                self.get_logger().error(f"integration diverged, state frozen: {exc}")
                self._diverged = True
        self._steps += 1

    def _publish_odometry(self) -> None:
        stamp = time_from_seconds(self._stamp_s())
        publish_if_up(self, self.odom_pub, odometry_from_state(self.plant.state, stamp))
        w = Float64MultiArray()
        w.layout.dim = [MultiArrayDimension(label="w", size=NX, stride=NX)]
        w.data = [float(v) for v in self.plant.last_disturbance]
        publish_if_up(self, self.disturbance_pub, w)

    def _publish_step(self) -> None:
        """Lockstep: publish /clock and the odometry of the current step, then wait for its answer."""
        publish_if_up(self, self.clock_pub, ClockMsg(clock=time_from_seconds(self.plant.time_s)))
        self._publish_odometry()
        now = time.monotonic()
        self._wait_start_s = now
        self._last_send_s = now

    def _setpoint_fresh(self, now_s: float) -> bool:
        if self._setpoint_wall_s is None:
            return False
        timeout = self._param("setpoint_timeout_s")
        return (now_s - self._setpoint_wall_s) <= timeout and (
            self._stamp_s() - self._setpoint_stamp_s
        ) <= timeout

    def _realtime_tick(self) -> None:
        """Step the plant up to the wall clock; failsafe when the setpoint is stale."""
        now = time.monotonic()
        due = int((now - self._wall_start_s) / self.step_s) - self._steps
        if due > MAX_CATCH_UP_STEPS:
            late = (due - MAX_CATCH_UP_STEPS) * self.step_s
            # Simulated time pauses for the skipped span; stamps stay on the wall clock.
            self._wall_start_s += late
            self._epoch_s += late
            self.skipped_s += late
            self.get_logger().warn(
                f"plant fell {late:.3f} s behind real time; skipped", throttle_duration_sec=5.0
            )
            due = MAX_CATCH_UP_STEPS
        if due <= 0:
            return
        if not self._setpoint_fresh(now):
            why = "no setpoint yet" if self._setpoint_wall_s is None else "setpoint timeout"
            self._set_failsafe(True, f"{why} ({self._param('setpoint_timeout_s'):g} s)")
        for _ in range(due):
            self._apply_failsafe()
            self._advance()
        self._publish_odometry()

    def _lockstep_tick(self) -> None:
        """Resend an unanswered step; after the lockstep timeout, run on in real time with the failsafe."""
        now = time.monotonic()
        if self._free_running:
            due = int((now - self._wall_start_s) / self.step_s) - self._steps
            for _ in range(min(max(due, 0), MAX_CATCH_UP_STEPS)):
                self._apply_failsafe()
                self._advance()
                self._publish_step()
            return
        waited = now - self._wait_start_s
        if self._answered_once and waited > self._param("lockstep_timeout_s"):
            self._set_failsafe(True, f"no answer for step t = {self.plant.time_s:.2f} s in {waited:.2f} s")
            self._free_running = True
            self._wall_start_s = now - self._steps * self.step_s
        elif now - self._last_send_s > self._param("lockstep_resend_s"):
            self.resends += 1
            publish_if_up(self, self.clock_pub, ClockMsg(clock=time_from_seconds(self.plant.time_s)))
            self._publish_odometry()
            self._last_send_s = now

    # ---- reporting
    def _publish_diagnostics(self) -> None:
        """Publish the plant's state of health."""
        if self.failsafe_active:
            level = DiagnosticLevel.WARN if self._setpoint_wall_s is None else DiagnosticLevel.ERROR
            message = f"failsafe level hover: {self.failsafe_reason}"
        elif self._diverged:
            level, message = DiagnosticLevel.ERROR, "integration diverged"
        elif self.rejected_setpoints or self.saturated_setpoints:
            level, message = DiagnosticLevel.WARN, "setpoints rejected or saturated"
        else:
            level, message = DiagnosticLevel.OK, "following setpoints"
        age = np.inf if self._setpoint_wall_s is None else time.monotonic() - self._setpoint_wall_s
        dist = self.cfg.plant.disturbance
        values = {
            "clock_mode": self.mode.value,
            "sim_time_s": self.plant.time_s,
            "failsafe_active": self.failsafe_active,
            "failsafe_engagements": self.failsafe_engagements,
            "setpoint_losses": self.setpoint_losses,
            "setpoints_received": self.setpoints_received,
            "rejected_setpoints": self.rejected_setpoints,
            "saturated_setpoints": self.saturated_setpoints,
            "late_setpoints": self.late_setpoints,
            "setpoint_age_s": age,
            "max_disturbance_norm": self.plant.max_disturbance_norm,
            "disturbance_profile": dist.profile,
            "disturbance_bound": dist.bound,
            "resends": self.resends,
            "skipped_s": self.skipped_s,
        }
        publish_if_up(
            self,
            self.diag_pub,
            diagnostics_from_report(DIAGNOSTIC_NAME, level, message, values, self._stamp_s()),
        )


def main(args: list[str] | None = None) -> int:
    """Run the plant node until shutdown (SIGINT exits cleanly with code 0)."""
    return run_node("plant", PlantNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
