"""Several vehicles in one ROS domain: ``vhmpc demo --vehicles N``.

Vehicle i (1..N) is a plant/planner pair in the namespace ``/uav<i>``: every
topic of the pair is relative and lands there (``/uav1/odom``,
``/uav1/cmd_wrench``, ``/uav1/waypoints``, ...), its frames are ``uav<i>/odom``
and ``uav<i>/base_link``, and both nodes report on the shared absolute
``/diagnostics`` with the namespace in their status names. Vehicle i flies the
config's mission shifted by ``(i - 1) * VEHICLE_SPACING_M`` along x and starts
from the config's start shifted the same way, so the frames of all vehicles
coincide (one world, no transforms needed) and the missions stay apart. In
lockstep each pair keeps a simulated clock of its own (``/uav<i>/clock``,
remapped for both nodes), so one vehicle's solve never holds another's time.

Each vehicle is judged as the single-vehicle demo judges its one
(:func:`vhmpc_ros.tools.demo.flight_result`), by a watcher node of its own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vhmpc_ros.core.params import Config, Mission
from vhmpc_ros.ros.names import vehicle_frames
from vhmpc_ros.tools.demo import (
    PROGRESS_PERIOD_S,
    RECORDED_TOPICS,
    SPIN_PERIOD_S,
    DemoError,
    DemoOptions,
    DemoRecord,
    Flight,
    NodeProcess,
    Watcher,
    _check_alive,
    _number,
    disturbance_choice,
    flight_result,
    node_arguments,
    node_executable,
    start_process,
    start_recorder,
)
from vhmpc_ros.tools.ros_isolation import DomainsExhausted, isolated_env, isolated_process, lease_domain_id

VEHICLE_SPACING_M = 8.0  # between consecutive vehicles' missions, along x [m]
MAX_VEHICLES = 9


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """One vehicle of the fleet: its namespace, the offset of its world, its mission."""

    namespace: str  # 'uav1', no slashes
    offset_m: np.ndarray  # (3,) added to the config's mission and start
    mission: Mission

    def node_arguments(self, name: str, options: DemoOptions, cfg: Config) -> list[str]:
        """Return the ``--ros-args`` of this vehicle's node ``name``."""
        ns = self.namespace
        odom_frame, base_frame = vehicle_frames(ns)
        args = [*node_arguments(name, options, cfg)]
        args += ["-r", f"__ns:=/{ns}", "-p", f"odom_frame:={odom_frame}", "-p", f"base_frame:={base_frame}"]
        if options.lockstep:
            args += ["-r", f"/clock:=/{ns}/clock"]
        if name == "plant":
            start = np.asarray(cfg.plant.initial_position_m, dtype=float) + self.offset_m
            args += ["-p", "initial_position_m:=[" + ",".join(repr(float(v)) for v in start) + "]"]
        return args


def fleet(cfg: Config, n: int, spacing_m: float = VEHICLE_SPACING_M) -> list[Vehicle]:
    """Return n vehicles flying the config's mission, each shifted by spacing_m along x from the last."""
    if not 1 <= n <= MAX_VEHICLES:
        raise ValueError(f"vehicles: expected 1 to {MAX_VEHICLES}, got {n}")
    out = []
    for i in range(n):
        offset = np.array([i * spacing_m, 0.0, 0.0])
        m = cfg.mission
        mission = Mission(
            waypoints_m=np.reshape(m.waypoints_m, (-1, 3)) + offset,
            final_position_m=np.asarray(m.final_position_m, dtype=float) + offset,
            final_yaw_rad=m.final_yaw_rad,
        )
        out.append(Vehicle(f"uav{i + 1}", offset, mission))
    return out


@dataclasses.dataclass
class FleetRecord:
    """What a fleet demo produced: one record per vehicle, by namespace."""

    vehicles: list[Vehicle]
    records: dict[str, DemoRecord]

    @property
    def success(self) -> bool:
        """Return True when every vehicle succeeded."""
        return all(r.success for r in self.records.values())


