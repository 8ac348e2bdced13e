"""The ``plant`` node: the simulated quadrotor of thesis eq. 4.3 over ROS 2.

Subscribes to ``cmd_wrench`` (collective thrust and body torques), integrates
:class:`sim_plant.plant.Plant` with the configured bounded disturbance at a
fixed step (``1 / odom_rate_hz``, the setpoint held over each step) and
publishes ``odom`` (REP 105), the disturbance applied (``plant/disturbance``)
and ``diagnostics``.

Clock modes (parameter ``clock_mode``):

- ``realtime``: a wall-clock timer steps the plant so that simulated time keeps
  up with the wall clock; odometry is stamped with ROS time. A setpoint waits until
  its stamp (the time it applies, which a planner behind a slow link sends ahead)
  falls in the current step, then the newest such one is held
  for at most ``setpoint_hold_s`` (plant time since the newest stamp, and wall time
  since it arrived beyond how far ahead it was stamped); after that, or before the
  first one, the failsafe flies from the next integration step on.
- ``lockstep``: the plant publishes ``/clock`` and the odometry of step k, then
  waits for a ``cmd_wrench`` stamped at or after t_k before integrating step k.
  Simulated time therefore stands still while the planner computes, whatever the
  machine's load. An unanswered step is re-sent every ``lockstep_resend_s`` (odom
  is best effort); after ``lockstep_timeout_s`` of wall time without an answer
  the planner counts as lost: the failsafe engages (simulated time stood still
  meanwhile, so the last setpoint was held for no simulated time at all) and the
  plant runs on in real time until answers come back. Before the first answer
  ever, the plant only waits. While an injected fault loses the odometry or the
  setpoints of the current step, the plant does not wait for an answer: it steps
  on (one step per tick), and the setpoint hold and the failsafe act in
  simulated time.

The failsafe is an autopilot's (:mod:`sim_plant.failsafe`): from whatever state
it engages in, it kills the body rates and levels the vehicle within the torque
limits, arrests the velocity, then holds the position it came to rest at
(``failsafe_action: hold``) or lands (``land``), using the plant's true state
and parameters as an autopilot uses its estimator. It releases only after
``failsafe_release_s`` of an unbroken stream of setpoints (no gap longer than
``setpoint_hold_s``; in lockstep, that many consecutive answered steps).
It also takes over, whatever the setpoints, when the vehicle tilts past
``failsafe_tilt_rad`` (an autopilot's attitude failure detection: a planner
whose feedback comes too late, over a slow link or starved of CPU, had swung it
over); that engagement ends only once the vehicle is upright and still again,
and the stream has been steady for ``failsafe_release_s`` since.

Fault injection (``faults.*``, all off by default, :mod:`sim_plant.faults`):
odometry lost in windows of simulated time, delayed (realtime only), with
Gaussian noise; incoming setpoints lost in windows.
"""

from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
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
from sim_plant.failsafe import AttitudeGuard, Failsafe, GuardStep, tilt_rad
from sim_plant.faults import OdometryFaults, SetpointFaults, windows_from_flat
from sim_plant.plant import InputStatus, NonFiniteStateError, plant_from_config
from vhmpc_ros.core.delay import SetpointSchedule
from vhmpc_ros.core.params import NX, ConfigError, load_config
from vhmpc_ros.ros import qos
from vhmpc_ros.ros.exit_guard import bound_exit
from vhmpc_ros.ros.names import DIAGNOSTICS_TOPIC, status_name
from vhmpc_ros.ros.node_common import (
    ClockMode,
    declare_settings,
    publish_if_up,
    run_node,
)

DIAGNOSTIC_NAME = "plant: simulation"
ODOM_WINDOWS = "faults.odom_drop_windows_s"
SETPOINT_WINDOWS = "faults.setpoint_drop_windows_s"
MAX_CATCH_UP_STEPS = 25  # a late timer integrates at most this many steps at once (0.25 s)
STAMP_EPS_S = 1e-9
SCHEDULE_AHEAD_S = 1.0  # realtime: a setpoint stamped further ahead than this is refused


