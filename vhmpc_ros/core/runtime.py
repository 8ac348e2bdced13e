"""The planner's runtime: everything the solve loop and the setpoint stream share, with no ROS in it.

:class:`PlannerRuntime` owns the controller (:class:`VhMpc`), the missions
waiting to fly and their swap, the latency compensation, the freshness of
odometry, the lockstep answers, the counters and every value the planner's
diagnostics report. The ``planner`` node only converts messages and calls it;
tests drive it directly with hand-made states and a fake clock.

Threads (realtime mode)
-----------------------
- the caller's thread (the node's executor): ``on_odometry``,
  ``on_odometry_invalid``, ``submit_mission``, ``setpoint`` (100 Hz),
  ``request_cycle``, ``set_conflict``, ``update_settings``;
- the solver thread (started by ``start``): one MPC cycle each time
  ``request_cycle`` was called, handing the outcome to ``publish``;
- the builder thread: builds a new mission's controller and NLPs away from the
  solve path, so the flying mission keeps being re-planned meanwhile.

In lockstep mode there are no threads: ``answer_step`` runs the cycle (and a
mission's build) inline, since simulated time waits for the answer anyway.

Locking discipline
------------------
One lock, ``_lock``, guards every field that more than one thread touches: the
latest measurement, the observation buffer, the odometry error, the missions
requested / being built / ready, the command law in effect (``_law``), the flags
``_needs_replan`` and ``_yielding``, the conflict, the settings and the counters
of the setpoint stream. It is held only to read or replace those fields; no solve,
build, log call or callback runs under it, so ``setpoint`` never waits for more
than a few assignments.

The controller itself is owned by whichever thread runs the cycle (the solver
thread, or the caller in lockstep); ``_cycle_token`` lets one cycle run at a time.
The setpoint stream never reads the controller: after each cycle the cycle thread
publishes an immutable :class:`CommandLaw` snapshot under ``_lock``, and
``setpoint`` applies that. The builder thread only touches the controller it is
building (sharing the flying one's already built NLPs, which nothing mutates).
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import logging
import math
import threading
import time
import traceback
from collections.abc import Callable
from typing import Protocol

import numpy as np

from vhmpc_ros.core.controller import CommandLaw, CommandSource, CycleReport, Phase, VhMpc, brake_state
from vhmpc_ros.core.delay import PREDICTION_STEP_S as SETPOINT_STEP_S
from vhmpc_ros.core.delay import LinkDelayEstimate, SentSetpoints, predict_state
from vhmpc_ros.core.model import rk4_step
from vhmpc_ros.core.params import Config, Mission, PlannerSettings
from vhmpc_ros.core.trajectory import Trajectory

STAMP_EPS_S = 1e-9
SETPOINT_GAP_WARN_S = 0.1  # a longer gap between setpoints is logged
ERROR_LOG_PERIOD_S = 1.0  # a repeated error is logged at most this often
THREAD_WAIT_S = 0.5  # idle threads look at the closing flag this often
OBSERVATION_BUFFER = 2000  # odometry samples kept for the next cycle (20 s at 100 Hz)
CHECK_FLOWN_MAX_SPAN_S = 0.05  # odometry samples further apart are not compared with the prediction
CHECK_FLOWN_RATE_RADPS = 0.2  # body-rate slack of that comparison beyond half a full-torque step
LINK_RESUME_FRACTION = 0.8  # a link found too slow is flown again below this fraction of the limit


class Level(enum.IntEnum):
    """Severity of a status (the values of ``diagnostic_msgs/DiagnosticStatus``)."""

    OK = 0
    WARN = 1
    ERROR = 2


class Log(Protocol):
    """Where the runtime's log lines go (rclpy's node logger fits, so does ``logging``)."""

    def info(self, message: str) -> None: ...  # noqa: D102
    def warning(self, message: str) -> None: ...  # noqa: D102
    def error(self, message: str) -> None: ...  # noqa: D102


_PLANNER = PlannerSettings()  # the defaults come from the one parameter table


@dataclasses.dataclass(frozen=True)
class RuntimeSettings:
    """How the runtime runs: clock mode, odometry timeout, latency compensation, the door limits.

    Each field but ``lockstep`` is the planner parameter of the same name (params.py).
    """

    lockstep: bool = False
    odom_timeout_s: float = _PLANNER.odom_timeout_s
    link_delay_max_s: float = _PLANNER.link_delay_max_s
    latency_compensation: bool = _PLANNER.latency_compensation
    latency_window: int = _PLANNER.latency_window
    initial_latency_s: float = _PLANNER.initial_latency_s
    max_waypoints: int = _PLANNER.max_waypoints
    workspace_radius_m: float = _PLANNER.workspace_radius_m
    max_mission_time_s: float = _PLANNER.max_mission_time_s
    command_ahead_s: float = _PLANNER.command_ahead_s
    plan_late_s: float = _PLANNER.plan_late_s
    # Off (inf) unless taken from the planner parameters: the stop needs a caller that ticks at the
    # control rate, as the node's timer does, not one that asks for setpoints now and then.
    command_stall_s: float = math.inf
    command_resume_s: float = _PLANNER.command_resume_s
    # No setpoint before the caller has looked for another commander (``set_conflict`` with
    # settled=True): a second planner must not publish before discovery could show the first.
    await_graph: bool = False

    @classmethod
    def from_planner(cls, planner: PlannerSettings, lockstep: bool) -> RuntimeSettings:
        """Return the runtime's part of the planner parameters."""
        names = {f.name for f in dataclasses.fields(cls)} - {"lockstep", "await_graph"}
        values = {k: getattr(planner, k) for k in names}
        # A stall is a tick late by more than three periods at least, whatever the control rate.
        values["command_stall_s"] = max(planner.command_stall_s, 3.0 / planner.control_rate_hz)
        return cls(lockstep=lockstep, **values)


@dataclasses.dataclass(frozen=True)
class Measurement:
    """The latest valid odometry: controller time [s] and state (12,)."""

    t_s: float
    x: np.ndarray


@dataclasses.dataclass(frozen=True)
class Status:
    """One diagnostics status: level, one-line message, key/value pairs in order."""

    level: Level
    message: str
    values: dict


@dataclasses.dataclass(frozen=True)
class CycleOutput:
    """What one cycle has to say: its status, a new plan to show, the active target."""

    time_s: float  # controller time of the cycle [s]
    status: Status
    plan: Trajectory | None = None  # a newly solved plan (published as the predicted path)
    target: np.ndarray | None = None  # the waypoint being flown to
    mission_status: Status | None = None  # a mission refused after the door (build, planned time)


class Verdict(enum.Enum):
    """What happened to a submitted mission."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"  # identical to the latest accepted one: nothing changes
    REJECTED = "rejected"


@dataclasses.dataclass(frozen=True)
class MissionAnswer:
    """The verdict on a submitted mission, with its number (accepted) or the reason (rejected)."""

    verdict: Verdict
    mission_id: int  # the new mission's number, or the one it duplicates / that keeps flying
    reason: str = ""
    status: Status | None = None  # the diagnostics of a rejection


@dataclasses.dataclass(frozen=True)
class VerbAnswer:
    """What ``hold``, ``resume`` or ``cancel`` did: whether it acted, and a sentence saying what."""

    success: bool
    message: str


@dataclasses.dataclass(frozen=True)
class StepAnswer:
    """Lockstep: the setpoint answering one step (None: no answer) and a cycle's output, if one ran."""

    setpoint: np.ndarray | None
    output: CycleOutput | None


@dataclasses.dataclass(frozen=True)
class _Request:
    mission: Mission
    mission_id: int


@dataclasses.dataclass(frozen=True)
class _Ready:
    controller: VhMpc
    mission_id: int
    build_s: float
    nlps_built: int = 0  # NLPs the mission had to build (0 once all are prepared)


class _Throttle:
    """Rate limit for repeated log lines, by key (wall time)."""

    def __init__(self, wall: Callable[[], float]) -> None:
        self._wall = wall
        self._last: dict[str, float] = {}

    def ready(self, key: str, period_s: float = ERROR_LOG_PERIOD_S) -> bool:
        now = self._wall()
        last = self._last.get(key)
        if last is not None and now - last < period_s:
            return False
        self._last[key] = now
        return True


