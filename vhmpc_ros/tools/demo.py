"""The two-process ROS 2 flight behind ``vhmpc demo``: start the nodes, fly a mission, judge it.

:func:`run_demo` starts ``plant`` and ``planner`` as two processes in a ROS
domain of their own (localhost discovery only, a temporary log directory, each
child in its own session), publishes the mission on ``waypoints`` from a
watcher node in this process, shows progress, stops both nodes with SIGINT and
returns the record of the flight as a :class:`vhmpc_ros.tools.simulation.SimResult`,
so the summary has the same fields as ``vhmpc sim``'s ``sim.json``.

The watcher judges passage itself, from the plant's 100 Hz odometry: each
waypoint's closest approach is taken along the straight segments between
consecutive samples (``VhMpc.observe``), not at the samples alone. Solve
statistics, costs and horizons come from the planner's per-cycle diagnostics.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import dataclasses
import functools
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sim_plant.failsafe import tilt_rad
from vhmpc_ros.core.controller import CommandSource, CycleReport, VhMpc
from vhmpc_ros.core.json_values import finite_or_none
from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.params import Config, Mission
from vhmpc_ros.ros.names import DIAGNOSTICS_TOPIC, status_prefix, topic_name, vehicle_frames
from vhmpc_ros.tools.ros_isolation import DomainsExhausted, isolated_env, isolated_process, lease_domain_id
from vhmpc_ros.tools.simulation import SimResult

SIGINT_WAIT_S = 10.0
SPIN_PERIOD_S = 0.01
PROGRESS_PERIOD_S = 1.0
RECORDER_NODE = "vhmpc_recorder"
RECORDED_TOPICS = ("odom", "cmd_wrench", "waypoints", "diagnostics")  # recording before the mission
WARN_LEVEL = 1  # diagnostic_msgs/DiagnosticStatus.WARN
MAX_WARNINGS = 20
_NUMBER = re.compile(r"-?\d+(\.\d+)?")


class DemoError(RuntimeError):
    """The demo could not run the flight (a node died or never came up)."""


@dataclasses.dataclass(frozen=True)
class DemoOptions:
    """What ``vhmpc demo`` was asked to do."""

    lockstep: bool = False
    disturbance_bound: float | None = None  # W; None: the config's
    profile: str | None = None  # None: the config's (random when only W is given)
    seed: int | None = None
    config_path: Path | None = None  # None: the package's config/vhmpc.yaml
    timeout_s: float = 120.0  # wall time allowed from the mission's publication to the end
    startup_timeout_s: float = 60.0  # wall time allowed for both nodes to come up
    # Where the nodes run: None on this host; a vhmpc_ros.tools.netlink.TwoHosts puts the plant
    # (and this process's watcher) and the planner on two hosts joined by its emulated link.
    hosts: Any = None
    record_path: Path | None = None  # an MCAP record of every topic of the flight


# ---- processes


def node_executable(name: str) -> list[str]:
    """Return the command of a node executable: the console script beside Python, else its module."""
    script = Path(sys.executable).parent / name
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    module = {
        "planner": "vhmpc_ros.ros.planner_node",
        "plant": "sim_plant.plant_node",
        "vhmpc": "vhmpc_ros.tools.cli",
    }[name]
    return [sys.executable, "-m", module]


def _float_arg(value: float) -> str:
    return repr(float(value))  # always with a decimal point: ROS would type "1" as an integer


def node_arguments(name: str, options: DemoOptions, cfg: Config) -> list[str]:
    """Return the ``--ros-args`` of one node for these options."""
    args = ["--ros-args"]
    if options.config_path is not None:
        args += ["--params-file", str(options.config_path)]
    mode = "lockstep" if options.lockstep else "realtime"
    args += ["-p", f"clock_mode:={mode}"]
    if options.lockstep:
        args += ["-p", "use_sim_time:=true"]
    if name == "plant":
        bound, profile = disturbance_choice(options, cfg)
        args += ["-p", f"disturbance.bound:={_float_arg(bound)}", "-p", f"disturbance.profile:={profile}"]
        if options.seed is not None:
            args += ["-p", f"disturbance.seed:={int(options.seed)}"]
    return args


def disturbance_choice(options: DemoOptions, cfg: Config) -> tuple[float, str]:
    """Return (W, profile): the options over the config's; a bound alone means the random profile."""
    settings = cfg.plant.disturbance.with_overrides(options.disturbance_bound, options.profile)
    return settings.bound, settings.profile


