"""The ``planner`` node: pseudospectral VH-MPC waypoint guidance over ROS 2.

Subscribes to ``odom`` and ``waypoints``; publishes ``cmd_wrench`` (collective
thrust and body torques, frame ``base_frame``, stamped with the time each
setpoint applies to), ``vhmpc/predicted_path``, ``vhmpc/active_target`` and
``/diagnostics`` (absolute, the namespace in the status names). Every other
topic is relative, so the node works under a namespace
(``--ros-args -r __ns:=/uav1 -p odom_frame:=uav1/odom -p base_frame:=uav1/base_link``).
Everything the planner decides is in
:class:`vhmpc_ros.core.runtime.PlannerRuntime` (threads, locking, missions,
latency compensation, odometry freshness, lockstep answers, diagnostics
values); this module only wires ROS to it: parameters, QoS, publishers,
subscriptions, timers and message conversion.

Realtime mode: a 100 Hz timer publishes ``PlannerRuntime.setpoint`` from the
executor's thread, and the MPC cycle runs every ``delta t`` in the runtime's
solver thread (woken by a cycle timer), so the setpoint stream never waits for
the optimizer. rclpy's MultiThreadedExecutor with the solve in its own callback
group was tried first and measured to hold the 100 Hz timer back for up to
2.5 s at a time, even with no solve running; a single-threaded executor plus one
solver thread showed no gap over 100 ms in the same test.

Lockstep mode: the plant's ``/clock`` stands still until the planner answers
each odometry step, so the planner answers in the odometry callback
(``PlannerRuntime.answer_step``). Before the first mission it does not answer at
all, so simulated time starts with the mission and every lockstep flight is
reproducible.

With no usable odometry (none yet, stale, invalid) the planner publishes no
setpoint, so the vehicle's autopilot failsafe takes over; docs/runtime.md lists
what every fault does.

The node is a lifecycle node (:mod:`vhmpc_ros.ros.lifecycle`): with ``autostart``
(the default) it configures and activates itself at start; with
``autostart:=false`` it waits unconfigured for ``configure`` and ``activate``.
The ``cmd_wrench`` publisher exists only while it is active.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, PoseArray, WrenchStamped
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleNode
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters import (
    AdapterError,
    diagnostics_from_report,
    mission_from_pose_array,
    path_from_plan,
    seconds_from_time,
    state_from_odometry,
    time_from_seconds,
    wrench_from_control,
)
from msg_adapters.markers import MissionScene, Trail, deletions, markers_from_scene, scene_knots
from msg_adapters.waypoints import final_orientation_norm
from vhmpc_ros.core.controller import Phase
from vhmpc_ros.core.params import Config, load_config
from vhmpc_ros.core.runtime import CycleOutput, PlannerRuntime, RuntimeSettings, Status, Verdict
from vhmpc_ros.ros import qos
from vhmpc_ros.ros.exit_guard import bound_exit
from vhmpc_ros.ros.lifecycle import PlannerLifecycle, start_automatically
from vhmpc_ros.ros.names import DIAGNOSTICS_TOPIC, status_name
from vhmpc_ros.ros.node_common import ClockMode, declare_settings, publish_if_up, run_node

MPC_STATUS = "planner: mpc"
MARKERS_TOPIC = "vhmpc/markers"
TRAIL_SPACING_M = 0.2  # the flown trail in the markers keeps a point every 20 cm ...
TRAIL_POINTS = 500  # ... the latest 100 m of it
MARKERS_PERIOD_S = 0.5  # markers are re-sent this often, and at once when a target changes state
WAYPOINTS_STATUS = "planner: waypoints"
SHUTDOWN_WAIT_S = 5.0
CONFLICT_CHECK_PERIOD_S = 0.5  # wall time between looks at the graph for a second commander
GRAPH_SETTLE_S = 2.0  # no setpoint before discovery (0.3-2 s) could show another commander
QUATERNION_NORM_TOLERANCE = 1e-3  # a final orientation further from unit norm is normalised with a warning
RUNTIME_PARAMETERS = (
    "odom_timeout_s",
    "link_delay_max_s",
    "latency_compensation",
    "command_ahead_s",
    "plan_late_s",
    "command_stall_s",
    "command_resume_s",
)  # settable while running


class PlannerNode(LifecycleNode):
    """Guidance node: odometry and waypoints in, thrust and torque setpoints out."""

    def __init__(self) -> None:
        super().__init__("planner")
        base = load_config()
        cfg = declare_settings(self, base, ("vehicle", "limits", "mpc", "planner"))
        section = cfg.planner
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self.mode = ClockMode(section.clock_mode)
        lockstep = self.mode is ClockMode.LOCKSTEP
        if lockstep:
            if cfg.mpc.solve_budget_s > 0:
                # A wall-time limit would make a lockstep flight depend on the machine's load.
                cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
                self.get_logger().info("lockstep: mpc.solve_budget_s set to 0 (no wall-time limit)")
            if not self.get_parameter("use_sim_time").value:
                self.get_logger().warn("lockstep without use_sim_time:=true: stamps follow /clock anyway")
        self.cfg: Config = cfg
        self.section = section
        # Controller time is ROS time minus an epoch, keeping plan times small.
        self._epoch_s = 0.0 if lockstep else self.get_clock().now().nanoseconds * 1e-9
        self.runtime = PlannerRuntime(
            cfg,
            dataclasses.replace(RuntimeSettings.from_planner(section, lockstep=lockstep), await_graph=True),
            clock=self._now_s,
            publish=self._publish_output,
            log=self.get_logger(),
            epoch_s=self._epoch_s,
        )
        self.lifecycle = PlannerLifecycle(self, prepare_all=not section.autostart)
        self.add_managed_entity(self.lifecycle)

        self.cmd_pub: Any = None  # created by activate, destroyed by deactivate (open_command_stream)
        self.path_pub = self.create_publisher(Path, section.path_topic, qos.PREDICTED_PATH)
        self.target_pub = self.create_publisher(PointStamped, section.target_topic, qos.PREDICTED_PATH)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, qos.DIAGNOSTICS)
        self.odom_frame, self.base_frame = section.odom_frame, section.base_frame
        self.markers_pub = self.create_publisher(MarkerArray, MARKERS_TOPIC, qos.MARKERS)
        self._trail = Trail(TRAIL_SPACING_M, TRAIL_POINTS)
        self._markers_sent: tuple[object, float] = (None, -float("inf"))  # (what the scene said, when)
        self._knots = np.zeros((0, 3))
        self._shown: frozenset = frozenset()  # marker keys the viewers hold
        self._scene_mission = -1
        for verb in ("hold", "resume", "cancel"):
            self.create_service(Trigger, f"~/{verb}", self._service(verb))
        self.create_subscription(Odometry, section.odom_topic, self._on_odom, qos.ODOM)
        self.create_subscription(
            PoseArray, section.waypoints_topic, self._on_waypoints, qos.WAYPOINTS_SUBSCRIPTION
        )
        self._wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._up_ns = self._wall.now().nanoseconds
        self.create_timer(CONFLICT_CHECK_PERIOD_S, self._check_conflict, clock=self._wall)
        if not lockstep:
            self.create_timer(1.0 / section.control_rate_hz, self._on_control_tick)
            self.create_timer(cfg.mpc.cycle_period_s, self.runtime.request_cycle)
            self.runtime.start()
        mpc = cfg.mpc
        self.get_logger().info(
            f"planner node up: {self.mode.value} clock, {mpc.horizon_mode} horizon, N={mpc.nodes_per_phase}, "
            f"dt={mpc.cycle_period_s:g} s, rho={mpc.waypoint_tolerance_m:g} m, gamma={mpc.gamma:g}; "
            f"waiting for waypoints on '{section.waypoints_topic}'"
        )
        if section.autostart:
            start_automatically(self)
        else:
            self.get_logger().info("autostart false: unconfigured, waiting for configure and activate")

    # ---- time and parameters
    def _now_s(self) -> float:
        """Return the controller time now (ROS time minus the epoch)."""
        return self.get_clock().now().nanoseconds * 1e-9 - self._epoch_s

    def _ros_s(self, t_s: float) -> float:
        return t_s + self._epoch_s

    def _on_parameters_set(self, params: list[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in RUNTIME_PARAMETERS}
        if changes:
            self.runtime.update_settings(**changes)
        return SetParametersResult(successful=True)

    # ---- inputs
    def _on_odom(self, msg: Odometry) -> None:
        """Take one odometry sample (lockstep: and answer it)."""
        t_s = seconds_from_time(msg.header.stamp) - self._epoch_s
        latest = self.runtime.latest
        try:
            x = state_from_odometry(
                msg,
                frame_ids=(self.odom_frame,),
                child_frame_ids=(self.base_frame,),
                yaw_reference_rad=None if latest is None else float(latest.x[8]),
            )
        except AdapterError as exc:
            self.runtime.on_odometry_invalid(t_s, str(exc))
        else:
            self.runtime.on_odometry(t_s, x)
            self._trail.add(x[0:3])
        if self.mode is ClockMode.LOCKSTEP:
            answer = self.runtime.answer_step(t_s)
            if answer.output is not None:
                self._publish_output(answer.output)
            if answer.setpoint is not None:
                self._publish_setpoint(t_s, answer.setpoint)

    def _on_waypoints(self, msg: PoseArray) -> None:
        """Read a waypoint list and hand it to the runtime, which checks it at the door."""
        try:
            mission = mission_from_pose_array(msg, frame_ids=("", self.odom_frame))
        except AdapterError as exc:
            answer = self.runtime.reject_waypoints(str(exc))
        else:
            norm = final_orientation_norm(msg)
            if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
                self.get_logger().warn(
                    f"waypoints: the final orientation has norm {norm:.6g}, not 1: normalised "
                    f"(final yaw {mission.final_yaw_rad:.4f} rad)"
                )
            answer = self.runtime.submit_mission(mission)
        if answer.verdict is Verdict.REJECTED and answer.status is not None:
            self._publish_status(WAYPOINTS_STATUS, answer.status)

    def _check_conflict(self) -> None:
        """Look for another publisher on the command topic or another node of this name."""
        if self.cmd_pub is None:
            return  # not active, so no commander: activate looks at the graph at once
        topic = self.resolve_topic_name(self.section.cmd_topic)
        name, namespace = self.get_name(), self.get_namespace()
        try:
            publishers = self.count_publishers(topic)
            nodes = self.get_node_names_and_namespaces()
        except Exception:  # noqa: BLE001 - re-raised unless the context is gone
            if self.context.ok():
                raise
            return  # shut down under this timer (a Ctrl-C): the planner exited 1 from here
        others = publishers - 1
        twins = sum(1 for n, ns in nodes if (n, ns) == (name, namespace)) - 1
        reason = None
        if others > 0:
            reason = f"another publisher on {topic} ({publishers} in all)"
        elif twins > 0:
            reason = f"another node named {namespace.rstrip('/')}/{name} on the graph"
        settled = (self._wall.now().nanoseconds - self._up_ns) * 1e-9 >= GRAPH_SETTLE_S
        self.runtime.set_conflict(reason, settled=settled)

    # ---- outputs
    def _on_control_tick(self) -> None:
        """Realtime: publish the setpoints for now and the next command_ahead_s, if the runtime has any."""
        for t_apply, u in self.runtime.setpoint_schedule(self._now_s()):  # stamped when each applies
            self._publish_setpoint(t_apply, u)

    def _publish_setpoint(self, t_s: float, u: np.ndarray) -> None:
        """Publish u stamped with the time it applies to; never a non-finite number."""
        try:
            msg = wrench_from_control(u, time_from_seconds(self._ros_s(t_s)), self.base_frame)
        except AdapterError as exc:
            self.get_logger().error(f"setpoint not published: {exc}", throttle_duration_sec=1.0)
            return
        if self.cmd_pub is not None:
            self._publish(self.cmd_pub, msg)

    # ---- lifecycle (vhmpc_ros.ros.lifecycle calls these)
    def open_command_stream(self) -> None:
        """Create the cmd_wrench publisher (activate)."""
        if self.cmd_pub is None:
            self.cmd_pub = self.create_publisher(
                WrenchStamped, self.section.cmd_topic, qos.cmd_wrench(self.mode is ClockMode.LOCKSTEP)
            )
            self._check_conflict()  # what the graph shows now, not at the last periodic look

    def close_command_stream(self) -> None:
        """Destroy the cmd_wrench publisher (deactivate, shutdown): no commander left on the graph."""
        if self.cmd_pub is not None:
            self.destroy_publisher(self.cmd_pub)
            self.cmd_pub = None

    def publish_status(self, name: str, status: Status) -> None:
        """Publish one status on /diagnostics now."""
        self._publish_status(name, status)

    def exit_soon(self, delay_s: float) -> None:
        """Shut the node's context down after delay_s (wall time): the process then exits with 0."""

        def stop() -> None:
            timer.cancel()
            self.context.try_shutdown()

        timer = self.create_timer(delay_s, stop, clock=self._wall)

    def _publish_output(self, output: CycleOutput) -> None:
        """Publish one cycle's predicted path, active target and diagnostics."""
        stamp = time_from_seconds(max(self._ros_s(output.time_s), 0.0))
        plan = output.plan
        if plan is not None:
            times, states, _ = plan.sample(self.section.path_samples_per_phase)
            try:
                start = time_from_seconds(self._ros_s(plan.t0_s))
                path = path_from_plan(times - plan.t0_s, states, start, self.odom_frame)
                self._publish(self.path_pub, path)
            except AdapterError as exc:
                self.get_logger().error(f"predicted path not published: {exc}")
        if output.target is not None:
            point = PointStamped()
            point.header.stamp = stamp
            point.header.frame_id = self.odom_frame
            point.point.x, point.point.y, point.point.z = (float(v) for v in output.target)
            self._publish(self.target_pub, point)
        if output.mission_status is not None:
            self._publish_status(WAYPOINTS_STATUS, output.mission_status, stamp)
        self._publish_status(MPC_STATUS, output.status, stamp)
        self._publish_markers(output, stamp)

    def _publish_markers(self, output: CycleOutput, stamp: Any) -> None:
        """Publish the mission's markers (the cycle thread owns the controller read here)."""
        ctrl = self.runtime.controller
        mission = ctrl.mission
        if mission is None:
            if self._shown:
                self._publish(self.markers_pub, deletions(self._shown, stamp, self.odom_frame))
                self._shown = frozenset()
            return
        if self.runtime.mission_id != self._scene_mission:  # a new mission: a new trail
            self._scene_mission = self.runtime.mission_id
            self._trail.clear()
            self._knots = np.zeros((0, 3))
        if output.plan is not None:
            self._knots = scene_knots(output.plan.states)
        elif ctrl.phase is not Phase.FLYING:
            self._knots = np.zeros((0, 3))
        passed = np.array([r.passed for r in ctrl.records], dtype=bool)
        passed[-1] |= ctrl.done  # the final point counts as passed once captured
        # Building the markers costs milliseconds the solver thread shares with the setpoint
        # stream: re-send them every MARKERS_PERIOD_S, at once when a target changed state.
        key = (self.runtime.mission_id, ctrl.active, ctrl.phase, tuple(passed))
        last_key, last_s = self._markers_sent
        if key == last_key and output.time_s < last_s + MARKERS_PERIOD_S:
            return
        self._markers_sent = (key, output.time_s)
        scene = MissionScene(
            targets_m=mission.targets(),
            passed=passed,
            active=ctrl.active if ctrl.phase is Phase.FLYING else ctrl.n_targets,
            tolerance_m=self.cfg.mpc.waypoint_tolerance_m,
            final_yaw_rad=mission.final_yaw_rad,
            trail_m=self._trail.points_m,
            knots_m=self._knots,
        )
        try:
            msg, self._shown = markers_from_scene(scene, stamp, self.odom_frame, self._shown)
        except AdapterError as exc:
            self.get_logger().error(f"markers not published: {exc}", throttle_duration_sec=1.0)
            return
        self._publish(self.markers_pub, msg)

    def _service(self, verb: str):
        """Return the callback of the ``~/<verb>`` service: the runtime's verb, its answer as the reply."""
        act = getattr(self.runtime, verb)

        def serve(request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
            answer = act()
            response.success, response.message = answer.success, answer.message
            self.get_logger().info(f"~/{verb}: {answer.message}")
            return response

        return serve

    def _publish_status(self, name: str, status: Status, stamp: Any = None) -> None:
        stamp = self.get_clock().now() if stamp is None else stamp
        name = status_name(self.get_namespace(), name)
        msg = diagnostics_from_report(name, int(status.level), status.message, status.values, stamp)
        self._publish(self.diag_pub, msg)

    def _publish(self, publisher: Any, msg: Any) -> None:
        """Publish unless the node's context is shutting down."""
        publish_if_up(self, publisher, msg)

    def close(self) -> None:
        """Stop the runtime's threads (bounded wait) before the node is destroyed."""
        self.runtime.close(SHUTDOWN_WAIT_S)


def main(args: list[str] | None = None) -> int:
    """Run the planner node until shutdown (SIGINT exits cleanly with code 0)."""
    return run_node("planner", PlannerNode, args, shutdown_wait_s=SHUTDOWN_WAIT_S)


def entry() -> int:
    """Console-script entry: ``main()``, then an exit bounded by :func:`bound_exit` (finalization)."""
    return bound_exit(main())


if __name__ == "__main__":
    raise SystemExit(entry())