def minimum_mission_time_s(start_m: np.ndarray, mission: Mission, cfg: Config) -> float:
    """Return a lower bound [s] on the time of any flight from rest at start through the mission to rest.

    The polyline through the targets is the shortest path; no acceleration exceeds
    ``a = F_max / m + g``, and covering a distance L from rest to rest at |accel| <= a
    takes at least ``2 sqrt(L / a)``.
    """
    points = np.vstack([np.reshape(start_m, (1, 3)), mission.targets()])
    length_m = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
    accel = cfg.limits.thrust_max_n / cfg.vehicle.mass_kg + cfg.vehicle.gravity_mps2
    return 2.0 * math.sqrt(length_m / accel)


def same_mission(a: Mission | None, b: Mission | None) -> bool:
    """Return True when two missions have the same waypoints, final point and final yaw."""
    if a is None or b is None:
        return False
    return (
        np.array_equal(np.reshape(a.waypoints_m, (-1, 3)), np.reshape(b.waypoints_m, (-1, 3)))
        and np.array_equal(a.final_position_m, b.final_position_m)
        and float(a.final_yaw_rad) == float(b.final_yaw_rad)
    )


def seconds_text(t_s: float) -> str:
    """Return a time [s] to the microsecond (9 significant digits would cut a ROS time to 10 s)."""
    return f"{t_s:.6f}" if math.isfinite(t_s) else "nan"


def _finite_plan(plan: Trajectory | None) -> bool:
    return plan is None or bool(
        np.all(np.isfinite(plan.states))
        and np.all(np.isfinite(plan.controls))
        and np.all(np.isfinite(plan.durations_s))
    )


