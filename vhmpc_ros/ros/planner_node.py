"""The ``planner`` node: pseudospectral VH-MPC waypoint guidance over ROS 2.

Subscribes to ``odom`` and ``waypoints``; publishes ``cmd_wrench`` (collective
thrust and body torques, frame ``base_link``, stamped with the time each
setpoint applies to), ``vhmpc/predicted_path``, ``vhmpc/active_target`` and
``diagnostics``. The numerics are :class:`vhmpc_ros.core.controller.VhMpc`; this
module is the ROS plumbing around it.

Realtime mode: a 100 Hz timer publishes ``VhMpc.command`` (the plan's u*(t) plus
LQR tracking) from the executor's thread, and the MPC cycle runs every ``delta t``
in a solver thread of its own (woken by a cycle timer), so the setpoint stream
never waits for the optimizer. rclpy's MultiThreadedExecutor with the solve in
its own callback group was tried first and measured to hold the 100 Hz timer
back for up to 2.5 s at a time, even with no solve running (README, Clock
modes); a single-threaded executor plus one solver thread showed no gap over
100 ms in the same test. The state measured at the start of a solve is
propagated over the expected solve time (the median of recent solves) with the
nominal model under the commands being applied meanwhile, and the solve plans
from that predicted state for the time its plan will take over.

Lockstep mode: the plant's ``/clock`` stands still until the planner answers
each odometry step, so the planner answers in the odometry callback: on a cycle
boundary it first solves (from the measured state, since no simulated time
passes during the solve), then publishes the setpoint for that step. Before the
first mission it does not answer at all, so simulated time starts with the
mission and every lockstep flight is reproducible.

Before any mission, and after a mission's final state was captured, it holds
hover: the level, motionless state where it is (respectively the final rest
state). The plant has no ground and falls without thrust, so publishing nothing
would hand the vehicle to the plant's failsafe instead.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseArray, WrenchStamped
from nav_msgs.msg import Odometry, Path
from rclpy.node import Node

from msg_adapters import (
    AdapterError,
    DiagnosticLevel,
    diagnostics_from_report,
    mission_from_pose_array,
    path_from_plan,
    seconds_from_time,
    state_from_odometry,
    time_from_seconds,
    wrench_from_control,
)
from vhmpc_ros.core.controller import CommandSource, CycleReport, Phase, VhMpc
from vhmpc_ros.core.feedback import TrackingFeedback
from vhmpc_ros.core.model import hover_input, rk4_step
from vhmpc_ros.core.params import NX, Config, Mission, load_config
from vhmpc_ros.ros import qos
from vhmpc_ros.ros.node_common import (
    ClockMode,
    declare_settings,
    publish_if_up,
    run_node,
)

MPC_STATUS = "planner: mpc"
WAYPOINTS_STATUS = "planner: waypoints"
PREDICTION_STEP_S = 0.01  # the latency prediction holds each command this long (the plant's 100 Hz)
STAMP_EPS_S = 1e-9
SHUTDOWN_WAIT_S = 5.0
SETPOINT_GAP_WARN_S = 0.1  # a longer gap between setpoints is logged


def predict_state(
    controller: VhMpc,
    hover_feedback: TrackingFeedback,
    x: np.ndarray,
    t_from_s: float,
    t_to_s: float,
    max_step_s: float = PREDICTION_STEP_S,
) -> np.ndarray:
    """Integrate the nominal model from x over [t_from, t_to] under the commands applied meanwhile.

    Mirrors ``VhMpc.command`` without its side effects: the plan's u*(t) plus the
    tracking feedback while a plan is flown, otherwise the hover LQR toward the
    hold state (or toward braking where the vehicle is). Each command is held for
    at most ``max_step_s`` and integrated with one RK4 step.

    Parameters
    ----------
    controller : VhMpc
        The controller whose commands apply until the new plan takes over.
    hover_feedback : TrackingFeedback
        Hover LQR of the nominal vehicle.
    x : (12,) array
        Measured state at ``t_from_s``.
    t_from_s, t_to_s : float
        Measurement time and the time the new plan will start [s].

    Returns
    -------
    (12,) array
        Predicted state at ``t_to_s``; ``x`` itself if the interval is empty or
        the prediction is not finite.
    """
    x = np.asarray(x, dtype=float)
    span = t_to_s - t_from_s
    if not (np.isfinite(span) and span > 0 and np.all(np.isfinite(x))):
        return x.copy()
    vehicle = controller.cfg.vehicle
    n = max(1, math.ceil(span / max_step_s - 1e-9))
    h = span / n
    plan = controller.plan
    tracking = (
        controller.phase is Phase.FLYING and plan is not None and controller.source is not CommandSource.HOVER
    )
    hold = controller.hold_state if controller.phase is not Phase.FLYING else None
    hover = hover_input(vehicle)
    xp, t = x.copy(), t_from_s
    for _ in range(n):
        if tracking:
            u_ff = plan.control_at(t)
            if controller.feedback is not None:
                u = controller.feedback.command(u_ff, plan.state_at(t), xp)
            else:
                u = controller.cfg.limits.clip_input(u_ff)
        else:
            ref = hold if hold is not None else brake_state(xp)
            u = hover_feedback.command(hover, ref, xp)
        xp = rk4_step(xp, u, h, vehicle)
        t += h
    return xp if np.all(np.isfinite(xp)) else x.copy()


def seconds_text(t_s: float) -> str:
    """Return a time [s] to the microsecond (9 significant digits would cut a ROS time to 10 s)."""
    return f"{t_s:.6f}" if math.isfinite(t_s) else "nan"


def brake_state(x: np.ndarray) -> np.ndarray:
    """Return the level, motionless state at x's position and heading."""
    ref = np.zeros(NX)
    ref[0:3] = x[0:3]
    ref[8] = x[8]
    return ref


