"""Shared pieces of the node integration tests (``test_nodes_*.py``); no tests of its own.

- :func:`start_nodes` starts ``plant`` and ``planner`` through the ``procs`` fixture,
  in lockstep by default (deterministic on a loaded machine).
- :class:`Recorder` subscribes, from the test's ``ros_node``, to everything the
  nodes publish and publishes missions. It keeps every message it receives: one the
  adapters reject (a non-finite setpoint, a malformed odometry) is counted in
  ``rejected``, never silently dropped, and :meth:`Recorder.assert_nothing_rejected`
  holds a flight to zero.
- :func:`judge_flight` is the test's own judge of a flight (``oracle.judge``, which
  shares no code with the controller): passage along the continuous path through
  the odometry samples, and capture of the final rest state.
- :func:`set_plant_parameters` sets the running plant's parameters;
  :func:`planner_gone` shortens its lockstep wait once a test has stopped or frozen
  the planner on purpose (while it flies, the default wait holds), :func:`planner_back`
  restores it.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Sequence

import numpy as np

import oracle
from ros_harness import ProbeNode, ProcessGroup, executable
from vhmpc_ros.core.params import Mission, load_config

LOCKSTEP = ("-p", "clock_mode:=lockstep", "-p", "use_sim_time:=true")
REALTIME = ("-p", "clock_mode:=realtime")
STARTUP_TIMEOUT_S = 60.0  # process start, imports and discovery on a loaded 2-core machine
FLIGHT_TIMEOUT_S = 150.0  # wall time for a lockstep thesis flight (about 15 s when idle)
# Wall time the lockstep plant waits for a planner a test has stopped or frozen on purpose,
# set only after that stop (planner_gone): a shorter test, and no loaded-machine false alarm.
PLANNER_GONE_WAIT_S = 0.5

CFG = load_config()
RHO_M = CFG.mpc.waypoint_tolerance_m
CAPTURE_SPEED_MPS = CFG.mpc.capture_speed_mps
THESIS = CFG.mission
# The thesis mission flies at the tilt bound, which the plan holds at its nodes; the flown
# attitude overshoots it between them (in-process: +0.025 rad, test_closed_loop).
FLOWN_TILT_MARGIN_RAD = 0.05
# A short mission (about 3 s of flight): one waypoint, then rest.
SHORT = Mission(np.array([[2.0, 0.0, 2.0]]), np.array([2.0, 2.0, 2.0]), 0.0)


def start_nodes(
    procs: ProcessGroup,
    clock: Sequence[str] = LOCKSTEP,
    plant_args: Sequence[str] = (),
    planner_args: Sequence[str] = (),
    prefix: Sequence[str] = (),
    executables: tuple[str, str] | None = None,
) -> None:
    """Start the plant and the planner (``prefix`` runs before each, e.g. a sourcing shell)."""
    plant_exe, planner_exe = executables or (executable("plant"), executable("planner"))
    procs.start("plant", [*prefix, plant_exe, "--ros-args", *clock, *plant_args])
    procs.start("planner", [*prefix, planner_exe, "--ros-args", *clock, *planner_args])


def set_plant_parameters(
    probe: ProbeNode, procs: ProcessGroup, values: dict[str, float | list[float]]
) -> None:
    """Set the running plant's parameters through its set_parameters service; fail on a refusal."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    def value(v: float | list[float]) -> ParameterValue:
        if isinstance(v, list):
            return ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=v)
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=float(v))

    client = probe.node.create_client(SetParameters, "/plant/set_parameters")
    try:
        watch = ["plant"]  # the planner may be gone on purpose
        procs.wait_for(client.service_is_ready, 20.0, "the plant's parameter service", watch, probe)
        request = SetParameters.Request()
        request.parameters = [Parameter(name=k, value=value(v)) for k, v in values.items()]
        future = client.call_async(request)
        procs.wait_for(future.done, 20.0, "the plant's parameter answer", watch, probe)
    finally:
        probe.node.destroy_client(client)
    results = future.result().results
    assert all(r.successful for r in results), [r.reason for r in results]


def start_plant_with_commander(procs: ProcessGroup, probe: ProbeNode) -> tuple[Recorder, object]:
    """Start a realtime plant alone; return a recorder and a cmd_wrench publisher once both are connected.

    The test is the commander: what it publishes on the publisher is what the plant flies.
    """
    from geometry_msgs.msg import WrenchStamped

    from vhmpc_ros.ros import qos

    procs.start("plant", [executable("plant"), "--ros-args", *REALTIME])
    rec = Recorder(probe)
    pub = probe.node.create_publisher(WrenchStamped, "cmd_wrench", qos.CMD_WRENCH)
    procs.wait_for(lambda: len(rec.odom) > 10 and pub.get_subscription_count() > 0, 60.0, "the plant",
                   spin=probe)  # fmt: skip
    return rec, pub