class PlannerRuntime:
    """The planner between its inputs and its outputs: missions, odometry, cycles, setpoints.

    Public API: ``start`` / ``close``; inputs ``on_odometry``, ``on_odometry_invalid``,
    ``submit_mission``, ``set_conflict``, ``update_settings``; commands ``hold``,
    ``resume``, ``cancel`` (each a :class:`VerbAnswer`); outputs ``setpoint``
    (realtime, None means "publish nothing"), ``answer_step`` (lockstep),
    ``run_cycle`` / ``request_cycle`` (a cycle's :class:`CycleOutput` goes to
    ``publish``); read-only ``controller``, ``mission_id``, ``latest``, ``law``,
    ``counters``.

    Parameters
    ----------
    cfg : Config
        Vehicle, limits and MPC settings.
    settings : RuntimeSettings
        Clock mode, odometry timeout, latency compensation, door limits.
    clock : callable, optional
        Controller time now [s]; the solver and builder threads read it (realtime).
    publish : callable, optional
        Receives every :class:`CycleOutput` the solver thread produces.
    log : Log, optional
        Log lines (default: the ``vhmpc.planner`` Python logger).
    epoch_s : float
        Added to controller times in reports (the node's ROS time of controller time 0).
    wall : callable
        Monotonic wall clock [s] for rate limits and setpoint gaps.
    """

    def __init__(
        self,
        cfg: Config,
        settings: RuntimeSettings,
        clock: Callable[[], float] | None = None,
        publish: Callable[[CycleOutput], None] | None = None,
        log: Log | None = None,
        epoch_s: float = 0.0,
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self._clock = clock
        self._publish = publish
        self._log: Log = log if log is not None else logging.getLogger("vhmpc.planner")
        self._epoch_s = epoch_s
        self._wall = wall
        self._throttle = _Throttle(wall)
        self._lock = threading.Lock()
        self._cycle_token = threading.Lock()
        self._closing = False
        # ---- guarded by _lock
        self._settings = settings
        self._latest: Measurement | None = None
        self._observations: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            maxlen=OBSERVATION_BUFFER
        )
        self._odom_error: str | None = None
        self._requested: _Request | None = None  # accepted, not built yet
        self._building: _Request | None = None  # in the builder's hands
        self._ready: _Ready | None = None  # built, starts at the next cycle
        self._last_accepted: Mission | None = None  # what a re-published mission is compared with
        self._last_id = 0  # mission numbers: unique and increasing
        self._duplicate_logged = False
        self._rejections: list[Status] = []  # refused after the door, not reported yet
        self._last_rejection = ""
        self._conflict: str | None = None
        self._graph_settled = False
        self._yielding = False  # a conflict found us idle: leave the command topic to the other
        self._needs_replan = False  # odometry (or the command topic) was lost: replan before commanding
        self._idle_hold: np.ndarray | None = None  # where the vehicle is held before any mission
        self._held: np.ndarray | None = None  # hold(): the point hovered at, the mission kept
        self._restart_requested = False  # resume(): the next cycle plans cold from where it is
        self._cancel_requested = False  # cancel(): the next cycle drops the controller's mission
        self._suspended = False  # suspend(): no cycle, no setpoint, no lockstep answer until wake()
        self._door_closed: str | None = None  # close_door(): why every mission is refused
        self._tick_wall_s: float | None = None
        self._tick_gap_max_s = 0.0
        self._blind_since_s: float | None = None
        self._blind_what: set[str] = set()  # what the blind spell was for: odometry, a stalled stream
        self._stall_wall_s: float | None = None  # wall time of the latest tick over command_stall_s late
        self._stall_gap_s = 0.0
        self._gap_s = 0.0  # how long the latest odometry gap lasted [s]
        # The link: how old odometry arrives (the setpoints' lead) and the setpoints sent, by apply time.
        self._link = LinkDelayEstimate()
        self._link_slow = False  # the link delay is past link_delay_max_s (until well back under it)
        self._sent = SentSetpoints()
        self._gap_logs: list[float] = []  # lockstep gaps not logged yet
        self._errors: list[str] = []  # faults since the last report (exceptions, fallbacks, restarts)
        self.counters: collections.Counter[str] = collections.Counter()
        # ---- owned by the cycle thread
        self._controller = VhMpc(cfg)  # no mission: holds hover where the vehicle is
        self._law: CommandLaw = self._controller.command_law()
        self._mission_id = 0
        self._mission_start_s = math.nan
        self._mission_build = (math.nan, 0)  # the flying mission's build: seconds, NLPs built
        self._announced_capture = False
        self._solve_times: collections.deque[float] = collections.deque(maxlen=settings.latency_window)
        self._first_solve_times: collections.deque[float] = collections.deque(maxlen=settings.latency_window)
        self._next_cycle_s = -math.inf
        self._last_answer: tuple[float, np.ndarray] | None = None
        # ---- threads (realtime)
        self._cycle_due = threading.Event()
        self._build_due = threading.Event()
        self._solver_thread: threading.Thread | None = None
        self._builder_thread: threading.Thread | None = None

    # ---- read-only views
    @property
    def controller(self) -> VhMpc:
        """Return the controller flying the current mission (owned by the cycle thread)."""
        return self._controller

    @property
    def mission_id(self) -> int:
        """Return the number of the mission being flown (0: none yet)."""
        return self._mission_id

    @property
    def latest(self) -> Measurement | None:
        """Return the latest valid odometry."""
        with self._lock:
            return self._latest

    @property
    def law(self) -> CommandLaw:
        """Return the command law in effect."""
        with self._lock:
            return self._law

    @property
    def settings(self) -> RuntimeSettings:
        """Return the settings in effect."""
        with self._lock:
            return self._settings

    @property
    def lockstep(self) -> bool:
        """Return True in lockstep mode."""
        return self._settings.lockstep

    def update_settings(self, **changes: object) -> None:
        """Change run-time settings (e.g. odom_timeout_s, latency_compensation)."""
        with self._lock:
            self._settings = dataclasses.replace(self._settings, **changes)

    # ---- threads
    def start(self) -> None:
        """Start the solver and builder threads (realtime mode; lockstep needs none)."""
        if self.lockstep:
            return
        self._solver_thread = self._spawn(self._solve_loop, "vhmpc_solver")
        self._builder_thread = self._spawn(self._build_loop, "vhmpc_builder")

    def _spawn(self, target: Callable[[], None], name: str) -> threading.Thread:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        return thread

    def request_cycle(self) -> None:
        """Ask the solver thread for a cycle now (the node's cycle timer calls this)."""
        self._cycle_due.set()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the threads and wait (bounded) for a running cycle."""
        self._closing = True
        self._cycle_due.set()
        self._build_due.set()
        for thread in (self._solver_thread, self._builder_thread):
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=timeout_s)
        if self._cycle_token.acquire(timeout=timeout_s):
            self._cycle_token.release()

    def _solve_loop(self) -> None:
        while not self._closing:
            if not self._cycle_due.wait(timeout=THREAD_WAIT_S):
                continue
            self._cycle_due.clear()
            output = self.run_cycle(self._clock())
            if output is not None and self._publish is not None and not self._closing:
                try:
                    self._publish(output)
                except Exception as exc:  # noqa: BLE001 - a failed publish must not stop the solver
                    self._error_once("publish", f"publishing a cycle's output failed: {exc!r}")

    def _build_loop(self) -> None:
        while not self._closing:
            if not self._build_due.wait(timeout=THREAD_WAIT_S):
                continue
            self._build_due.clear()
            while not self._closing and self.build_pending():
                pass

    def build_pending(self) -> bool:
        """Build the requested mission in this thread; return False if none was requested.

        The builder thread calls this; a built mission starts at the next cycle. One
        superseded while it was being built is dropped (the newer one is built next).
        """
        with self._lock:
            request, self._requested = self._requested, None
            self._building = request
        if request is None:
            return False
        ready = self._build(request)
        with self._lock:
            current = self._building is request  # cancel() forgets the mission being built
            self._building = None
            if ready is not None and self._requested is None and current:
                self._ready = ready
        return True

    def _watch_threads(self) -> None:
        """Restart a solver or builder thread that died (it never should), and say so."""
        if self._closing:
            return
        for attr, target, name in (
            ("_solver_thread", self._solve_loop, "vhmpc_solver"),
            ("_builder_thread", self._build_loop, "vhmpc_builder"),
        ):
            thread = getattr(self, attr)
            if thread is not None and not thread.is_alive():
                with self._lock:
                    self.counters["thread_restarts"] += 1
                    self._law = self._brake_law()
                    self._errors.append(f"{name} thread died and was restarted")
                self._log.error(
                    f"{name} thread died; restarted (restart {self.counters['thread_restarts']}); "
                    "braking in place until the next plan"
                )
                setattr(self, attr, self._spawn(target, name))
                if attr == "_builder_thread":
                    self._build_due.set()

    # ---- inputs
    def on_odometry(self, t_s: float, x: np.ndarray) -> None:
        """Take one valid odometry sample (controller time [s], state (12,))."""
        x = np.array(x, dtype=float)
        with self._lock:
            self._odom_error = None
            previous = self._latest
            if not self._settings.lockstep and self._clock is not None:
                self._link.observe(t_s, self._clock())  # realtime: how old the odometry arrives
            if previous is None or t_s > previous.t_s + STAMP_EPS_S:  # not a repeat or out of order
                gap_s = t_s - previous.t_s if previous is not None else 0.0
                if previous is not None and not self._settings.lockstep:
                    self._check_flown(previous, t_s, x)
                if self._settings.lockstep and gap_s > self._settings.odom_timeout_s:
                    # Simulated time went on without odometry (dropped on the way): the autopilot
                    # held the vehicle meanwhile. Brake where it is now and replan at once.
                    self.counters["odom_losses"] += 1
                    self._gap_s = gap_s
                    self._needs_replan = True
                    self._latest = Measurement(t_s, x)
                    self._resume_law(self._latest)
                    self._gap_logs.append(gap_s)
                self._latest = Measurement(t_s, x)
                self._observations.append((t_s, x))
                if self._idle_hold is None:
                    self._idle_hold = brake_state(x)
                    if self._law.phase is Phase.IDLE:
                        self._law = dataclasses.replace(self._law, hold_state=self._idle_hold)

    def _check_flown(self, previous: Measurement, t_s: float, x: np.ndarray) -> None:
        """Forget the setpoints sent when odometry shows the vehicle did not fly them; call under _lock.

        Realtime: the body rates measured at t are compared with those predicted from the previous
        sample under the setpoints sent for that interval. Past half a full-torque step (plus
        0.2 rad/s) apart, something else flew the vehicle (its autopilot's failsafe, during a
        stalled stream): predicting on with those setpoints imagines a rotation the vehicle never
        made, and the feedback then fights it with saturated torques that it does fly once the
        autopilot hands back (that overturned a starved flight at rest). Predictions then start
        from the odometry under the law alone until the next setpoints are sent.
        """
        span_s = t_s - previous.t_s
        if span_s > CHECK_FLOWN_MAX_SPAN_S or self._sent.held_at(previous.t_s) is None:
            return
        command = self._sent.then(self._law.command, SETPOINT_STEP_S)
        predicted = predict_state(command, self.cfg.vehicle, previous.x, previous.t_s, t_s)
        limits, vehicle = self.cfg.limits, self.cfg.vehicle
        alpha = limits.torque_xy_max_nm / max(vehicle.inertia_xx_kgm2, vehicle.inertia_yy_kgm2)
        if np.linalg.norm(x[9:12] - predicted[9:12]) > 0.5 * alpha * span_s + CHECK_FLOWN_RATE_RADPS:
            self._sent.forget()
            self.counters["unflown_setpoints"] += 1

    def _log_gaps(self) -> None:
        with self._lock:
            gaps, self._gap_logs = self._gap_logs, []
        for gap_s in gaps:
            self._log.error(f"no odometry for {gap_s:.2f} s (simulated time): braking in place, replanning")

    def on_odometry_invalid(self, t_s: float, reason: str) -> None:
        """Take a rejected odometry sample: stop commanding until a valid one arrives."""
        with self._lock:
            self._odom_error = reason
            self.counters["odom_errors"] += 1
        if self._throttle.ready("odom_invalid"):
            self._log.error(f"odometry rejected: {reason}")

    def submit_mission(self, mission: Mission) -> MissionAnswer:
        """Check a mission at the door; an accepted one replaces the flying one at a later cycle.

        Refused with a reason (the flying mission kept): more poses than
        ``max_waypoints``, a pose farther than ``workspace_radius_m`` from the odom
        origin, or a lower bound on its flight time above ``max_mission_time_s``.
        Identical to the latest accepted mission: nothing changes (logged once).
        """
        n_poses = mission.targets().shape[0]
        with self._lock:
            settings = self._settings
            latest = self._latest
            self.counters["missions_received"] += 1
        reason = self._door_problem(mission, n_poses, settings, latest)
        if reason is not None:
            return self._reject(reason)
        with self._lock:
            if same_mission(mission, self._last_accepted):
                self.counters["missions_duplicate"] += 1
                pending = self._requested or self._building
                mid = pending.mission_id if pending else (self._ready.mission_id if self._ready else None)
                mid = mid if mid is not None else self._mission_id
                first = not self._duplicate_logged
                self._duplicate_logged = True
                answer = MissionAnswer(Verdict.DUPLICATE, mid, "identical to the latest mission")
            else:
                self._last_id += 1
                self._requested = _Request(mission, self._last_id)
                self._ready = None  # a built, not yet started mission is superseded
                self._last_accepted = mission
                self._duplicate_logged = False
                self.counters["missions_accepted"] += 1
                answer = MissionAnswer(Verdict.ACCEPTED, self._last_id)
                first = False
        if answer.verdict is Verdict.DUPLICATE:
            if first:
                self._log.info(
                    f"waypoint list identical to mission {answer.mission_id}: ignored "
                    "(further copies are ignored without a log line)"
                )
            return answer
        final = np.round(mission.final_position_m, 3).tolist()
        self._log.info(
            f"mission {answer.mission_id} received: {n_poses - 1} waypoints, final rest point {final} m"
        )
        if not self.lockstep:
            self._build_due.set()
        return answer

    def _door_problem(
        self, mission: Mission, n_poses: int, settings: RuntimeSettings, latest: Measurement | None
    ) -> str | None:
        with self._lock:
            closed = self._door_closed
        if closed is not None:
            return closed
        if n_poses > settings.max_waypoints:
            return f"{n_poses} poses, more than max_waypoints = {settings.max_waypoints}"
        targets = mission.targets()
        radius = np.linalg.norm(targets, axis=1)
        far = np.flatnonzero(radius > settings.workspace_radius_m)
        if far.size:
            i = int(far[0])
            return (
                f"poses[{i}] is {radius[i]:.4g} m from the odom origin, outside the workspace "
                f"(workspace_radius_m = {settings.workspace_radius_m:g})"
            )
        start = latest.x[0:3] if latest is not None else np.zeros(3)
        t_min = minimum_mission_time_s(start, mission, self.cfg)
        if t_min > settings.max_mission_time_s:
            return (
                f"the mission needs at least {t_min:.0f} s of flight, more than "
                f"max_mission_time_s = {settings.max_mission_time_s:g}"
            )
        return None

    def _reject(self, reason: str, mission_id: int | None = None) -> MissionAnswer:
        """Refuse a mission: count it, log it, and return its diagnostics."""
        with self._lock:
            self.counters["missions_rejected"] += 1
            self._last_rejection = reason
            flying = self._law.phase is Phase.FLYING
            values = {
                "missions_received": self.counters["missions_received"],
                "missions_rejected": self.counters["missions_rejected"],
                "mission_id": self._mission_id,
                "reason": reason,
            }
        keep = f"mission {self._mission_id} keeps flying" if flying else "no mission change"
        what = "waypoint list" if mission_id is None else f"mission {mission_id}"
        message = f"{what} rejected: {reason}; {keep}"
        self._log.error(message)
        status = Status(Level.ERROR, message, values)
        return MissionAnswer(Verdict.REJECTED, self._mission_id, reason, status)

    def reject_waypoints(self, reason: str) -> MissionAnswer:
        """Refuse a waypoint message the adapter could not read (counted as received)."""
        with self._lock:
            self.counters["missions_received"] += 1
        return self._reject(reason)

    def set_conflict(self, reason: str | None, settled: bool = True) -> None:
        """Report another publisher on the command topic (None: it is gone).

        ``settled``: the graph has been watched long enough for discovery to show
        another commander (before that, with ``await_graph``, nothing is commanded).

        A planner that is idle when it sees one stops commanding while the conflict
        lasts (the other one was there first or is flying); one that is flying a
        mission keeps flying it. Both say so in their diagnostics.
        """
        with self._lock:
            self._graph_settled = self._graph_settled or settled
            onset = reason is not None and self._conflict is None
            over = reason is None and self._conflict is not None
            self._conflict = reason
            if onset:
                self._yielding = self._law.phase is Phase.IDLE
            yielding = self._yielding
            if over:
                if self._yielding and self._law.phase is Phase.FLYING:
                    self._law = self._brake_law()  # until the next cycle plans from here
                    self._needs_replan = True
                self._yielding = False
        if onset:
            keep = f"keeping mission {self._mission_id} flying"
            what = "not commanding while it lasts" if yielding else keep
            self._log.error(f"{reason}: {what}")
        elif over:
            self._log.info("the command topic has no other publisher any more")
            self.request_cycle()

    # ---- commands (the planner's hold / resume / cancel services)
    def hold(self) -> VerbAnswer:
        """Stop and hover where the vehicle is, keeping the mission (``resume`` goes on with it)."""
        with self._lock:
            latest = self._latest
            if latest is None:
                return VerbAnswer(False, "no odometry yet: nothing to hold")
            if self._held is not None:
                at = np.round(self._held[0:3], 2).tolist()
                return VerbAnswer(True, f"already holding at {at} m; mission {self._mission_id} kept")
            self._held = brake_state(latest.x)
            self._law = self._hold_law(self._held)
            mission = self._mission_id
        at = np.round(latest.x[0:3], 2).tolist()
        kept = f"mission {mission} kept, resume goes on with it" if mission else "no mission flying"
        message = f"holding at {at} m: {kept}"
        self._log.info(f"hold: {message}")
        return VerbAnswer(True, message)

    def resume(self) -> VerbAnswer:
        """End a hold: the next cycle replans the mission from the current state."""
        with self._lock:
            if self._held is None:
                return VerbAnswer(False, "not holding: nothing to resume")
            self._held = None
            self._restart_requested = True
            self._needs_replan = True  # lockstep: the next step runs the cycle
            self._law = self._brake_law()  # brake in place until that cycle's plan
            latest, mission = self._latest, self._mission_id
        self.request_cycle()
        at = np.round(latest.x[0:3], 2).tolist() if latest is not None else "?"
        message = (
            f"resumed mission {mission}: replanning from {at} m" if mission else "resumed: no mission to fly"
        )
        self._log.info(f"resume: {message}")
        return VerbAnswer(True, message)

    def cancel(self) -> VerbAnswer:
        """Drop the mission (and any waiting to start) and hover where the vehicle is."""
        with self._lock:
            latest = self._latest
            pending = [r.mission_id for r in (self._requested, self._building, self._ready) if r is not None]
            flying = self._law.phase is Phase.FLYING or self._held is not None
            if not pending and not flying:
                return VerbAnswer(False, "no mission flying or waiting: nothing to cancel")
            self._requested = self._building = self._ready = None
            self._last_accepted = None  # the same list published again is a new mission
            self._held = None
            self._cancel_requested = True
            self._needs_replan = True
            if latest is not None:
                self._idle_hold = brake_state(latest.x)
                self._law = self._hold_law(self._idle_hold)
            mission = self._mission_id
        self.request_cycle()
        at = np.round(latest.x[0:3], 2).tolist() if latest is not None else "?"
        dropped = [f"mission {mission}"] if flying and mission else []
        dropped += [f"mission {m} (waiting)" for m in pending]
        if dropped:
            message = f"cancelled {', '.join(dropped)}: hovering at {at} m"
        else:  # a hold or a brake with no mission: it becomes the idle hover
            message = f"no mission to cancel: hovering at {at} m"
        self._log.info(f"cancel: {message}")
        return VerbAnswer(True, message)

    def _hold_law(self, point: np.ndarray) -> CommandLaw:
        """Return the hover LQR toward a hold point (level, motionless); call under _lock."""
        return dataclasses.replace(
            self._law, phase=Phase.IDLE, source=CommandSource.HOVER, plan=None, hold_state=point.copy()
        )

    def _drop_mission(self, ctrl: VhMpc) -> VhMpc:
        """Replace the controller by one with no mission, keeping its built NLPs (cycle thread)."""
        idle = VhMpc(self.cfg)
        idle.reuse_solvers(ctrl)
        self._controller = idle
        return idle

    # ---- setpoints
    def _odom_problem(self, now_s: float) -> str | None:
        """Return why the latest odometry cannot be used (None if it can); call under _lock."""
        if self._odom_error is not None:
            return f"odometry invalid ({self._odom_error})"
        if self._latest is None:
            return "no odometry yet"
        age = now_s - self._latest.t_s
        timeout = self._settings.odom_timeout_s
        if not self._settings.lockstep and age > timeout:
            return f"odometry stale ({age:.3f} s old, timeout {timeout:g} s)"
        return None

    def _link_problem(self) -> str | None:
        """Return why the link is too slow to fly over (None if it is not); call under _lock.

        Realtime: the median age of odometry on arrival is the link's one-way delay, and a
        setpoint takes as long back. Past ``link_delay_max_s`` the attitude feedback through
        the link comes too late: over 200 ms each way the planner, still commanding, overturned
        the vehicle, where the autopilot's own failsafe holds it upright.
        """
        limit = self._settings.link_delay_max_s
        if self._settings.lockstep or self._link.samples == 0:
            return None
        one_way = self._link.one_way_s()
        # Back only well under the limit: at the limit itself the planner stopped and resumed
        # every few tenths of a second (100 ms one way on a loaded machine, 150 ms measured).
        self._link_slow = one_way > (LINK_RESUME_FRACTION * limit if self._link_slow else limit)
        if not self._link_slow:
            return None
        return (
            f"link too slow (odometry arrives {one_way * 1e3:.0f} ms old, median of the last "
            f"{self._link.samples}; limit {limit * 1e3:.0f} ms): its feedback comes too late to "
            "stabilise the vehicle"
        )

    def _resume_law(self, latest: Measurement) -> CommandLaw:
        """Return the law to apply as odometry comes back after a gap; call under _lock."""
        law = self._law
        if law.phase is Phase.IDLE:
            self._idle_hold = brake_state(latest.x)  # hold where the gap left the vehicle
            self._law = dataclasses.replace(law, hold_state=self._idle_hold)
            self._needs_replan = False
        elif law.phase is Phase.CAPTURED:
            self._needs_replan = False
        else:
            self._law = self._brake_law()
        return self._law

    def _brake_law(self) -> CommandLaw:
        """Return the safe fallback: the hover LQR braking where the vehicle is."""
        return dataclasses.replace(
            self._law, phase=Phase.FLYING, source=CommandSource.HOVER, plan=None, hold_state=None
        )

    def setpoint(self, now_s: float) -> np.ndarray | None:
        """Return the setpoint computed at time now [s] (see :meth:`setpoint_at`), or None."""
        return self.setpoint_at(now_s)[1]

    def lead_s(self) -> float:
        """Return how far ahead of now setpoints are stamped: the odometry's one-way delay + margin.

        Realtime with latency compensation only (0 otherwise): the link back is assumed as slow
        as the odometry's way here, and the vehicle applies a setpoint at its stamp.
        """
        with self._lock:
            on = not self._settings.lockstep and self._settings.latency_compensation
            return self._link.lead_s() if on else 0.0

    def _feedback_delay_s(self) -> float:
        """Return the one-way delay a plan must allow for: the link's in realtime, none in lockstep."""
        return 0.0 if self.lockstep else self.link_delay_s()

    def link_delay_s(self) -> float:
        """Return the median age of odometry on arrival [s] (realtime; 0 before any)."""
        with self._lock:
            return self._link.one_way_s()

    def setpoint_at(self, now_s: float) -> tuple[float, np.ndarray | None]:
        """Return (the time it applies, the setpoint) computed at time now [s]; None: publish nothing.

        The first of :meth:`setpoint_schedule` with no setpoints ahead.
        """
        schedule = self.setpoint_schedule(now_s, ahead_s=0.0)
        return schedule[0] if schedule else (now_s, None)

    def setpoint_schedule(self, now_s: float, ahead_s: float | None = None) -> list[tuple[float, np.ndarray]]:
        """Return the setpoints to send at time now [s]: (the time each applies, u), in time order.

        The first is the setpoint for ``now + lead_s()`` described below; then, every
        10 ms for ``ahead_s`` (default: the ``command_ahead_s`` setting; realtime only),
        the law's command for the state predicted under the ones before it. Sent at once
        and held by the vehicle until their stamps, they keep it flown at 100 Hz through a
        stall of this process up to ``ahead_s`` (a starved CPU), where one setpoint would
        hold its torque for the whole stall (that swung the attitude into a flip). Empty:
        publish nothing.

        The first setpoint applies at ``now + lead_s()``: it is the law's command for the state
        predicted from the latest odometry (stamped when measured) to that time, under the
        setpoints already sent until they run out and the law after.

        Nothing: no odometry yet, odometry stale or invalid (the autopilot's failsafe
        takes over), or leaving the command topic to another planner. When odometry
        comes back the vehicle brakes in place (hover LQR, closed loop) until a cycle
        has replanned from where it is; idle, it holds where it came back. A command
        that is not finite is replaced by braking in place too (the plan is dropped
        until the next cycle).
        """
        self._watch_threads()
        wall = self._wall()
        with self._lock:
            if self._suspended:
                return []
            if self._tick_wall_s is not None and not self._settings.lockstep:
                gap = wall - self._tick_wall_s
                self._tick_gap_max_s = max(self._tick_gap_max_s, gap)
            else:
                gap = 0.0
            self._tick_wall_s = wall
            odom_problem = self._odom_problem(now_s)
            link_problem = None if odom_problem is not None else self._link_problem()
            problem = odom_problem or link_problem or self._stall_problem(wall, gap)
            latest, law = self._latest, self._law
            back_after_s = None
            if problem is not None and latest is not None:
                self._needs_replan = True
                if self._blind_since_s is None:
                    self._blind_since_s = now_s
                    self._blind_what = set()
                if odom_problem is not None:
                    what, counter = "odometry", "odom_losses"
                elif link_problem is not None:
                    what, counter = "link", "link_too_slow"
                else:
                    what, counter = "setpoint stream", "stream_stalls"
                if what not in self._blind_what:  # each cause counted once a spell, whichever came first
                    self._blind_what.add(what)
                    self.counters[counter] += 1
            elif problem is None and self._blind_since_s is not None:
                back_after_s = now_s - self._blind_since_s
                self._gap_s = back_after_s
                self._blind_since_s = None
                law = self._resume_law(latest)
            yielding = self._yielding or (self._settings.await_graph and not self._graph_settled)
        if back_after_s is not None:
            what = "braking in place until the replan" if law.phase is Phase.FLYING else "holding"
            if "odometry" in self._blind_what:
                back = "odometry back"
            elif "link" in self._blind_what:
                back = "link fast enough again"
            else:
                back = "setpoint stream on time again"
            self._log.info(f"{back} after {back_after_s:.2f} s: {what}")
            self.request_cycle()
        if gap > SETPOINT_GAP_WARN_S and self._throttle.ready("gap"):
            self._log.warning(f"setpoint stream stalled for {gap * 1e3:.0f} ms")
        if latest is None:
            return []
        if problem is not None:
            if self._throttle.ready("blind"):
                self._log.error(f"{problem}: not commanding (the autopilot's failsafe holds the vehicle)")
            return []
        if yielding:
            return []
        t_apply = now_s + self.lead_s()
        try:
            x = self._predicted(law, latest, t_apply)
            u = law.command(t_apply, x)
        except Exception as exc:  # noqa: BLE001 - a broken law must not stop the stream
            u, why = None, f"command raised {exc!r}"
        else:
            why = "command not finite"
        if u is None or not np.all(np.isfinite(u)):
            u = self._command_fallback(now_s, latest, law, why)
            if u is None:
                return []
            with self._lock:
                self._sent.record(now_s, u)
            return [(now_s, u)]
        if ahead_s is None:
            ahead_s = 0.0 if self._settings.lockstep else self._settings.command_ahead_s
        schedule = [(t_apply, u)] + self._ahead(law, t_apply, x, u, ahead_s)
        with self._lock:
            for t_s, u_s in schedule:
                self._sent.record(t_s, u_s)
        return schedule

    def _stall_problem(self, wall_s: float, gap_s: float) -> str | None:
        """Return why this process may not command now its ticks come late (None if it may); under _lock.

        Realtime: a tick ``command_stall_s`` after the previous one means the process was starved
        of CPU; its setpoints then act on feedback too old to stabilise the attitude (a starved
        flight overturned that way under its own command), so it stops until its ticks have been
        on time for ``command_resume_s`` and the autopilot's failsafe holds the vehicle meanwhile.
        A slow link does not trigger this (its delay is in the stamps, not between ticks).
        """
        settings = self._settings
        if settings.lockstep:
            return None
        if gap_s > settings.command_stall_s:
            self._stall_wall_s, self._stall_gap_s = wall_s, gap_s
        if self._stall_wall_s is None or wall_s - self._stall_wall_s >= settings.command_resume_s:
            self._stall_wall_s = None
            return None
        return (
            f"setpoint stream stalled ({self._stall_gap_s * 1e3:.0f} ms between ticks, limit "
            f"{settings.command_stall_s * 1e3:.0f} ms: this process is starved of CPU); resuming once "
            f"on time for {settings.command_resume_s:g} s"
        )

    def _ahead(
        self, law: CommandLaw, t_s: float, x: np.ndarray, u: np.ndarray, ahead_s: float
    ) -> list[tuple[float, np.ndarray]]:
        """Return the law's setpoints every 10 ms after (t_s, x, u) for ahead_s [s], on the nominal model.

        Stops at the first one that is not finite (the stream then relies on those before it).
        """
        out = []
        for k in range(1, int(math.floor(ahead_s / SETPOINT_STEP_S + 1e-9)) + 1):
            x = rk4_step(x, u, SETPOINT_STEP_S, self.cfg.vehicle)
            t_k = t_s + k * SETPOINT_STEP_S
            try:
                u = law.command(t_k, x)
            except Exception:  # noqa: BLE001 - the setpoints so far are still good
                break
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
                break
            out.append((t_k, u))
        return out

    def _predicted(self, law: CommandLaw, latest: Measurement, t_s: float) -> np.ndarray:
        """Return the state predicted from the latest odometry to t under the setpoints sent, then law."""
        if t_s <= latest.t_s + STAMP_EPS_S:
            return latest.x
        with self._lock:
            command = self._sent.then(law.command, SETPOINT_STEP_S)
        return predict_state(command, self.cfg.vehicle, latest.x, latest.t_s, t_s)

    def _command_fallback(
        self, now_s: float, latest: Measurement, law: CommandLaw, why: str
    ) -> np.ndarray | None:
        brake = self._brake_law()
        with self._lock:
            self.counters["command_fallbacks"] += 1
            if self._law is law:
                self._law = brake
            self._errors.append(f"{why}: braking in place")
        if self._throttle.ready("command_fallback"):
            self._log.error(f"{why} at t = {now_s:.3f} s: braking in place (hover LQR) until the next plan")
        u = brake.command(now_s, latest.x)
        return u if np.all(np.isfinite(u)) else None

    def answer_step(self, t_s: float) -> StepAnswer:
        """Lockstep: return the answer to the odometry step at t (given to ``on_odometry`` first).

        Never before the first mission (simulated time starts with it); a step the
        plant sends again gets the same answer; on a cycle boundary the cycle runs
        first, from the measured state (no simulated time passes during the solve).
        """
        with self._lock:
            started = self._last_id > 0 and not self._suspended
            pending = self._requested is not None
            waiting = self._needs_replan
        self._log_gaps()
        if not started:
            return StepAnswer(None, None)
        if self._last_answer is not None:
            t_last, u_last = self._last_answer
            if abs(t_s - t_last) <= STAMP_EPS_S:
                return StepAnswer(u_last, None)  # the first answer may have been lost
            if t_s < t_last:
                return StepAnswer(None, None)
        output = None
        if pending or waiting or t_s >= self._next_cycle_s - STAMP_EPS_S:
            output = self.run_cycle(t_s)
        u = self.setpoint(t_s)
        if u is not None:
            self._last_answer = (t_s, u)
        return StepAnswer(u, output)

    # ---- MPC cycle
    def run_cycle(self, now_s: float) -> CycleOutput | None:
        """Run one MPC cycle at controller time now [s]; None if closing or one is running.

        Never raises: an exception is logged with its traceback, counted, and the
        vehicle brakes in place until a later cycle plans again.
        """
        if self._closing or self.suspended or not self._cycle_token.acquire(blocking=False):
            return None
        try:
            return self._cycle(now_s)
        finally:
            self._cycle_token.release()

    def _cycle(self, now_s: float) -> CycleOutput:
        with self._lock:
            observations = list(self._observations)
            self._observations.clear()
            problem = self._odom_problem(now_s) or self._link_problem()
            request = self._requested if self.lockstep else None
            if request is not None:
                self._requested = None
            replan = self._needs_replan
            gap_s = self._gap_s if replan else 0.0
            losses = self.counters["odom_losses"]
            cancel, self._cancel_requested = self._cancel_requested, False
            restart, self._restart_requested = self._restart_requested, False
        report: CycleReport | None = None
        latency = 0.0
        refused = False  # a built mission refused at its first solve: the flying one goes on
        ctrl = self._controller
        try:
            if cancel:
                ctrl = self._drop_mission(ctrl)
            elif restart:
                ctrl.restart()  # the plan from before the hold is no warm start for where it is now
            for t, x in observations:
                ctrl.observe(t, x)
            if request is not None:  # lockstep: build inline
                ready = self._build(request)
                with self._lock:
                    self._ready = ready if self._requested is None else None
            with self._lock:
                # Realtime: a mission starts only once setpoints may flow (its plan starts now).
                # Lockstep: simulated time waits for the answers anyway.
                settings = self._settings
                unsettled = settings.await_graph and not self._graph_settled and not settings.lockstep
                ready = self._ready if problem is None and not unsettled else None
                self._ready = None if ready is not None else self._ready
                held = self._held is not None and ready is None
                if ready is not None:
                    self._held = None  # a new mission is a new command: the hold ends
            if ready is not None:
                report, latency = self._start_mission(now_s, ready)
                refused = report is None
            elif held:
                pass  # holding: no new plan until resume()
            elif ctrl.phase is Phase.FLYING and problem is None:
                if gap_s > self.cfg.mpc.plan_max_age_s:
                    ctrl.restart()  # the plan from before the gap is no warm start for where it is now
                # A cold solve (after a restart or a refused plan) takes as long as a mission's
                # first: expecting a warm one's latency made every cold replan after a refused
                # plan late, and refused again, for ever (over a 20 ms / 5 % link).
                cold = ctrl.solves_cold
                t0, x0, latency = self._plan_start(now_s, first=cold)
                ctrl.set_link_delay(self._feedback_delay_s())
                report = ctrl.cycle(t0, x0)
                self._record(report, first=cold)
                self._refuse_late_plan(ctrl, report, t0)
            elif ctrl.phase is Phase.FLYING:
                self._count("odom_fallbacks")
            law = self._checked_law(self._controller)
        except Exception as exc:  # noqa: BLE001 - a bug in a cycle must not end the planner
            law = self._cycle_exception(now_s, exc)
        with self._lock:
            if self.counters["odom_losses"] != losses:
                law = self._brake_law()  # odometry was lost during the cycle: its plan is from before
            elif refused and replan:
                law = self._brake_law()  # the flying mission was not replanned: brake until it is
            elif problem is None:
                self._needs_replan = False
            if self._held is not None:
                law = self._hold_law(self._held)
            self._law = law
            rejections, self._rejections = self._rejections, []
        if replan and not self._needs_replan:
            self._log.info(f"replanned from the current state at t = {now_s:.3f} s")
        self._next_cycle_s = now_s + self.cfg.mpc.cycle_period_s
        return self._output(now_s, report, problem, latency, rejections)

    def _refuse_late_plan(self, ctrl: VhMpc, report: CycleReport, t0_s: float) -> None:
        """Realtime: do not fly a plan handed over ``plan_late_s`` after the start it was solved for.

        The plan starts where the vehicle was predicted to be at ``t0_s``; a solve that took that
        much longer than expected (the process starved of CPU) hands over a plan whose state at
        "now" is a manoeuvre the vehicle never began. Tracking it from where the vehicle is
        overturned it; braking in place and planning cold from there does not.
        """
        settings = self._settings
        if settings.lockstep or not settings.latency_compensation or self._clock is None:
            return
        if report.source is not CommandSource.SOLVED or ctrl.plan is None:
            return
        late_s = self._clock() - t0_s
        if late_s <= settings.plan_late_s:
            return
        ctrl.abandon_plan()
        with self._lock:
            self.counters["late_plans"] += 1
            self._errors.append(f"plan handed over {late_s * 1e3:.0f} ms after its start: braking in place")
        if self._throttle.ready("late_plan"):
            self._log.error(
                f"plan handed over {late_s * 1e3:.0f} ms after its start (limit {settings.plan_late_s:g} s; "
                f"solve {report.solve_time_s * 1e3:.0f} ms): not flown, braking in place and planning cold "
                f"from where the vehicle is ({self.counters['late_plans']} so far)"
            )

    def _checked_law(self, ctrl: VhMpc) -> CommandLaw:
        """Return the controller's law, the idle hold point filled in; the brake law if its plan is broken."""
        law = ctrl.command_law()
        if law.phase is Phase.IDLE and self._idle_hold is not None:
            law = dataclasses.replace(law, hold_state=self._idle_hold)
        if not _finite_plan(law.plan):
            with self._lock:
                self.counters["nonfinite_plans"] += 1
                self._errors.append("the new plan is not finite: braking in place")
            if self._throttle.ready("nonfinite_plan"):
                self._log.error("the controller returned a plan that is not finite: braking in place")
            return dataclasses.replace(law, phase=Phase.FLYING, source=CommandSource.HOVER, plan=None)
        return law

    def _cycle_exception(self, now_s: float, exc: Exception) -> CommandLaw:
        text = "".join(traceback.format_exception(exc)).rstrip()
        with self._lock:
            self.counters["cycle_exceptions"] += 1
            self._errors.append(f"cycle raised {exc!r}: braking in place")
            law = self._brake_law()
        if self._throttle.ready("cycle_exception"):
            self._log.error(
                f"MPC cycle at t = {now_s:.3f} s raised {exc!r} "
                f"(exception {self.counters['cycle_exceptions']}); "
                f"braking in place until a cycle plans again\n{text}"
            )
        return law

    def _expected_latency_s(self, first: bool) -> float:
        times = self._first_solve_times if first else self._solve_times
        return float(np.median(times)) if times else float(self._settings.initial_latency_s)

    def _plan_start(self, now_s: float, first: bool) -> tuple[float, np.ndarray, float]:
        """Return (start time, initial state, compensated latency) of the next plan."""
        with self._lock:
            meas, law, settings = self._latest, self._law, self._settings
            if self._needs_replan:  # after a gap the autopilot, not this law, held the vehicle
                law = self._brake_law()
        if settings.lockstep or not settings.latency_compensation:
            return meas.t_s, meas.x, 0.0
        # The plan starts when its first setpoint can apply: after the solve, and the link's lead.
        t_start = max(now_s, meas.t_s) + self._expected_latency_s(first) + self.lead_s()
        plan = self._controller.plan
        if plan is not None:  # plan start times never go back, even as the expectation drops
            t_start = max(t_start, plan.t0_s)
        x0 = self._predicted(law, meas, t_start)
        return t_start, x0, t_start - meas.t_s

    def _build(self, request: _Request) -> _Ready | None:
        """Build a mission's controller and every NLP it needs; None (and a rejection) if that fails."""
        start = time.perf_counter()
        try:
            new = VhMpc(self.cfg, request.mission)
            new.reuse_solvers(self._controller)  # the NLPs of as many phases are built already
            built = len(new.problems)
            new.prepare()
            built = len(new.problems) - built
        except Exception as exc:  # noqa: BLE001 - a mission the controller cannot fly is refused
            answer = self._reject(f"cannot be prepared: {exc}", request.mission_id)
            self._forget(request)
            with self._lock:
                self._rejections.append(answer.status)
            return None
        return _Ready(new, request.mission_id, time.perf_counter() - start, built)

    def _forget(self, request: _Request) -> None:
        """After a refusal, compare re-published missions with the one flying again."""
        with self._lock:
            if self._last_accepted is request.mission:
                flying = self._controller.mission
                self._last_accepted = flying
                self._duplicate_logged = False

    def _start_mission(self, now_s: float, ready: _Ready) -> tuple[CycleReport | None, float]:
        """Solve the built mission once (the old plan still flown meanwhile), then swap."""
        new = ready.controller
        if not self.lockstep and self._clock is not None:
            now_s = max(now_s, self._clock())
        t0, x0, latency = self._plan_start(now_s, first=True)
        new.set_link_delay(self._feedback_delay_s())
        report = new.cycle(t0, x0)
        self._record(report, first=True, count=False)
        limit = self._settings.max_mission_time_s
        if report.source is CommandSource.SOLVED and report.horizon_s > limit:
            reason = f"planned total time {report.horizon_s:.1f} s exceeds max_mission_time_s = {limit:g}"
            answer = self._reject(reason, ready.mission_id)
            self._forget(_Request(new.mission, ready.mission_id))
            with self._lock:
                self._rejections.append(answer.status)
            return None, 0.0
        with self._lock:
            self._observations.clear()
            latest = self._latest
        new.observe(latest.t_s, latest.x)
        self._controller = new
        self._mission_id = ready.mission_id
        self._mission_start_s = t0 + self._epoch_s
        self._mission_build = (ready.build_s, ready.nlps_built)
        self._announced_capture = False
        with self._lock:
            self.counters["cycles"] = 1
            self.counters["deadline_misses"] = int(report.solve_time_s > self.cfg.mpc.cycle_period_s)
            self.counters["odom_fallbacks"] = 0
        p = np.round(x0[0:3], 2).tolist()
        self._log.info(
            f"mission {ready.mission_id} started from {p} m at t = {t0 + self._epoch_s:.3f} s "
            f"(NLPs ready in {ready.build_s:.2f} s, first solve {report.solve_time_s * 1e3:.0f} ms, "
            f"T* = {report.horizon_s:.2f} s)"
        )
        return report, latency

    def _record(self, report: CycleReport, first: bool, count: bool = True) -> None:
        """Keep a solve's time (among the first, cold, solves or the warm ones); count it as a cycle.

        A mission's start is not counted here (``count`` False): it resets the counters itself.
        A cold replan in flight is one cycle like any other, and a deadline miss if it overran.
        """
        if report.status is None:
            return
        (self._first_solve_times if first else self._solve_times).append(report.solve_time_s)
        if count:
            self._count("cycles")
            self._count("deadline_misses", int(report.solve_time_s > self.cfg.mpc.cycle_period_s))

    # ---- suspension and release (the managed planner's transitions)
    @property
    def suspended(self) -> bool:
        """Return True while suspended (no cycle, no setpoint, no lockstep answer)."""
        with self._lock:
            return self._suspended

    def prepare_all(self) -> tuple[int, float]:
        """Build every NLP a mission of any length can need; return (NLPs built, seconds).

        Call while no cycle runs (suspended, or before ``start``): later missions
        then start without building (``mission_nlps_built`` 0 in the diagnostics).
        """
        start = time.perf_counter()
        with self._cycle_token:
            built = self._controller.prepare_any()
        return built, time.perf_counter() - start

    def close_door(self, reason: str | None) -> None:
        """Refuse every mission with this reason from now on (None: accept them again)."""
        with self._lock:
            self._door_closed = reason

    def suspend(self) -> VerbAnswer:
        """Stop planning and commanding at once, keeping the mission (``wake`` goes on with it).

        Nothing is commanded while suspended, so the vehicle's own failsafe holds it;
        odometry and missions are still taken (a mission accepted now starts at ``wake``).
        """
        with self._lock:
            if self._suspended:
                return VerbAnswer(False, "already suspended")
            self._suspended = True
            mission, held = self._mission_id, self._held is not None
            flying = self._law.phase is Phase.FLYING or held
        kept = "no mission flying"
        if flying and mission:
            kept = f"mission {mission} kept" + (" (held)" if held else "")
        return VerbAnswer(True, f"not commanding: {kept}")

    def wake(self) -> VerbAnswer:
        """End a suspension: brake where the vehicle is now, and replan the mission from there."""
        with self._lock:
            if not self._suspended:
                return VerbAnswer(False, "not suspended")
            self._suspended = False
            self._tick_wall_s = None  # a suspension is no stall of the setpoint stream
            latest, law = self._latest, self._law
            replan = law.phase is Phase.FLYING and self._held is None
            if replan:  # the failsafe, not this law, flew the vehicle meanwhile
                self._restart_requested = True
                self._needs_replan = True
                self._law = self._brake_law()
            elif law.phase is Phase.IDLE and latest is not None and self._held is None:
                self._idle_hold = brake_state(latest.x)  # hold where the vehicle is now
                self._law = self._hold_law(self._idle_hold)
            mission = self._mission_id
        self.request_cycle()
        at = np.round(latest.x[0:3], 2).tolist() if latest is not None else "?"
        if replan and mission:
            return VerbAnswer(True, f"commanding: mission {mission} replanned from {at} m")
        if replan:  # braking with no mission (a restarted thread, a resume without one)
            return VerbAnswer(True, f"commanding: braking at {at} m, no mission to replan")
        return VerbAnswer(True, f"commanding: holding at {at} m" if latest is not None else "commanding")

    def release(self, timeout_s: float = 5.0) -> VerbAnswer:
        """Drop every mission (flying or waiting) and every built NLP; the planner holds nothing.

        Call while suspended. The next mission builds its NLPs again (or ``prepare_all``).
        """
        with self._lock:
            pending = [r.mission_id for r in (self._requested, self._building, self._ready) if r is not None]
            self._requested = self._building = self._ready = None  # a build under way is dropped
            self._last_accepted = None
            held = self._held is not None  # a held mission's law is the (idle) hover
            flying = self._mission_id if self._law.phase is not Phase.IDLE or held else 0
            self._held = None
            self._cancel_requested = self._restart_requested = False
        if not self._cycle_token.acquire(timeout=timeout_s):
            return VerbAnswer(False, f"a cycle still ran after {timeout_s:g} s: nothing released")
        try:
            released = len(self._controller.problems)
            self._controller = VhMpc(self.cfg)
            with self._lock:
                self._law = self._controller.command_law()
                if self._latest is not None:
                    self._idle_hold = brake_state(self._latest.x)
                    self._law = self._hold_law(self._idle_hold)
                self._needs_replan = False
        finally:
            self._cycle_token.release()
        dropped = [f"mission {flying}"] if flying else []
        dropped += [f"mission {m} (waiting)" for m in pending]
        what = ", ".join(dropped) if dropped else "no mission"
        return VerbAnswer(True, f"released {released} NLPs and {what}")

    # ---- reporting
    def _output(
        self,
        now_s: float,
        report: CycleReport | None,
        problem: str | None,
        latency_s: float,
        rejections: list[Status],
    ) -> CycleOutput:
        ctrl = self._controller
        plan = ctrl.plan if report is not None and report.source is CommandSource.SOLVED else None
        if ctrl.done and not self._announced_capture:
            self._announced_capture = True
            self._log.info(f"mission {self._mission_id} complete: final state captured, holding hover")
        with self._lock:
            errors, self._errors = self._errors, []
            conflict, yielding = self._conflict, self._yielding
            pending = self._requested or self._building or self._ready
            gap_max_s, self._tick_gap_max_s = self._tick_gap_max_s, 0.0
            counters = dict(self.counters)
            stalled = self._stall_wall_s is not None
            if stalled:  # an ERROR status for as long as it lasts
                errors.append(f"setpoint stream stalled ({self._stall_gap_s * 1e3:.0f} ms): not commanding")
            last_rejection = self._last_rejection
            law = self._law
            held = None if self._held is None else self._held.copy()
        flying = ctrl.phase is Phase.FLYING
        commanding = problem is None and not yielding and not stalled
        values = {
            "mission_id": self._mission_id,
            "phase": ctrl.phase.value,
            "cycle": counters.get("cycles", 0),
            "time_s": seconds_text(self._epoch_s + (report.time_s if report is not None else now_s)),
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
            "odom_fallbacks": counters.get("odom_fallbacks", 0),
            "deadline_misses": counters.get("deadline_misses", 0),
            "latency_compensation_ms": latency_s * 1e3,
            "expected_latency_ms": self._expected_latency_s(first=False) * 1e3,
            "odom_age_ms": self.link_delay_s() * 1e3,  # median on arrival: the link's one-way delay
            "setpoint_lead_ms": self.lead_s() * 1e3,
            "mission_start_s": seconds_text(self._mission_start_s),
            "mission_build_s": self._mission_build[0],  # what the flying mission's NLPs took to build
            "mission_nlps_built": self._mission_build[1],  # 0: all were built before (e.g. configure)
            "nlps": len(ctrl.problems),
            "capture_time_s": seconds_text(self._epoch_s + ctrl.capture_time_s if ctrl.done else math.nan),
            "missions_rejected": counters.get("missions_rejected", 0),
            "missions_duplicate": counters.get("missions_duplicate", 0),
            "last_rejection": last_rejection,
            "mission_pending": pending.mission_id if pending is not None else 0,
            "odom_errors": counters.get("odom_errors", 0),
            "odom_losses": counters.get("odom_losses", 0),
            "commanding": commanding,
            "command_source": "brake" if law.source is CommandSource.HOVER else law.source.value,
            "cycle_exceptions": counters.get("cycle_exceptions", 0),
            "command_fallbacks": counters.get("command_fallbacks", 0),
            "nonfinite_plans": counters.get("nonfinite_plans", 0),
            "late_plans": counters.get("late_plans", 0),
            "unflown_setpoints": counters.get("unflown_setpoints", 0),  # odometry showed another flew
            "stream_stalls": counters.get("stream_stalls", 0),  # spells of not commanding: ticks late
            "link_too_slow": counters.get("link_too_slow", 0),  # spells of not commanding: link delay
            "thread_restarts": counters.get("thread_restarts", 0),
            "conflict": conflict or "",
            "held": held is not None,
            "clock_mode": "lockstep" if self.lockstep else "realtime",
            "solve_budget_ms": self.cfg.mpc.solve_budget_s * 1e3,  # effective: 0 in lockstep
            "setpoint_gap_max_ms": gap_max_s * 1e3,
        }
        level, message = self._level(ctrl, report, problem, errors, conflict, yielding, pending)
        if held is not None and level < Level.ERROR:  # no cycle runs while held: that is no warning
            level = Level.OK
            at = np.round(held[0:3], 2).tolist()
            message = f"holding at {at} m (hold service): mission {self._mission_id} kept, resume goes on"
        return CycleOutput(
            time_s=now_s,
            status=Status(level, message, values),
            plan=plan,
            target=ctrl.active_target,
            mission_status=rejections[-1] if rejections else None,
        )

    def _level(
        self,
        ctrl: VhMpc,
        report: CycleReport | None,
        problem: str | None,
        errors: list[str],
        conflict: str | None,
        yielding: bool,
        pending: object,
    ) -> tuple[Level, str]:
        # Faults since the last report are always named, also beside a conflict or stale odometry.
        faults = "; ".join(dict.fromkeys(errors))
        also = f"; {faults}" if faults else ""
        if conflict is not None:
            what = "not commanding" if yielding else f"mission {self._mission_id} keeps flying"
            return Level.ERROR, f"{conflict}: {what}{also}"
        if problem is not None and problem != "no odometry yet":
            held = "not commanding, no new plan (the autopilot's failsafe holds)"
            return Level.ERROR, f"{problem}: {held}{also}"
        if errors:
            return Level.ERROR, faults
        if ctrl.phase is Phase.IDLE:
            waiting = "mission pending" if pending is not None else "waiting for waypoints"
            if problem is not None:
                return Level.OK, f"idle: {problem}, {waiting}"
            return Level.OK, f"idle: holding hover, {waiting}"
        if ctrl.phase is Phase.CAPTURED:
            return Level.OK, f"mission {self._mission_id} complete: holding the final state"
        if report is None:
            return Level.WARN, "no cycle"
        if report.source is CommandSource.SOLVED:
            return Level.OK, f"solved ({report.status.value})"
        if report.source is CommandSource.PREVIOUS_PLAN:
            return Level.WARN, report.message
        return Level.ERROR, report.message

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counters[key] += n

    def _error_once(self, key: str, message: str) -> None:
        if self._throttle.ready(key):
            self._log.error(message)


__all__ = [
    "CycleOutput",
    "Level",
    "Log",
    "Measurement",
    "MissionAnswer",
    "PlannerRuntime",
    "RuntimeSettings",
    "Status",
    "StepAnswer",
    "Verdict",
    "VerbAnswer",
    "minimum_mission_time_s",
    "same_mission",
    "seconds_text",
]