@dataclasses.dataclass(frozen=True)
class Measurement:
    """The latest valid odometry: controller time [s] and state."""

    t_s: float
    x: np.ndarray


class PlannerNode(Node):
    """Guidance node: odometry and waypoints in, thrust and torque setpoints out."""

    def __init__(self) -> None:
        super().__init__("planner")
        base = load_config()
        cfg = declare_settings(self, base, ("vehicle", "limits", "mpc", "planner"))
        section = cfg.planner
        self.mode = ClockMode(section.clock_mode)
        if self.mode is ClockMode.LOCKSTEP:
            if cfg.mpc.solve_budget_s > 0:
                # A wall-time limit would make a lockstep flight depend on the machine's load.
                cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
                self.get_logger().info("lockstep: mpc.solve_budget_s set to 0 (no wall-time limit)")
            if not self.get_parameter("use_sim_time").value:
                self.get_logger().warn("lockstep without use_sim_time:=true: stamps follow /clock anyway")
        self.cfg: Config = cfg
        self.section = section
        self.hover_u = hover_input(cfg.vehicle)
        self.hover_feedback = TrackingFeedback(cfg.vehicle, cfg.limits)
        self.controller = VhMpc(cfg)  # no mission: holds hover where the vehicle is
        self._lock = threading.Lock()  # controller swaps and observations vs. the setpoint stream
        self._busy = threading.Lock()  # held by a running MPC cycle, so shutdown can wait for it
        self._closing = False
        self._observations: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._latest: Measurement | None = None
        self._odom_error: str | None = None
        self._odom_errors = 0
        self._pending: tuple[Mission, int] | None = None
        self.missions_received = 0
        self.missions_rejected = 0
        self.mission_id = 0
        self._mission_start_s = math.nan
        self._solve_times: collections.deque[float] = collections.deque(maxlen=section.latency_window)
        self._first_solve_times: collections.deque[float] = collections.deque(maxlen=section.latency_window)
        self.cycles = 0
        self.odom_fallbacks = 0
        self.deadline_misses = 0
        self._next_cycle_s = -math.inf
        self._last_answer: tuple[float, np.ndarray] | None = None
        self._announced_capture = False
        self._last_tick_wall_s: float | None = None
        self._tick_gap_max_s = 0.0  # longest gap between setpoints since the last report
        # Controller time is ROS time minus an epoch, keeping plan times small.
        self._epoch_s = 0.0 if self.mode is ClockMode.LOCKSTEP else self.get_clock().now().nanoseconds * 1e-9

        self.cmd_pub = self.create_publisher(WrenchStamped, section.cmd_topic, qos.CMD_WRENCH)
        self.path_pub = self.create_publisher(Path, section.path_topic, qos.PREDICTED_PATH)
        self.target_pub = self.create_publisher(PointStamped, section.target_topic, qos.PREDICTED_PATH)
        self.diag_pub = self.create_publisher(DiagnosticArray, "diagnostics", qos.DIAGNOSTICS)
        self.create_subscription(Odometry, section.odom_topic, self._on_odom, qos.ODOM)
        self.create_subscription(
            PoseArray, section.waypoints_topic, self._on_waypoints, qos.WAYPOINTS_SUBSCRIPTION
        )
        self._cycle_due = threading.Event()
        self._solver_thread: threading.Thread | None = None
        self.crashed: BaseException | None = None  # an unexpected error in the solver thread
        if self.mode is ClockMode.REALTIME:
            self.create_timer(1.0 / section.control_rate_hz, self._on_control_tick)
            self.create_timer(cfg.mpc.cycle_period_s, self._cycle_due.set)
            self._solver_thread = threading.Thread(target=self._solve_loop, name="vhmpc_solver", daemon=True)
            self._solver_thread.start()
        mpc = cfg.mpc
        self.get_logger().info(
            f"planner node up: {self.mode.value} clock, {mpc.horizon_mode} horizon, N={mpc.nodes_per_phase}, "
            f"dt={mpc.cycle_period_s:g} s, rho={mpc.waypoint_tolerance_m:g} m, gamma={mpc.gamma:g}; "
            f"waiting for waypoints on '{section.waypoints_topic}'"
        )

    # ---- time
    def _now_s(self) -> float:
        """Return the controller time now (ROS time minus the epoch)."""
        return self.get_clock().now().nanoseconds * 1e-9 - self._epoch_s

    def _ros_s(self, t_s: float) -> float:
        return t_s + self._epoch_s

    # ---- inputs
    def _on_odom(self, msg: Odometry) -> None:
        """Take one odometry sample (lockstep: and answer it)."""
        t_s = seconds_from_time(msg.header.stamp) - self._epoch_s
        previous = self._latest
        try:
            x = state_from_odometry(msg, yaw_reference_rad=None if previous is None else float(previous.x[8]))
        except AdapterError as exc:
            self._odom_errors += 1
            self._odom_error = str(exc)
            self.get_logger().error(f"odometry rejected: {exc}", throttle_duration_sec=1.0)
            if self.mode is ClockMode.LOCKSTEP:
                self._on_step(t_s, None)
            return
        self._odom_error = None
        if previous is None or t_s > previous.t_s + STAMP_EPS_S:  # not a repeat or out of order
            self._latest = Measurement(t_s, x)
            self._observations.append((t_s, x))
        if self.mode is ClockMode.LOCKSTEP:
            self._on_step(t_s, x)

    def _on_waypoints(self, msg: PoseArray) -> None:
        """Validate a waypoint list; a valid one replaces the mission at the next cycle."""
        self.missions_received += 1
        try:
            mission = mission_from_pose_array(msg)
        except AdapterError as exc:
            self.missions_rejected += 1
            flying = self.controller.phase is Phase.FLYING
            keep = f"mission {self.mission_id} keeps flying" if flying else "no mission change"
            reason = f"waypoint list rejected: {exc}; {keep}"
            self.get_logger().error(reason)
            values = {
                "missions_received": self.missions_received,
                "missions_rejected": self.missions_rejected,
                "mission_id": self.mission_id,
                "reason": str(exc),
            }
            stamp = self.get_clock().now()
            status = diagnostics_from_report(WAYPOINTS_STATUS, DiagnosticLevel.ERROR, reason, values, stamp)
            self._publish(self.diag_pub, status)
            return
        with self._lock:  # the solver thread takes the pending mission
            seq = self.mission_id + 1 if self._pending is None else self._pending[1] + 1
            self._pending = (mission, seq)
        n = mission.waypoints_m.reshape(-1, 3).shape[0]
        final = np.round(mission.final_position_m, 3).tolist()
        self.get_logger().info(f"mission {seq} received: {n} waypoints, final rest point {final} m")

    # ---- setpoints
    def _odom_problem(self, now_s: float) -> str | None:
        """Return why the latest odometry cannot be used (None if it can)."""
        if self._odom_error is not None:
            return f"odometry invalid ({self._odom_error})"
        if self._latest is None:
            return "no odometry yet"
        age = now_s - self._latest.t_s
        timeout = float(self.get_parameter("odom_timeout_s").value)
        if self.mode is ClockMode.REALTIME and age > timeout:
            return f"odometry stale ({age:.3f} s old, timeout {timeout:g} s)"
        return None

    def _command(self, t_s: float, x: np.ndarray | None) -> np.ndarray:
        """Return the setpoint for time t: the controller's, or level hover thrust without a state."""
        if x is None:
            return self.hover_u.copy()
        with self._lock:
            try:
                u = self.controller.command(t_s, x)
            except Exception as exc:  # noqa: BLE001 - a plan swapped mid-read must not kill the stream
                self.get_logger().warn(f"command fell back to hover: {exc!r}", throttle_duration_sec=1.0)
                u = self.hover_u.copy()
        return u if np.all(np.isfinite(u)) else self.hover_u.copy()

    def _publish_setpoint(self, t_s: float, u: np.ndarray) -> np.ndarray:
        """Publish u stamped with the time it applies to; never a non-finite number."""
        try:
            msg = wrench_from_control(u, time_from_seconds(self._ros_s(t_s)))
        except AdapterError as exc:
            self.get_logger().error(f"setpoint not finite, hover sent instead: {exc}")
            u = self.hover_u.copy()
            msg = wrench_from_control(u, time_from_seconds(self._ros_s(t_s)))
        self._publish(self.cmd_pub, msg)
        return u

    def _on_control_tick(self) -> None:
        """Realtime: publish the setpoint for now from the latest plan."""
        if self._closing or self._latest is None:
            return  # nothing to control before the first odometry
        wall = time.monotonic()
        if self._last_tick_wall_s is not None:
            gap = wall - self._last_tick_wall_s
            self._tick_gap_max_s = max(self._tick_gap_max_s, gap)
            if gap > SETPOINT_GAP_WARN_S:
                self.get_logger().warn(
                    f"setpoint stream stalled for {gap * 1e3:.0f} ms", throttle_duration_sec=1.0
                )
        self._last_tick_wall_s = wall
        now = self._now_s()
        x = None if self._odom_problem(now) else self._latest.x
        self._publish_setpoint(now, self._command(now, x))

    def _on_step(self, t_s: float, x: np.ndarray | None) -> None:
        """Lockstep: answer step t once (again if the plant re-sent it; never before a mission)."""
        if self._pending is None and self.mission_id == 0:
            return  # simulated time starts with the first mission
        if self._last_answer is not None:
            t_last, u_last = self._last_answer
            if abs(t_s - t_last) <= STAMP_EPS_S:
                self._publish_setpoint(t_last, u_last)  # the first answer may have been lost
                return
            if t_s < t_last:
                return
        due = self._pending is not None or t_s >= self._next_cycle_s - STAMP_EPS_S
        if due and x is not None:
            self._cycle(t_s)
        u = self._publish_setpoint(t_s, self._command(t_s, x))
        self._last_answer = (t_s, u)

    # ---- MPC cycle
    def _solve_loop(self) -> None:
        """Realtime: run an MPC cycle each time the cycle timer fires, off the executor's thread."""
        while not self._closing:
            if not self._cycle_due.wait(timeout=0.5):
                continue
            self._cycle_due.clear()
            try:
                self._cycle(self._now_s())
            except Exception as exc:  # noqa: BLE001 - a bug: stop the node (the plant's failsafe takes over)
                self.crashed = exc
                self.get_logger().fatal(f"MPC cycle failed, shutting down: {exc!r}")
                self.context.try_shutdown()
                return

    def _expected_latency_s(self, first: bool) -> float:
        times = self._first_solve_times if first else self._solve_times
        return float(np.median(times)) if times else float(self.section.initial_latency_s)

    def _plan_start(self, controller: VhMpc, now_s: float, first: bool) -> tuple[float, np.ndarray, float]:
        """Return (start time, initial state, compensated latency) of the next plan."""
        meas = self._latest
        if self.mode is ClockMode.LOCKSTEP or not self.get_parameter("latency_compensation").value:
            return meas.t_s, meas.x, 0.0
        t_start = max(now_s, meas.t_s) + self._expected_latency_s(first)
        if controller.plan is not None:  # plan start times never go back, even as the expectation drops
            t_start = max(t_start, controller.plan.t0_s)
        x0 = predict_state(controller, self.hover_feedback, meas.x, meas.t_s, t_start)
        return t_start, x0, t_start - meas.t_s

    def _drain(self, controller: VhMpc) -> None:
        """Feed the buffered odometry to the controller (passage is judged along the path)."""
        with self._lock:
            while self._observations:
                t_s, x = self._observations.popleft()
                controller.observe(t_s, x)

    def _cycle(self, now_s: float) -> None:
        if self._closing or not self._busy.acquire(blocking=False):
            return
        try:
            self._drain(self.controller)
            problem = self._odom_problem(now_s)
            report: CycleReport | None = None
            latency = 0.0
            if self._pending is not None and problem is None:
                report, latency = self._start_mission(now_s)
            elif self.controller.phase is Phase.FLYING and problem is None:
                t0, x0, latency = self._plan_start(self.controller, now_s, first=False)
                report = self.controller.cycle(t0, x0)
                self._record(report, first=False)
            elif self.controller.phase is Phase.FLYING:
                self.odom_fallbacks += 1
            self._next_cycle_s = now_s + self.cfg.mpc.cycle_period_s
            self._report(now_s, report, problem, latency)
        finally:
            self._busy.release()

    def _start_mission(self, now_s: float) -> tuple[CycleReport, float]:
        """Build the new mission's controller while the old one flies, solve once, then swap."""
        with self._lock:
            (mission, seq), self._pending = self._pending, None
        new = VhMpc(self.cfg, mission)
        start = time.perf_counter()
        new.reuse_solvers(self.controller)  # the NLPs of as many phases are built already
        new.prepare()
        build_s = time.perf_counter() - start
        self._drain(self.controller)
        now_s = max(now_s, self._now_s()) if self.mode is ClockMode.REALTIME else now_s
        t0, x0, latency = self._plan_start(self.controller, now_s, first=True)
        report = new.cycle(t0, x0)
        self._record(report, first=True)
        with self._lock:
            self._observations.clear()
            new.observe(self._latest.t_s, self._latest.x)
            self.controller = new
        self.mission_id = seq
        self._mission_start_s = self._ros_s(t0)
        self._announced_capture = False
        self.cycles = 1
        self.deadline_misses = int(report.solve_time_s > self.cfg.mpc.cycle_period_s)
        self.odom_fallbacks = 0
        p = np.round(x0[0:3], 2).tolist()
        self.get_logger().info(
            f"mission {seq} started from {p} m at t = {self._ros_s(t0):.3f} s "
            f"(NLPs ready in {build_s:.2f} s, first solve {report.solve_time_s * 1e3:.0f} ms, "
            f"T* = {report.horizon_s:.2f} s)"
        )
        return report, latency

    def _record(self, report: CycleReport, first: bool) -> None:
        if report.status is None:
            return
        (self._first_solve_times if first else self._solve_times).append(report.solve_time_s)
        if not first:
            self.cycles += 1
            self.deadline_misses += int(report.solve_time_s > self.cfg.mpc.cycle_period_s)

    # ---- reporting
    def _report(
        self, now_s: float, report: CycleReport | None, problem: str | None, latency_s: float
    ) -> None:
        """Publish the predicted path, the active target and the cycle's diagnostics."""
        ctrl = self.controller
        stamp = time_from_seconds(max(self._ros_s(now_s), 0.0))
        if report is not None and report.source is CommandSource.SOLVED and ctrl.plan is not None:
            plan = ctrl.plan
            times, states, _ = plan.sample(int(self.section.path_samples_per_phase))
            try:
                path = path_from_plan(times - plan.t0_s, states, time_from_seconds(self._ros_s(plan.t0_s)))
                self._publish(self.path_pub, path)
            except AdapterError as exc:
                self.get_logger().error(f"predicted path not published: {exc}")
        target = ctrl.active_target
        if target is not None:
            point = PointStamped()
            point.header.stamp = stamp
            point.header.frame_id = "odom"
            point.point.x, point.point.y, point.point.z = (float(v) for v in target)
            self._publish(self.target_pub, point)
        if ctrl.done and not self._announced_capture:
            self._announced_capture = True
            self.get_logger().info(f"mission {self.mission_id} complete: final state captured, holding hover")
        level, message = self._level(ctrl, report, problem)
        flying = ctrl.phase is Phase.FLYING
        values = {
            "mission_id": self.mission_id,
            "phase": ctrl.phase.value,
            "cycle": self.cycles,
            "time_s": seconds_text(self._ros_s(report.time_s if report is not None else now_s)),
            "status": report.status.value if report is not None and report.status is not None else "none",
            "source": (report.source if report is not None else ctrl.source).value,
            "solve_ms": report.solve_time_s * 1e3 if report is not None else math.nan,
            "iterations": report.iterations if report is not None else 0,
            "cost_J": report.cost if report is not None else math.nan,
            "horizon_T_s": report.horizon_s if report is not None else math.nan,
            "active_waypoint": ctrl.active,
            "n_targets": ctrl.n_targets,
            "n_phases": report.n_phases if report is not None else 0,
            "fallback": bool(report.fallback) if report is not None else problem is not None and flying,
            "cold": bool(report.cold) if report is not None else False,
            "fallbacks": ctrl.fallbacks,
            "solver_failures": ctrl.solver_failures,
            "odom_fallbacks": self.odom_fallbacks,
            "deadline_misses": self.deadline_misses,
            "latency_compensation_ms": latency_s * 1e3,
            "expected_latency_ms": self._expected_latency_s(first=False) * 1e3,
            "mission_start_s": seconds_text(self._mission_start_s),
            "capture_time_s": seconds_text(self._ros_s(ctrl.capture_time_s) if ctrl.done else math.nan),
            "missions_rejected": self.missions_rejected,
            "odom_errors": self._odom_errors,
            "clock_mode": self.mode.value,
            "solve_budget_ms": self.cfg.mpc.solve_budget_s * 1e3,  # effective: 0 in lockstep
            "setpoint_gap_max_ms": self._tick_gap_max_s * 1e3,
        }
        self._tick_gap_max_s = 0.0
        self._publish(self.diag_pub, diagnostics_from_report(MPC_STATUS, level, message, values, stamp))

    def _level(self, ctrl: VhMpc, report: CycleReport | None, problem: str | None) -> tuple[int, str]:
        if ctrl.phase is Phase.IDLE:
            waiting = "mission pending" if self._pending is not None else "waiting for waypoints"
            return DiagnosticLevel.OK, f"idle: holding hover, {waiting}"
        if ctrl.phase is Phase.CAPTURED:
            return DiagnosticLevel.OK, f"mission {self.mission_id} complete: holding the final state"
        if problem is not None:
            return DiagnosticLevel.ERROR, f"{problem}: no new plan, hover fallback"
        if report is None:
            return DiagnosticLevel.WARN, "no cycle"
        if report.source is CommandSource.SOLVED:
            return DiagnosticLevel.OK, f"solved ({report.status.value})"
        if report.source is CommandSource.PREVIOUS_PLAN:
            return DiagnosticLevel.WARN, report.message
        return DiagnosticLevel.ERROR, report.message

    def _publish(self, publisher: Any, msg: Any) -> None:
        """Publish unless the node is closing or its context shutting down."""
        if not self._closing:
            publish_if_up(self, publisher, msg)

    def close(self) -> None:
        """Stop publishing and wait (bounded) for a running MPC cycle before the node is destroyed."""
        self._closing = True
        self._cycle_due.set()
        if self._solver_thread is not None:
            self._solver_thread.join(timeout=SHUTDOWN_WAIT_S)
        if self._busy.acquire(timeout=SHUTDOWN_WAIT_S):
            self._busy.release()


def main(args: list[str] | None = None) -> int:
    """Run the planner node until shutdown (SIGINT exits cleanly with code 0)."""
    return run_node("planner", PlannerNode, args, shutdown_wait_s=SHUTDOWN_WAIT_S)


if __name__ == "__main__":
    raise SystemExit(main())