@dataclasses.dataclass
class NodeProcess:
    """One node started in its own session, its output going to a log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    interrupted: bool = False

    def running(self) -> bool:
        """Return whether the process is still running."""
        return self.popen.poll() is None

    def interrupt(self) -> None:
        """Send SIGINT to the process group, once (a second one would break a clean shutdown)."""
        if not self.interrupted and self.running():
            self.interrupted = True
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.popen.pid, signal.SIGINT)

    def stop(self) -> int:
        """SIGINT the process group, escalate if it does not exit; return the exit code."""
        self.interrupt()
        for sig, wait_s in ((None, SIGINT_WAIT_S), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if not self.running():
                break
            if sig is not None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self.popen.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(timeout=wait_s)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signal.SIGKILL)  # anything the node left behind in its group
        return self.popen.wait()

    def tail(self, chars: int = 2000) -> str:
        """Return the end of the node's output."""
        with contextlib.suppress(OSError):
            return self.log_path.read_text(errors="replace")[-chars:]
        return ""


def start_node(
    name: str, options: DemoOptions, cfg: Config, env: dict[str, str], log_dir: Path
) -> NodeProcess:
    """Start one node process in a new session (on its host when ``options.hosts`` places it)."""
    prefix = [] if options.hosts is None else options.hosts.exec_prefix(name)
    argv = [*prefix, *node_executable(name), *node_arguments(name, options, cfg)]
    return start_process(name, argv, env, log_dir)


def start_recorder(path: Path, env: dict[str, str], log_dir: Path) -> NodeProcess:
    """Start ``vhmpc record --out path`` in a new session."""
    return start_process("recorder", [*node_executable("vhmpc"), "record", "--out", str(path)], env, log_dir)


def start_process(name: str, argv: list[str], env: dict[str, str], log_dir: Path) -> NodeProcess:
    """Start one process in a new session, its output to ``log_dir/<name>.log``."""
    log_path = log_dir / f"{name}.log"
    with open(log_path, "wb") as log:
        popen = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    return NodeProcess(name, popen, log_path)


# ---- reading the planner's diagnostics


def diagnostic_values(status: Any) -> dict[str, str]:
    """Return a DiagnosticStatus's key/value pairs as a dict."""
    return {kv.key: kv.value for kv in status.values}


def _number(values: dict[str, str], key: str) -> float:
    try:
        return float(values.get(key, "nan"))
    except ValueError:
        return math.nan


def cycle_report(values: dict[str, str], t0_s: float) -> CycleReport | None:
    """Return the CycleReport of one planner diagnostics status (None if no solve ran in it)."""
    status = values.get("status", "none")
    if status == "none":
        return None
    return CycleReport(
        time_s=_number(values, "time_s") - t0_s,
        status=SolveStatus(status),
        source=CommandSource(values.get("source", "none")),
        solve_time_s=_number(values, "solve_ms") * 1e-3,
        iterations=int(_number(values, "iterations")),
        cost=_number(values, "cost_J"),
        horizon_s=_number(values, "horizon_T_s"),
        active_waypoint=int(_number(values, "active_waypoint")),
        n_phases=int(_number(values, "n_phases")),
        fallback=values.get("fallback") == "true",
        cold=values.get("cold") == "true",
    )


# ---- what the flight said