class PlantNode(Node):
    """Simulated quadrotor: thrust and torque setpoints in, odometry out."""

    def __init__(self) -> None:
        super().__init__("plant")
        base = load_config()
        self.cfg = declare_settings(self, base, ("vehicle", "limits", "plant"))
        self.add_on_set_parameters_callback(self._on_fault_windows)
        section = self.cfg.plant
        faults = section.faults
        self.mode = ClockMode(section.clock_mode)
        self.step_s = 1.0 / section.odom_rate_hz
        x0 = np.zeros(NX)
        x0[0:3] = section.initial_position_m  # three finite numbers: checked by declare_settings
        x0[8] = section.initial_yaw_rad
        self.plant = plant_from_config(self.cfg, x0=x0)
        try:
            self.failsafe = Failsafe(
                self.plant.vehicle,
                self.cfg.limits,
                section.failsafe_action,
                land_speed_mps=section.failsafe_land_speed_mps,
                land_altitude_m=section.failsafe_land_altitude_m,
            )
            self.odom_faults = OdometryFaults(
                windows_from_flat(faults.odom_drop_windows_s, ODOM_WINDOWS),
                faults.odom_delay_s,
                faults.odom_noise_std,
                faults.seed,
            )
            self.setpoint_faults = SetpointFaults(
                windows_from_flat(faults.setpoint_drop_windows_s, SETPOINT_WINDOWS)
            )
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        if self.mode is ClockMode.LOCKSTEP and self.odom_faults.delay_s > 0:
            raise ConfigError(
                "faults.odom_delay_s needs clock_mode realtime (lockstep waits for each answer)"
            )

        self.failsafe_active = False
        self.failsafe_engagements = 0
        self.failsafe_releases = 0
        self.setpoint_losses = 0  # engagements after setpoints had arrived (not the wait for the first)
        self.failsafe_reason = ""
        self.guard = AttitudeGuard()  # engaged by it, the failsafe hands back only once upright
        self.dropped_setpoints = 0
        self._target: np.ndarray | None = None
        self._setpoint_wall_s: float | None = None  # receipt of the last valid setpoint
        self._setpoint_stamp_s = -np.inf  # the newest stamp received
        self._setpoint_ahead_s = 0.0  # how far ahead of the plant's time the last one was stamped
        # Realtime: setpoints wait here for their stamp; the one applied last.
        self.schedule = SetpointSchedule(max_ahead_s=SCHEDULE_AHEAD_S)
        self._applied_stamp_s = -np.inf
        # Realtime: first setpoint of the current unbroken stream (None: none since the last stale step).
        self._stream_start_wall_s: float | None = None
        self._answered_steps = 0  # lockstep: consecutive steps answered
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
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, qos.DIAGNOSTICS)
        self.diagnostic_name = status_name(self.get_namespace(), DIAGNOSTIC_NAME)
        self.clock_pub = (
            self.create_publisher(ClockMsg, "/clock", qos.CLOCK) if self.mode is ClockMode.LOCKSTEP else None
        )
        lockstep = self.mode is ClockMode.LOCKSTEP
        cmd_qos = qos.cmd_wrench(lockstep)
        self.create_subscription(WrenchStamped, section.cmd_topic, self._on_setpoint, cmd_qos)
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
            f"setpoint hold {section.setpoint_hold_s:g} s, failsafe {section.failsafe_action}"
            + (f", odometry faults {self.odom_faults.describe()}" if self.odom_faults.active else "")
            + (
                f", setpoint drops {list(self.setpoint_faults.drop_windows)}"
                if self.setpoint_faults.active
                else ""
            )
        )

    def _on_fault_windows(self, params: list[Parameter]) -> SetParametersResult:
        """Take new drop windows at run time (e.g. relative to a mission that has started)."""
        updates = {}
        for param in params:
            if param.name in (ODOM_WINDOWS, SETPOINT_WINDOWS):
                try:
                    updates[param.name] = windows_from_flat(param.value, param.name)
                except (TypeError, ValueError) as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        if ODOM_WINDOWS in updates:
            self.odom_faults.drop_windows = updates[ODOM_WINDOWS]
        if SETPOINT_WINDOWS in updates:
            self.setpoint_faults = SetpointFaults(updates[SETPOINT_WINDOWS])
        for name, windows in updates.items():
            self.get_logger().info(
                f"{name} set to {list(windows)} (plant time now {self.plant.time_s:.2f} s)"
            )
        return SetParametersResult(successful=True)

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
            u = control_from_wrench(msg, frame_ids=(self.cfg.plant.base_frame, ""))
        except AdapterError as exc:
            self._reject(str(exc))
            return
        if self.setpoint_faults.dropped(self.plant.time_s):
            self.dropped_setpoints += 1
            return
        stamp_s = seconds_from_time(msg.header.stamp)
        if self.mode is ClockMode.LOCKSTEP:
            # The answer for the current step (the previous one too while free running).
            slack = self.step_s if self._free_running else 0.0
            if stamp_s < self.plant.time_s - slack - STAMP_EPS_S:
                self.late_setpoints += 1
                return
        if self.mode is ClockMode.REALTIME:
            # Held until its stamp is due (a setpoint sent ahead of a slow link waits for its time).
            if not self.schedule.push(stamp_s, u, self._stamp_s()):
                ahead_s = stamp_s - self._stamp_s()
                self._reject(f"stamped {ahead_s:.3f} s ahead (at most {SCHEDULE_AHEAD_S:g} s)")
                return
        elif not self._hold_setpoint(u):
            return
        now = time.monotonic()
        hold = self._param("setpoint_hold_s")
        stale = self._setpoint_wall_s is None or now - self._setpoint_wall_s - self._setpoint_ahead_s > hold
        if stale or self._stream_start_wall_s is None:
            self._stream_start_wall_s = now
        self._setpoint_wall_s = now
        self._setpoint_stamp_s = max(stamp_s, self._setpoint_stamp_s)
        # Sent ahead, it covers the wall time until its stamp too (a slow link's stream).
        self._setpoint_ahead_s = min(max(stamp_s - self._stamp_s(), 0.0), SCHEDULE_AHEAD_S)
        if self.mode is ClockMode.LOCKSTEP:
            self._answered_once = True
            self._answered_steps += 1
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
        x = self.plant.state
        p = np.round(x[0:3], 2).tolist()
        if active:
            self.failsafe_engagements += 1
            self.setpoint_losses += int(self._setpoint_wall_s is not None)
            self.failsafe.reset(self.plant.time_s)
            text = (
                f"failsafe engaged: {reason}; recovering from {p} m, "
                f"{np.linalg.norm(x[3:6]):.2f} m/s, tilt {np.degrees(tilt_rad(x)):.0f} deg, "
                f"then {self.failsafe.action.value}"
            )
            if self._setpoint_wall_s is None:
                self.get_logger().info(text)  # waiting for the first setpoint
            else:
                self.get_logger().error(text)  # rclpy wants one severity per call site
        else:
            self.failsafe_releases += 1
            self.get_logger().info(f"failsafe released at {p} m: {reason}")
        self._publish_diagnostics()

    def _release_s(self) -> float:
        return self._param("failsafe_release_s")

    def _update_attitude_guard(self) -> None:
        """Take over when the vehicle tilts past failsafe_tilt_rad; end that hold once upright again."""
        x = self.plant.state
        guard_rad = self._param("failsafe_tilt_rad")
        step = self.guard.update(x, guard_rad)
        if step in (GuardStep.PAST, GuardStep.RELEASED):
            self._answered_steps = 0  # the steady stream that releases starts after the trip
            self._stream_start_wall_s = None
        if step is GuardStep.PAST:
            self._set_failsafe(
                True, f"tilt {np.degrees(tilt_rad(x)):.0f} deg past the attitude guard "
                f"({np.degrees(guard_rad):.0f} deg)"
            )  # fmt: skip

    def _update_failsafe(self) -> None:
        """Engage when the setpoint is older than the hold time or the vehicle tilts past the guard.

        Release after a steady stream (and, after a guard engagement, once upright again).
        """
        self._update_attitude_guard()
        if self.guard.holding:
            return
        hold = self._param("setpoint_hold_s")
        if self.mode is ClockMode.LOCKSTEP:
            if not self._answered_once:
                return
            age = self.plant.time_s - self._setpoint_stamp_s
            if age > hold + STAMP_EPS_S:
                self._answered_steps = 0
                self._set_failsafe(True, f"setpoint older than {hold:g} s (simulated time)")
            elif self.failsafe_active and self._answered_steps * self.step_s >= self._release_s():
                self._set_failsafe(False, f"{self._answered_steps} steps answered in a row")
            return
        now = time.monotonic()
        if not self._setpoint_fresh(now):
            # The stream counts as steady again only from the next setpoint on: a step can be stale by
            # plant time (a late plant catching up) while the wall-time gap between arrivals is not.
            self._stream_start_wall_s = None
            why = "no setpoint yet" if self._setpoint_wall_s is None else "setpoint older than"
            self._set_failsafe(True, f"{why} {hold:g} s" if self._setpoint_wall_s else why)
        elif self.failsafe_active and self._stream_start_wall_s is not None:
            steady_s = now - self._stream_start_wall_s
            if steady_s >= self._release_s():
                self._set_failsafe(False, f"setpoints steady for {steady_s:.2f} s")

    # ---- stepping
    def _apply_due(self) -> None:
        """Realtime: hold the newest setpoint stamped at or before the end of this step."""
        due = self.schedule.due(self._stamp_s() + self.step_s - STAMP_EPS_S)
        if due is not None and due[0] != self._applied_stamp_s:
            self._applied_stamp_s = due[0]
            self._hold_setpoint(due[1])

    def _advance(self) -> None:
        """Integrate one step with the held setpoint or, when engaged, the failsafe's input."""
        if self.mode is ClockMode.REALTIME:
            self._apply_due()
        self._update_failsafe()
        if self.failsafe_active:
            self.plant.set_input(self.failsafe.command(self.plant.state, self.plant.time_s))
        try:
            self.plant.advance(None, self.step_s, target=self._target)
        except NonFiniteStateError as exc:
            if not self._diverged:
                self.get_logger().error(f"integration diverged, state frozen: {exc}")
                self._diverged = True
        self._steps += 1

    def _publish_odometry(self) -> None:
        for t_s, x in self.odom_faults.measure(self.plant.time_s, self.plant.state):
            stamp = time_from_seconds(self._epoch_s + t_s)
            msg = odometry_from_state(x, stamp, self.cfg.plant.odom_frame, self.cfg.plant.base_frame)
            publish_if_up(self, self.odom_pub, msg)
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
        hold = self._param("setpoint_hold_s")
        wall_age_s = now_s - self._setpoint_wall_s - self._setpoint_ahead_s
        return wall_age_s <= hold and (self._stamp_s() - self._setpoint_stamp_s) <= hold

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
        for _ in range(due):
            self._advance()
        self._publish_odometry()

    def _lockstep_tick(self) -> None:
        """Resend an unanswered step; after the lockstep timeout, run on in real time with the failsafe."""
        now = time.monotonic()
        if self._free_running:
            due = int((now - self._wall_start_s) / self.step_s) - self._steps
            for _ in range(min(max(due, 0), MAX_CATCH_UP_STEPS)):
                self._advance()
                self._publish_step()
            return
        t = self.plant.time_s
        if self._answered_once and (self.odom_faults.dropping(t) or self.setpoint_faults.dropped(t)):
            # This step's odometry or its answer is lost by injection: no answer to wait for.
            self._answered_steps = 0
            self._advance()
            self._publish_step()
            return
        waited = now - self._wait_start_s
        if self._answered_once and waited > self._param("lockstep_timeout_s"):
            self._answered_steps = 0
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
        if self._diverged:  # the root cause stays first, whatever follows from it
            level, message = DiagnosticLevel.ERROR, "integration diverged"
            if self.failsafe_active:
                message += f"; failsafe {self.failsafe.phase.value}: {self.failsafe_reason}"
        elif self.failsafe_active:
            level = DiagnosticLevel.WARN if self._setpoint_wall_s is None else DiagnosticLevel.ERROR
            message = f"failsafe {self.failsafe.phase.value}: {self.failsafe_reason}"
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
            "failsafe_releases": self.failsafe_releases,
            "attitude_guard_trips": self.guard.trips,
            "failsafe_phase": self.failsafe.phase.value if self.failsafe_active else "",
            "failsafe_action": self.failsafe.action.value,
            "dropped_setpoints": self.dropped_setpoints,
            "dropped_odometry": self.odom_faults.dropped,
            "setpoint_losses": self.setpoint_losses,
            "setpoints_received": self.setpoints_received,
            "rejected_setpoints": self.rejected_setpoints,
            "saturated_setpoints": self.saturated_setpoints,
            "late_setpoints": self.late_setpoints,
            "setpoints_after_stamp": self.schedule.late,
            "setpoints_superseded": self.schedule.superseded,
            "setpoints_waiting": self.schedule.waiting,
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
            diagnostics_from_report(self.diagnostic_name, level, message, values, self._stamp_s()),
        )


def main(args: list[str] | None = None) -> int:
    """Run the plant node until shutdown (SIGINT exits cleanly with code 0)."""
    return run_node("plant", PlantNode, args)


def entry() -> int:
    """Console-script entry: ``main()``, then an exit bounded by :func:`bound_exit` (finalization)."""
    return bound_exit(main())


if __name__ == "__main__":
    raise SystemExit(entry())