def planner_gone(probe: ProbeNode, procs: ProcessGroup, wait_s: float = PLANNER_GONE_WAIT_S) -> None:
    """Tell the lockstep plant to count the planner lost after ``wait_s`` of wall time without an answer.

    Call it after stopping, killing or freezing the planner on purpose. Flights keep the
    default wait (``lockstep_timeout_s``, 5 s): a wait short enough to keep a test short is
    shorter than a slow answer on a loaded machine (a cold solve at a passage), whose false
    alarm would engage the failsafe mid-flight. Set now, it can only see the planner gone.
    """
    set_plant_parameters(probe, procs, {"lockstep_timeout_s": wait_s})


def planner_back(probe: ProbeNode, procs: ProcessGroup) -> None:
    """Give the lockstep plant its default wait again, before a planner flies once more."""
    set_plant_parameters(probe, procs, {"lockstep_timeout_s": CFG.plant.lockstep_timeout_s})


def _deep(profile, depth: int):
    """Return a copy of a QoS profile with a deeper history (a test must not drop samples)."""
    from rclpy.qos import QoSProfile

    return QoSProfile(
        history=profile.history,
        depth=depth,
        reliability=profile.reliability,
        durability=profile.durability,
        liveliness=profile.liveliness,
    )


def diag_values(status) -> dict[str, str]:
    """Return a DiagnosticStatus's key/value pairs."""
    return {kv.key: kv.value for kv in status.values}


@dataclasses.dataclass
class PathRecord:
    """One predicted path: its stamp [s] and positions (n, 3)."""

    stamp_s: float
    positions_m: np.ndarray