@dataclasses.dataclass
class FlightLog:
    """The messages a flight is judged from: odometry, setpoints and diagnostics, in arrival order."""

    odom: list[tuple[float, np.ndarray]] = dataclasses.field(default_factory=list)
    commands: list[tuple[float, np.ndarray]] = dataclasses.field(default_factory=list)
    planner: list[dict[str, str]] = dataclasses.field(default_factory=list)  # every planner: mpc status
    plant: dict[str, str] = dataclasses.field(default_factory=dict)  # the latest plant status
    rejections: list[str] = dataclasses.field(default_factory=list)
    # What the nodes said was wrong: each distinct (node, WARN/ERROR message), in order, the first few.
    warnings: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    status_prefix: str = ""  # the vehicle's namespace in its status names ('uav1/')
    frames: tuple[str, str] = ("odom", "base_link")  # the vehicle's odom_frame and base_frame

    def add_odom(self, msg: Any) -> None:
        """Keep a valid odometry sample (ROS time [s], state)."""
        from msg_adapters import AdapterError, seconds_from_time, state_from_odometry

        with contextlib.suppress(AdapterError):
            x = state_from_odometry(msg, (self.frames[0],), (self.frames[1],))
            self.odom.append((seconds_from_time(msg.header.stamp), x))

    def add_command(self, msg: Any) -> None:
        """Keep a valid setpoint (ROS time [s], u)."""
        from msg_adapters import AdapterError, control_from_wrench, seconds_from_time

        with contextlib.suppress(AdapterError):
            u = control_from_wrench(msg, (self.frames[1], ""))
            self.commands.append((seconds_from_time(msg.header.stamp), u))

    def add_diagnostics(self, msg: Any) -> None:
        """Keep the planner's and the plant's statuses."""
        for status in msg.status:
            if not status.name.startswith(self.status_prefix):
                continue  # another vehicle's
            name = status.name[len(self.status_prefix) :]
            self._note_warning(name, status)
            if name == "planner: mpc":
                self.planner.append(diagnostic_values(status))
            elif name == "planner: waypoints":
                self.rejections.append(status.message)
            elif name.startswith("plant:"):
                self.plant = diagnostic_values(status)

    def _note_warning(self, name: str, status: Any) -> None:
        """Keep a WARN/ERROR message unless one differing only in its numbers was kept."""
        level = status.level if isinstance(status.level, int) else ord(status.level)
        if level < WARN_LEVEL or len(self.warnings) >= MAX_WARNINGS:
            return
        node = name.split(":")[0]
        shape = _NUMBER.sub("#", status.message)
        if all(n != node or _NUMBER.sub("#", m) != shape for n, m in self.warnings):
            self.warnings.append((node, status.message))

    def mission_report(self, mission_id: int = 1) -> dict[str, str] | None:
        """Return the planner's latest status of the given mission."""
        for values in reversed(self.planner):
            if values.get("mission_id") == str(mission_id):
                return values
        return None


# ---- the watcher node

WATCH_DEPTH = 1000  # samples a watcher subscription queues (10 s of odometry)
DRAIN_TIMEOUT_S = 30.0  # wall time a finished flight waits for the planner's statuses still queued


def _deeper(profile: Any) -> Any:
    """Return a copy of a QoS profile with the watcher's queue depth."""
    deeper = copy.copy(profile)
    deeper.depth = WATCH_DEPTH
    return deeper