def run_fleet(
    options: DemoOptions, cfg: Config, n: int, out_dir: Path, say: Callable[[str], None] = print
) -> FleetRecord:
    """Fly n plant/planner pairs in one domain, each its own shifted mission; return every record.

    Raises
    ------
    DemoError
        A node exited early or the nodes did not come up within the startup timeout.
    """
    wall_start = time.perf_counter()
    vehicles = fleet(cfg, n)
    try:
        lease = lease_domain_id()
    except DomainsExhausted as exc:
        raise DemoError(str(exc)) from None
    ros_log_dir = Path(tempfile.mkdtemp(prefix="vhmpc_fleet_roslog_"))
    env = isolated_env(lease.domain_id, ros_log_dir)
    nodes: list[NodeProcess] = []
    recorder: NodeProcess | None = None
    watchers: dict[str, Watcher] = {}
    flights: dict[str, Flight] = {}
    codes: dict[str, int] = {}
    timed_out = False
    stack = contextlib.ExitStack()
    try:
        bound, profile = disturbance_choice(options, cfg)
        mode = "lockstep" if options.lockstep else "realtime"
        say(
            f"vhmpc demo: {n} vehicles ({', '.join('/' + v.namespace for v in vehicles)}), {mode} clock, "
            f"disturbance {profile} W = {bound:g}, ROS_DOMAIN_ID {lease.domain_id}"
        )
        stack.enter_context(isolated_process(env))
        watchers = {v.namespace: Watcher(lease.domain_id, cfg, v.mission, v.namespace) for v in vehicles}
        if options.record_path is not None:
            recorder = start_recorder(options.record_path, env, out_dir)
        for v in vehicles:
            for name in ("plant", "planner"):
                argv = [*node_executable(name), *v.node_arguments(name, options, cfg)]
                nodes.append(start_process(f"{v.namespace}_{name}", argv, env, out_dir))
        watched = nodes if recorder is None else [*nodes, recorder]
        _wait_all(watchers, watched, options.startup_timeout_s, recorder is not None)
        for v in vehicles:
            watchers[v.namespace].publish_mission()
            flights[v.namespace] = Flight(cfg, v.mission)
        say(f"nodes up; published {n} missions (vehicle i: the mission shifted {VEHICLE_SPACING_M:g} m in x)")
        deadline = time.monotonic() + options.timeout_s
        next_progress = time.monotonic()
        while True:
            for w in watchers.values():
                w.spin_for(SPIN_PERIOD_S)
            _check_alive(watched)
            for ns, w in watchers.items():
                report = w.mission_report()
                if flights[ns].t0_s is None and report is not None:
                    flights[ns].t0_s = _number(report, "mission_start_s")
                if w.rejections:
                    raise DemoError(f"/{ns}: the planner rejected the mission: {w.rejections[-1]}")
                flights[ns].feed(w.odom)
            if all(w.odom and flights[ns].finished(w.odom[-1][0]) for ns, w in watchers.items()):
                break
            if time.monotonic() >= next_progress:
                for ns, w in watchers.items():
                    say(f"/{ns}: " + flights[ns].progress_line(w.odom, w.mission_report()))
                next_progress += PROGRESS_PERIOD_S
            if time.monotonic() >= deadline:
                say(f"timed out after {options.timeout_s:g} s of wall time")
                timed_out = True
                break
        for ns, w in watchers.items():  # each planner's statuses to the end of its flight
            if w.odom and not w.drain_statuses(w.odom[-1][0]):
                say(f"/{ns}: the planner's statuses to the end of the flight did not arrive in time")
        for w in watchers.values():
            w.spin_for(0.1)  # the plants' latest diagnostics
    finally:
        for node in nodes:
            node.interrupt()  # all at once: none waits for another
        codes = {node.name: node.stop() for node in nodes}
        if recorder is not None:  # after the nodes: it records to their last message
            codes[recorder.name] = recorder.stop()
        for w in watchers.values():
            w.close()
        stack.close()
        lease.release()
        shutil.rmtree(ros_log_dir, ignore_errors=True)
    wall_s = time.perf_counter() - wall_start
    records = {}
    for v in vehicles:
        result, fields = flight_result(
            watchers[v.namespace].log, cfg, v.mission, flights[v.namespace].t0_s, wall_s
        )
        own = {
            name.split("_", 1)[1]: code for name, code in codes.items() if name.startswith(v.namespace + "_")
        }
        if recorder is not None:
            own["recorder"] = codes[recorder.name]
        extra = {
            "namespace": v.namespace,
            "offset_m": v.offset_m.tolist(),
            "clock_mode": "lockstep" if options.lockstep else "realtime",
            "disturbance": {"bound": bound, "profile": profile, "seed": options.seed},
            "timed_out": timed_out,
            "exit_codes": own,
            **fields,
        }
        records[v.namespace] = DemoRecord(result, own, extra)
    return FleetRecord(vehicles, records)


def _wait_all(
    watchers: dict[str, Watcher], watched: list[NodeProcess], timeout_s: float, recording: bool
) -> None:
    """Wait until every vehicle's two nodes are up, its planner subscribed, its odometry flowing."""

    def ready() -> bool:
        return all(
            {"planner", "plant"} <= w.node_names()
            and w.waypoints_pub.get_subscription_count() > 0
            and bool(w.odom)
            and (not recording or w.recording(RECORDED_TOPICS))
            for w in watchers.values()
        )

    deadline = time.monotonic() + timeout_s
    while not ready():
        _check_alive(watched)
        if time.monotonic() >= deadline:
            raise DemoError(
                f"timed out after {timeout_s:g} s waiting for the {len(watchers)} vehicles to come up"
            )
        for w in watchers.values():
            w.spin_for(SPIN_PERIOD_S)