class Recorder:
    """The test's view of the two nodes: odometry, setpoints, paths, diagnostics; publishes missions."""

    def __init__(self, probe: ProbeNode) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, WrenchStamped
        from nav_msgs.msg import Odometry, Path

        from vhmpc_ros.ros import qos

        self.probe = probe
        node = probe.node
        self.odom: list[tuple[float, np.ndarray]] = []
        self.commands: list[tuple[float, np.ndarray]] = []
        self.paths: list[PathRecord] = []
        self.planner: list[tuple[int, str, dict[str, str]]] = []  # (level, message, values)
        self.waypoint_errors: list[tuple[int, str, dict[str, str]]] = []
        self.plant: list[tuple[int, str, dict[str, str]]] = []
        self.plant_stamps: list[float] = []  # header stamps of the plant's statuses [s]
        # Messages the adapters refused (by topic), with the first reason of each.
        self.rejected: collections.Counter[str] = collections.Counter()
        self.reasons: dict[str, str] = {}
        self.waypoints_pub = node.create_publisher(PoseArray, "waypoints", qos.WAYPOINTS_PUBLISHER)
        node.create_subscription(Odometry, "odom", self._on_odom, _deep(qos.ODOM, 200))
        commands_qos = _deep(qos.CMD_WRENCH_STREAM, 200)  # best effort: matches either writer
        node.create_subscription(WrenchStamped, "cmd_wrench", self._on_command, commands_qos)
        node.create_subscription(Path, "vhmpc/predicted_path", self._on_path, _deep(qos.PREDICTED_PATH, 100))
        node.create_subscription(DiagnosticArray, "diagnostics", self._on_diag, _deep(qos.DIAGNOSTICS, 100))

    def _reject(self, topic: str, reason: str) -> None:
        self.rejected[topic] += 1
        self.reasons.setdefault(topic, reason)

    def _on_odom(self, msg) -> None:
        from msg_adapters import AdapterError, seconds_from_time, state_from_odometry

        try:
            t = seconds_from_time(msg.header.stamp)
            x = state_from_odometry(msg)
        except AdapterError as exc:
            self._reject("odom", str(exc))
            return
        if not self.odom or t > self.odom[-1][0]:  # lockstep re-sends a step until it is answered
            self.odom.append((t, x))

    def _on_command(self, msg) -> None:
        from msg_adapters import AdapterError, control_from_wrench, seconds_from_time

        try:
            self.commands.append((seconds_from_time(msg.header.stamp), control_from_wrench(msg)))
        except AdapterError as exc:
            self._reject("cmd_wrench", str(exc))

    def _on_path(self, msg) -> None:
        from msg_adapters import seconds_from_time

        p = np.array([[q.pose.position.x, q.pose.position.y, q.pose.position.z] for q in msg.poses])
        if not np.all(np.isfinite(p)):
            self._reject("vhmpc/predicted_path", "non-finite pose")
            return
        self.paths.append(PathRecord(seconds_from_time(msg.header.stamp), p.reshape(-1, 3)))

    def assert_nothing_rejected(self) -> None:
        """Assert that every message the nodes published passed the adapters' validation."""
        assert not self.rejected, f"rejected messages {dict(self.rejected)}: {self.reasons}"

    def _on_diag(self, msg) -> None:
        from msg_adapters import seconds_from_time

        for status in msg.status:
            entry = (status.level[0], status.message, diag_values(status))
            if status.name == "planner: mpc":
                self.planner.append(entry)
            elif status.name == "planner: waypoints":
                self.waypoint_errors.append(entry)
            elif status.name.startswith("plant:"):
                self.plant.append(entry)
                self.plant_stamps.append(seconds_from_time(msg.header.stamp))

    # ---- waiting
    def wait_ready(self, procs: ProcessGroup, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        """Wait until both nodes are up: the planner subscribed to waypoints and odometry flows."""
        self.probe.wait_for_nodes({"planner", "plant"}, timeout=timeout_s, procs=procs)
        procs.wait_for(
            lambda: self.waypoints_pub.get_subscription_count() > 0 and self.odom,
            timeout_s,
            what="the planner's waypoint subscription and the plant's odometry",
            spin=self.probe,
        )

    def publish(self, mission: Mission) -> None:
        """Publish a mission on waypoints."""
        from msg_adapters import pose_array_from_mission

        self.waypoints_pub.publish(pose_array_from_mission(mission, 0.0))

    def status(self, mission_id: int) -> dict[str, str] | None:
        """Return the planner's latest diagnostics values of a mission."""
        for _, _, values in reversed(self.planner):
            if values.get("mission_id") == str(mission_id):
                return values
        return None

    def captured(self, mission_id: int) -> bool:
        """Return whether the planner reports the mission's final state captured."""
        values = self.status(mission_id)
        return values is not None and values.get("phase") == "captured"

    def wait_captured(
        self, procs: ProcessGroup, mission_id: int, timeout_s: float = FLIGHT_TIMEOUT_S, hold_s: float = 1.0
    ) -> None:
        """Wait for the planner to report the mission complete, and for odometry ``hold_s`` past it."""
        procs.wait_for(
            lambda: self.captured(mission_id),
            timeout_s,
            what=f"mission {mission_id} captured",
            spin=self.probe,
        )
        until = float(self.status(mission_id)["capture_time_s"]) + hold_s
        procs.wait_for(
            lambda: self.odom and self.odom[-1][0] >= until,
            timeout_s,
            what=f"odometry up to {until:.2f} s",
            spin=self.probe,
        )

    def mission_start_s(self, mission_id: int) -> float:
        """Return the time the mission's first plan took over."""
        return float(self.status(mission_id)["mission_start_s"])

    def samples_since(self, t0_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Return (times, states) of the odometry from t0 on."""
        rows = [(t, x) for t, x in self.odom if t >= t0_s - 1e-9]
        return np.array([t for t, _ in rows]), np.array([x for _, x in rows]).reshape(-1, 12)


def judge_flight(
    times_s: np.ndarray, states: np.ndarray, mission: Mission, rho_m: float = RHO_M
) -> oracle.FlightVerdict:
    """Judge passage and capture from odometry samples with the tests' own oracle."""
    return oracle.judge(times_s, states, mission, rho_m, CAPTURE_SPEED_MPS)


def assert_flown(
    recorder: Recorder,
    mission: Mission,
    mission_id: int = 1,
    hold_s: float = 0.5,
    tilt_margin_rad: float | None = FLOWN_TILT_MARGIN_RAD,
) -> oracle.FlightVerdict:
    """Assert from what the nodes published that the mission was flown, within the bounds.

    Passage within rho along the continuous path and capture (the oracle), then
    holding within rho; every setpoint inside the input box; every flown attitude
    within the tilt bound plus ``tilt_margin_rad`` (None: the caller checks it); nothing
    rejected.
    """
    t0 = recorder.mission_start_s(mission_id)
    times, states = recorder.samples_since(t0)
    verdict = judge_flight(times, states, mission)
    assert verdict.success, f"flight of mission {mission_id} failed: {verdict}"
    after = times >= verdict.capture_time_s
    if times[-1] - verdict.capture_time_s >= hold_s:
        drift = np.linalg.norm(states[after, 0:3] - mission.final_position_m, axis=1)
        assert np.max(drift) <= RHO_M, f"left the final point after capture by {np.max(drift):.3f} m"
    oracle.assert_commands_within_bounds(np.array([u for _, u in recorder.commands]), CFG.limits)
    if tilt_margin_rad is not None:
        oracle.assert_flown_within_tilt(states, CFG.limits, tilt_margin_rad)
    recorder.assert_nothing_rejected()
    return verdict