class Watcher:
    """An rclpy node in this process: publishes the mission, records odometry, setpoints, diagnostics."""

    def __init__(self, domain_id: int, cfg: Config, mission: Mission, namespace: str = "") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, WrenchStamped
        from nav_msgs.msg import Odometry
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from vhmpc_ros.ros import qos

        self.cfg = cfg
        self.mission = mission
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.namespace = namespace.strip("/")
        name = f"vhmpc_demo_{self.namespace}" if self.namespace else "vhmpc_demo"
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.log = FlightLog(
            status_prefix=status_prefix(self.namespace), frames=vehicle_frames(self.namespace)
        )
        topic = functools.partial(topic_name, self.namespace)
        self.odom = self.log.odom
        self.commands = self.log.commands
        self.planner = self.log.planner
        self.rejections = self.log.rejections
        self.waypoints_pub = self.node.create_publisher(
            PoseArray, topic("waypoints"), qos.WAYPOINTS_PUBLISHER
        )
        # The node profiles, deeper: a watcher behind a busy flight queues what it has not read yet
        # (depth 5 lost odometry samples on a loaded machine).
        self.node.create_subscription(Odometry, topic("odom"), self.log.add_odom, _deeper(qos.ODOM))
        self.node.create_subscription(
            WrenchStamped, topic("cmd_wrench"), self.log.add_command, _deeper(qos.CMD_WRENCH_STREAM)
        )
        self.node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, self.log.add_diagnostics, _deeper(qos.DIAGNOSTICS)
        )

    @property
    def plant(self) -> dict[str, str]:
        """Return the plant's latest status."""
        return self.log.plant

    def spin_for(self, seconds: float) -> None:
        """Run callbacks for about ``seconds`` of wall time."""
        deadline = time.monotonic() + seconds
        while True:
            self.executor.spin_once(timeout_sec=min(SPIN_PERIOD_S, max(deadline - time.monotonic(), 0.0)))
            if time.monotonic() >= deadline:
                return

    def node_names(self) -> set[str]:
        """Return the names of the nodes visible in this watcher's namespace."""
        ns = "/" + self.namespace
        return {name for name, node_ns in self.node.get_node_names_and_namespaces() if node_ns == ns}

    def recording(self, topics: tuple[str, ...]) -> bool:
        """Return whether the recorder node has subscribed to each of these topics (of this vehicle)."""
        return all(
            any(
                info.node_name == RECORDER_NODE
                for info in self.node.get_subscriptions_info_by_topic(
                    DIAGNOSTICS_TOPIC if t == "diagnostics" else topic_name(self.namespace, t)
                )
            )
            for t in topics
        )

    def publish_mission(self) -> None:
        """Publish the mission (transient local: a planner restarted later still gets it)."""
        from msg_adapters import pose_array_from_mission

        stamp = self.node.get_clock().now()
        self.waypoints_pub.publish(pose_array_from_mission(self.mission, stamp, self.log.frames[0]))

    def mission_report(self, mission_id: int = 1) -> dict[str, str] | None:
        """Return the planner's latest status of the given mission."""
        return self.log.mission_report(mission_id)

    def drain_statuses(self, t_s: float, timeout_s: float = DRAIN_TIMEOUT_S) -> bool:
        """Spin until the planner's status of ROS time t_s [s] or later was taken; return whether it was.

        A flight is judged finished on its odometry, while the planner's statuses of
        its last seconds may still wait in this node's queue: a watcher that shares
        a loaded machine with several planners takes them seconds late (three vehicles
        on one core: the last 0.6 s of uav1's statuses were still queued). They come
        from one reliable writer, in order, so once one of t_s is taken all before it were.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            report = self.mission_report()
            if report is not None and _number(report, "time_s") >= t_s - 1e-9:
                return True
            if time.monotonic() >= deadline:
                return False
            self.spin_for(SPIN_PERIOD_S * 5)

    def close(self) -> None:
        """Destroy the node and its context."""
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


# ---- the flight


@dataclasses.dataclass
class DemoRecord:
    """What a demo produced: the flight record, the nodes' exit codes, and extra fields for the JSON."""

    result: SimResult
    exit_codes: dict[str, int]
    extra: dict[str, Any]

    @property
    def success(self) -> bool:
        """Return True when every waypoint was passed, the final state captured and both nodes exited 0."""
        ok = self.result.captured and all(r["passed"] for r in self.result.records[:-1])
        return bool(ok and all(code == 0 for code in self.exit_codes.values()))


class Flight:
    """Judges one mission from the watcher's odometry, incrementally, in the mission's own time."""

    def __init__(self, cfg: Config, mission: Mission) -> None:
        self.cfg = cfg
        self.judge = VhMpc(cfg, mission)  # only observe() is used: passage along the path, capture
        self.t0_s: float | None = None  # mission start (ROS time of the planner's first plan)
        self.published_s: float | None = None  # the newest odometry stamp when the mission was published
        self._fed = 0

    def feed(self, odom: list[tuple[float, np.ndarray]]) -> None:
        """Feed the odometry samples not seen yet (from the mission's start on)."""
        if self.t0_s is None:
            return
        while self._fed < len(odom):
            t, x = odom[self._fed]
            self._fed += 1
            if t >= self.t0_s - 1e-9:
                self.judge.observe(t - self.t0_s, x)

    def finished(self, latest_t_s: float) -> bool:
        """Return True once the final state was captured and held for capture_hold_s."""
        j = self.judge
        if not j.done or self.t0_s is None:
            return False
        return latest_t_s - self.t0_s >= j.capture_time_s + self.cfg.mpc.capture_hold_s

    def progress_line(self, odom: list[tuple[float, np.ndarray]], report: dict[str, str] | None) -> str:
        """Return one line: time, active target and distance to it, T*, last solve time."""
        if not odom or self.t0_s is None:
            return "waiting for the mission to start"
        t, x = odom[-1]
        j = self.judge
        n = j.n_targets
        if j.done:
            target = "final state captured"
            dist = float(np.linalg.norm(x[0:3] - j.records[-1].position_m))
        else:
            p = j.records[j.active].position_m
            name = "final" if j.active == n - 1 else f"waypoint {j.active + 1}/{n - 1}"
            target = f"{name} ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f})"
            dist = float(np.linalg.norm(x[0:3] - p))
        horizon = solve = "-"
        if report is not None and report.get("status", "none") != "none":
            horizon = f"{_number(report, 'horizon_T_s'):.2f} s"
            solve = f"{_number(report, 'solve_ms'):.0f} ms"
        return f"t = {t - self.t0_s:6.2f} s  {target:34s} distance {dist:7.2f} m  T* {horizon}  solve {solve}"

    def records(self) -> list[dict[str, Any]]:
        """Return the per-target records (times relative to the mission start)."""
        return [
            {
                "position_m": [float(v) for v in r.position_m],
                "passed": bool(r.passed),
                "time_s": None if r.time_s is None else float(r.time_s),
                "min_distance_m": finite_or_none(r.min_distance_m),
            }
            for r in self.judge.records
        ]


def run_demo(
    options: DemoOptions, cfg: Config, out_dir: Path, say: Callable[[str], None] = print
) -> DemoRecord:
    """Fly the config's mission with the two node processes; return the record.

    Raises
    ------
    DemoError
        A node exited early or the nodes did not come up within the startup timeout.
    """
    wall_start = time.perf_counter()
    mission = cfg.mission
    try:
        lease = lease_domain_id()
    except DomainsExhausted as exc:
        raise DemoError(str(exc)) from None
    ros_log_dir = Path(tempfile.mkdtemp(prefix="vhmpc_demo_roslog_"))
    env = isolated_env(lease.domain_id, ros_log_dir)
    if options.hosts is not None:
        env = options.hosts.environment(env)
    nodes: list[NodeProcess] = []
    recorder: NodeProcess | None = None
    watcher: Watcher | None = None
    codes: dict[str, int] = {}
    on_host = contextlib.ExitStack()  # the watcher joins the plant's host, if there are two
    try:
        if options.hosts is not None:
            on_host.enter_context(options.hosts.enter("plant"))
        bound, profile = disturbance_choice(options, cfg)
        mode = "lockstep" if options.lockstep else "realtime"
        say(f"vhmpc demo: {mode} clock, disturbance {profile} W = {bound:g}, ROS_DOMAIN_ID {lease.domain_id}")
        on_host.enter_context(isolated_process(env))  # the watcher here: same domain and discovery
        watcher = Watcher(lease.domain_id, cfg, mission)
        if options.record_path is not None:
            recorder = start_recorder(options.record_path, env, out_dir)
        nodes = [start_node(name, options, cfg, env, out_dir) for name in ("plant", "planner")]
        watched = nodes if recorder is None else [*nodes, recorder]
        _wait(watcher, watched, options.startup_timeout_s, "the plant and planner to come up", lambda: (
            {"planner", "plant"} <= watcher.node_names()
            and watcher.waypoints_pub.get_subscription_count() > 0
            and bool(watcher.odom)
            and (recorder is None or watcher.recording(RECORDED_TOPICS))
        ))  # fmt: skip
        if recorder is not None:
            say(f"recording every topic to {options.record_path}")
        n = mission.waypoints_m.reshape(-1, 3).shape[0]
        say(
            f"nodes up; publishing the mission: {n} waypoints, "
            f"then rest at {mission.final_position_m.tolist()} m"
        )
        watcher.publish_mission()
        flight = Flight(cfg, mission)
        flight.published_s = watcher.odom[-1][0] if watcher.odom else None
        deadline = time.monotonic() + options.timeout_s
        next_progress = time.monotonic()
        timed_out = False
        while True:
            watcher.spin_for(SPIN_PERIOD_S * 5)
            _check_alive(watched)
            report = watcher.mission_report()
            if flight.t0_s is None and report is not None:
                flight.t0_s = _number(report, "mission_start_s")
            if watcher.rejections:
                raise DemoError(f"the planner rejected the mission: {watcher.rejections[-1]}")
            flight.feed(watcher.odom)
            if watcher.odom and flight.finished(watcher.odom[-1][0]):
                break
            if time.monotonic() >= next_progress:
                say(flight.progress_line(watcher.odom, report))
                next_progress += PROGRESS_PERIOD_S
            if time.monotonic() >= deadline:
                say(f"timed out after {options.timeout_s:g} s of wall time")
                timed_out = True
                break
        say(flight.progress_line(watcher.odom, watcher.mission_report()))
        started = flight.t0_s is not None  # a mission that never started has no statuses to wait for
        if started and watcher.odom and not watcher.drain_statuses(watcher.odom[-1][0]):
            say(f"the planner's statuses to the end of the flight did not arrive in {DRAIN_TIMEOUT_S:g} s")
        watcher.spin_for(0.2)  # the plant's latest diagnostics
    finally:
        for node in nodes:
            node.interrupt()  # both at once: neither waits for the other
        codes = {node.name: node.stop() for node in nodes}
        if recorder is not None:  # after the nodes: it records to their last message
            codes[recorder.name] = recorder.stop()
        if watcher is not None:
            watcher.close()
        on_host.close()
        lease.release()
        shutil.rmtree(ros_log_dir, ignore_errors=True)
    return _record(flight, watcher, codes, cfg, mission, options, timed_out, time.perf_counter() - wall_start)


def _wait(
    watcher: Watcher, nodes: list[NodeProcess], timeout_s: float, what: str, ready: Callable[[], bool]
) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        _check_alive(nodes)
        if time.monotonic() >= deadline:
            raise DemoError(f"timed out after {timeout_s:g} s waiting for {what}")
        watcher.spin_for(SPIN_PERIOD_S * 5)


def _check_alive(nodes: list[NodeProcess]) -> None:
    for node in nodes:
        if not node.running():
            raise DemoError(
                f"the {node.name} node exited with code {node.popen.returncode}; "
                f"its output ends:\n{node.tail()}"
            )


def flight_result(
    log: FlightLog, cfg: Config, mission: Mission, t0_s: float | None, wall_s: float, mission_id: int = 1
) -> tuple[SimResult, dict[str, Any]]:
    """Return the record of one mission from what the flight said, and the summary fields of the log.

    The flight is judged afresh from the odometry from ``t0_s`` (the mission's
    start, ROS time [s]) on, and everything is cut where the final state had
    been held for ``capture_hold_s``: the live watcher and a recorded flight
    (``vhmpc plot``) give the same result from the same messages.
    """
    t0 = t0_s if t0_s is not None else 0.0
    flight = Flight(cfg, mission)
    flight.t0_s = t0
    odom = [(t, x) for t, x in _new_stamps(log.odom) if t >= t0 - 1e-9]
    t_end = math.inf
    for t, x in odom:
        flight.judge.observe(t - t0, x)
        if flight.finished(t):
            t_end = t
            break
    odom = [(t - t0, x) for t, x in odom if t <= t_end + 1e-9]
    times = np.array([t for t, _ in odom]) if odom else np.zeros(1)
    states = np.array([x for _, x in odom]) if odom else np.zeros((1, 12))
    cmds = [(t - t0, u) for t, u in _new_stamps(log.commands) if t0 - 1e-9 <= t <= t_end + 1e-9]
    mission_diags = [v for v in log.planner if v.get("mission_id") == str(mission_id)]
    mission_diags = [v for v in mission_diags if not _number(v, "time_s") > t_end + 1e-9]
    reports = [r for r in (cycle_report(v, t0) for v in mission_diags) if r is not None]
    last = mission_diags[-1] if mission_diags else {}
    judge = flight.judge
    x_end = states[-1]
    cycles_seen = [int(_number(v, "cycle")) for v in mission_diags if v.get("status", "none") != "none"]
    # The planner publishes a status every cycle: the last one heard lies within a cycle of the end.
    t_last = _number(last, "time_s") if last else -math.inf
    complete = math.isfinite(t_end) and t_last >= t_end - 1.5 * cfg.mpc.cycle_period_s
    result = SimResult(
        mission=mission,
        cycle_period_s=cfg.mpc.cycle_period_s,
        reports=reports,
        times_s=times,
        states=states,
        command_times_s=np.array([t for t, _ in cmds]),
        commands=np.array([u for _, u in cmds]).reshape(-1, 4),
        records=flight.records(),
        captured=judge.done,
        capture_time_s=judge.capture_time_s,
        final_error_m=float(np.linalg.norm(x_end[0:3] - mission.final_position_m)),
        final_speed_mps=float(np.linalg.norm(x_end[3:6])),
        max_disturbance_norm=_number(log.plant, "max_disturbance_norm") if log.plant else 0.0,
        fallbacks=int(_number(last, "fallbacks")) if last else 0,
        solver_failures=int(_number(last, "solver_failures")) if last else 0,
        wall_time_s=wall_s,
        horizon_mode=cfg.mpc.horizon_mode,
    )
    extra = {
        "odom_samples": len(odom),
        "solve_status_counts": dict(collections.Counter(r.status.value for r in reports)),
        "diagnostics_missed": _missing(cycles_seen),
        "planner_cycles": int(_number(last, "cycle")) if last else 0,  # the planner's own count of solves
        "statuses_complete": bool(complete),  # statuses heard to the end of the flight
        "odom_fallbacks": int(_number(last, "odom_fallbacks")) if last else 0,
        "setpoint_gap_max_ms": max((_number(v, "setpoint_gap_max_ms") for v in mission_diags), default=0.0),
        "plant_failsafe_engagements": _plant_count(log, "failsafe_engagements"),
        "plant_setpoint_losses": _plant_count(log, "setpoint_losses"),
        "plant_saturated_setpoints": _plant_count(log, "saturated_setpoints"),
    }
    return result, extra


def _record(
    flight: Flight,
    watcher: Watcher,
    codes: dict[str, int],
    cfg: Config,
    mission: Mission,
    options: DemoOptions,
    timed_out: bool,
    wall_s: float,
) -> DemoRecord:
    # A mission that never started is judged from its publication (not from the clock's zero).
    t0_s = flight.t0_s if flight.t0_s is not None else flight.published_s
    result, log_fields = flight_result(watcher.log, cfg, mission, t0_s, wall_s)
    bound, profile = disturbance_choice(options, cfg)
    tilt = tilt_rad(result.states)
    extra = {
        "mission_started": flight.t0_s is not None,
        "max_tilt_rad": float(np.max(tilt)),
        "final_tilt_rad": float(tilt[-1]),
        "warnings": [{"node": node, "message": message} for node, message in watcher.log.warnings],
        "clock_mode": "lockstep" if options.lockstep else "realtime",
        "disturbance": {"bound": bound, "profile": profile, "seed": options.seed},
        "timed_out": timed_out,
        "exit_codes": codes,
        **log_fields,
    }
    return DemoRecord(result, codes, extra)


def _new_stamps(samples: list[tuple[float, np.ndarray]]) -> list[tuple[float, np.ndarray]]:
    """Return the first sample of each stamp, in stamp order (a lockstep step re-sent is not a new one).

    By stamp, not arrival: a recorder's receive times need not order two samples
    that arrived within a millisecond the way the watcher's callbacks did.
    """
    first: dict[int, tuple[float, np.ndarray]] = {}
    for t, v in samples:
        first.setdefault(round(t * 1e9), (t, v))
    return [first[k] for k in sorted(first)]


def _plant_count(log: FlightLog, key: str) -> int:
    """Return a counter of the plant's latest diagnostics (0 if none was heard)."""
    return int(_number(log.plant, key)) if log.plant else 0


def _missing(cycles: list[int]) -> int:
    """Return how many cycle numbers are absent from an increasing run of them."""
    if not cycles:
        return 0
    return max(0, (max(cycles) - min(cycles) + 1) - len(set(cycles)))
