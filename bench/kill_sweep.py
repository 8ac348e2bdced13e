"""Kill the planner mid-mission and judge how the plant's failsafe recovers the vehicle.

For every kill time t_k = 0.5, 1.0, ..., 9.5 s of the thesis mission, at W = 0
and W = 2 (random, all components), the planner stops: its last setpoint is
held for ``setpoint_hold_s`` and then the plant's failsafe flies. With v_z and
v_h the vertical and horizontal speed at the kill and a = F_max / m - g, each
kill is judged against:

- no flip: tilt < 90 deg at all times after the kill, <= 30 deg from 1.5 s on;
- altitude loss below the kill altitude <= 1 m + v_z^2 / (2 a) + 0.5 s |v_z|
  when descending, <= 1 m otherwise;
- horizontal distance from the kill point <= 2 m + v_h^2 / (2 g) + 0.5 s v_h;
- at rest (speed < 0.3 m/s, body rates < 0.2 rad/s) within 5 s, and staying so. At W > 0 rest
  is judged over the ground: the 1 s mean ground speed (path length of the recorded positions) below
  0.3 m/s, staying so (see :func:`judge`); the strict figures are reported beside it.

Modes:

- ``inprocess``: one in-process closed-loop flight (``vhmpc sim``'s loop, no wall-time solve
  budget so that it is deterministic) per W;
  each kill restarts the plant (its RK4, its disturbance) from the flown state
  at t_k, holds the last command, then runs the failsafe. Deterministic, seconds.
- ``realtime``: real ``planner`` and ``plant`` processes over DDS (the demo's
  start-up, isolated ROS environment); the planner is killed with SIGKILL at
  t_k of simulated time and the plant's odometry is recorded for 6 s.
- ``lockstep``: as realtime with the lockstep clock; the planner is frozen
  (SIGSTOP: it stops answering), the plant's lockstep timeout hands over to
  the failsafe and simulated time runs on.

    .venv/bin/python -m bench.kill_sweep --mode inprocess --out bench/results/kill_sweep
    .venv/bin/python -m bench.kill_sweep --mode realtime --out bench/results/kill_sweep
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

KILL_TIMES_S = tuple(round(0.5 * k, 1) for k in range(1, 20))
REST_SPEED_MPS = 0.3
REST_RATE_RADPS = 0.2
REST_WITHIN_S = 5.0
LATE_TILT_AFTER_S = 1.5
LATE_TILT_MAX_DEG = 30.0
OBSERVE_S = 6.0  # flown after the kill
REST_STRICT = "instantaneous speed and body rate"  # W = 0
REST_GROUND = "1 s mean ground speed (path length of the positions over the trailing 1 s)"  # W > 0


def limits_for(
    x_kill: np.ndarray, thrust_max_n: float, mass_kg: float, gravity_mps2: float
) -> dict[str, float]:
    """Return the altitude-loss and horizontal-distance limits [m] for the state at the kill (12,)."""
    a = thrust_max_n / mass_kg - gravity_mps2
    vz = float(x_kill[5])
    vh = float(np.hypot(x_kill[3], x_kill[4]))
    alt = 1.0 + (vz**2 / (2 * a) + 0.5 * abs(vz) if vz < 0 else 0.0)
    return {"altitude_loss_max_m": alt, "horizontal_max_m": 2.0 + vh**2 / (2 * gravity_mps2) + 0.5 * vh}


def _rest_time_s(t: np.ndarray, speed: np.ndarray, rate: np.ndarray) -> float | None:
    """Return the time from which speed and rate stay below the rest thresholds (None: not at the end)."""
    moving = (speed >= REST_SPEED_MPS) | (rate >= REST_RATE_RADPS)
    if moving[-1]:
        return None
    last = np.nonzero(moving)[0]
    return float(t[last[-1] + 1]) if last.size else 0.0


def _moving_mean(t: np.ndarray, v: np.ndarray, window_s: float) -> np.ndarray:
    """Return the mean of v over the trailing window_s [s] at every sample (shorter at the start)."""
    c = np.concatenate([[0.0], np.cumsum(v)])
    start = np.searchsorted(t, t - window_s + 1e-12)
    idx = np.arange(t.size)
    return (c[idx + 1] - c[start]) / (idx + 1 - start)


def ground_speed_1s_mps(t: np.ndarray, positions_m: np.ndarray, window_s: float = 1.0) -> np.ndarray:
    """Return the mean ground speed over the trailing window at every sample [m/s].

    Parameters
    ----------
    t : (n,) array
        Sample times [s], increasing.
    positions_m : (n, 3) array
        Positions at those times [m].
    window_s : float
        Trailing window [s]; shorter at the start of the record.

    Returns
    -------
    (n,) array
        The length of the path the recorded positions travel over the trailing window, divided
        by the time it spans: the ground speed averaged over 1 s, whatever moved the vehicle (its
        velocity state or a disturbance on the position rows). A motion that comes back within
        the window counts in full (a net displacement would not). ``inf`` where the window holds
        a single sample (nothing to judge from).
    """
    t = np.asarray(t, float)
    p = np.asarray(positions_m, float)
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    start = np.searchsorted(t, t - window_s + 1e-12)
    span = t - t[start]
    path = travelled - travelled[start]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(span > 0, path / np.where(span > 0, span, 1.0), np.inf)


def judge(
    times_s: np.ndarray, states: np.ndarray, t_kill_s: float, thrust_max_n: float, mass_kg: float,
    gravity_mps2: float, disturbed: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Judge the path after a kill at t_kill_s against the limits; return figures and pass flags.

    Parameters
    ----------
    times_s : (n,) array
        Sample times [s], covering t_kill_s and at least ``REST_WITHIN_S`` after it.
    states : (n, 12) array
        States at those times.
    disturbed : bool
        W > 0: judge rest on the ground: the 1 s mean ground speed (the path length of the
        recorded positions over the trailing 1 s) below the rest speed,
        staying so (``REST_GROUND``). With w on the position rows, p' = v + w_p: the
        velocity state is not the ground velocity, and holding a point takes v = -w_p. The
        random profile also changes w every 0.5 s by about W, so the vehicle must re-tilt by
        about |dw| / g (~0.15 rad at W = 2) to answer each change: no controller keeps the
        body rates under 0.2 rad/s. The strict figures (instantaneous |v| and body rates) and
        the 1 s mean |v| are reported beside it. W = 0 is judged strictly.
    """
    times_s = np.asarray(times_s, float)
    states = np.asarray(states, float)
    k0 = int(np.searchsorted(times_s, t_kill_s - 1e-9))
    t, x = times_s[k0:] - times_s[k0], states[k0:]
    x_kill = x[0]
    lim = limits_for(x_kill, thrust_max_n, mass_kg, gravity_mps2)
    tilt = np.degrees(np.arccos(np.clip(np.cos(x[:, 6]) * np.cos(x[:, 7]), -1.0, 1.0)))
    late = t >= LATE_TILT_AFTER_S
    loss = float(x_kill[2] - np.min(x[:, 2]))
    dist = float(np.max(np.linalg.norm(x[:, 0:2] - x_kill[0:2], axis=1)))
    speed, rate = np.linalg.norm(x[:, 3:6], axis=1), np.linalg.norm(x[:, 9:12], axis=1)
    strict_rest_s = _rest_time_s(t, speed, rate)
    mean_speed = _moving_mean(t, speed, 1.0)
    settled_s = _rest_time_s(t, mean_speed, np.zeros_like(rate))
    ground = ground_speed_1s_mps(t, x[:, 0:3])
    ground_rest_s = _rest_time_s(t, ground, np.zeros_like(rate))
    rest_s = ground_rest_s if disturbed else strict_rest_s
    last_2s = t >= t[-1] - 2.0
    out = {
        "t_kill_s": float(t_kill_s),
        "vz_at_kill_mps": float(x_kill[5]),
        "vh_at_kill_mps": float(np.hypot(x_kill[3], x_kill[4])),
        "tilt_at_kill_deg": float(tilt[0]),
        "max_tilt_deg": float(np.max(tilt)),
        "max_tilt_late_deg": float(np.max(tilt[late])) if late.any() else None,
        "altitude_loss_m": loss,
        "horizontal_distance_m": dist,
        "time_to_rest_s": rest_s,
        "time_to_strict_rest_s": strict_rest_s,
        "time_to_settled_s": settled_s,
        "time_to_ground_rest_s": ground_rest_s,
        "rest_judged_on": REST_GROUND if disturbed else REST_STRICT,
        "mean_rate_last_2s_radps": float(np.mean(rate[last_2s])),
        "max_mean_speed_last_2s_mps": float(np.max(mean_speed[last_2s])),
        "max_ground_speed_1s_last_2s_mps": float(np.max(ground[last_2s])),
        "max_speed_last_2s_mps": float(np.max(speed[last_2s])),
        "max_rate_last_2s_radps": float(np.max(rate[last_2s])),
        "observed_s": float(t[-1]),
        **lim,
    }
    out["ok"] = {
        "no_flip": out["max_tilt_deg"] < 90.0,
        "late_tilt": out["max_tilt_late_deg"] is not None and out["max_tilt_late_deg"] <= LATE_TILT_MAX_DEG,
        "altitude_loss": loss <= lim["altitude_loss_max_m"],
        "horizontal": dist <= lim["horizontal_max_m"],
        "rest": rest_s is not None and rest_s <= REST_WITHIN_S,
    }
    out["passed"] = all(out["ok"].values())
    return out


def position_row_figures(disturbance: Any, times_s: np.ndarray) -> dict[str, float]:
    """Return what the position rows of w did over a kill's record (times from the kill on) [m/s, s].

    ``position_row_w_last_2s_mps``: the mean |w_p| over the last 2 s (the speed the velocity state
    needs to hold still). ``largest_position_row_step_mps``: the largest step of w_p from 1 s after
    the kill on, and ``..._after_kill_s`` when: the ground velocity jumps by it at once, and the hold
    needs a re-tilt (within its 0.5 rad bound and the torque limit) to follow it.
    """
    times_s = np.asarray(times_s, float)
    w_p = np.array([disturbance(float(t))[0:3] for t in times_s])
    last = times_s >= times_s[-1] - 2.0
    jumps = np.linalg.norm(np.diff(w_p, axis=0), axis=1)
    jumps[times_s[1:] < times_s[0] + 1.0] = 0.0
    k = int(np.argmax(jumps))
    return {
        "position_row_w_last_2s_mps": float(np.mean(np.linalg.norm(w_p[last], axis=1))),
        "largest_position_row_step_mps": float(jumps[k]),
        "largest_position_row_step_after_kill_s": float(times_s[k + 1] - times_s[0]),
    }


def sweep_disturbance(bound: float, opt: SweepOptions) -> Any:
    """Return the disturbance the plant flies in a sweep at W = bound (the random profile, or none)."""
    from sim_plant.disturbances import make_disturbance

    return make_disturbance("random" if bound > 0 else "none", bound, opt.components, opt.seed, 0.5)


# ---- in-process
@dataclasses.dataclass(frozen=True)
class SweepOptions:
    """How every kill of a sweep is flown."""

    seed: int = 0  # of the random disturbance
    hold_s: float = 0.05  # the plant's setpoint_hold_s
    action: str = "hold"  # the plant's failsafe_action
    components: str = "all"  # what the disturbance acts on: all 12 rows, or the velocity rows


def inprocess_sweep(bound: float, kill_times_s: tuple[float, ...], opt: SweepOptions) -> list[dict[str, Any]]:
    """Fly the mission once in-process, then fail it at every kill time; return the judged kills."""
    from sim_plant.failsafe import Failsafe, fly_failsafe
    from sim_plant.plant import Plant
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = load_config()
    # No wall-time budget: the flight (and every kill state) is the same on any machine, at any load.
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))

    def disturbance():
        return sweep_disturbance(bound, opt)

    flight = run_closed_loop(cfg, cfg.mission, disturbance=disturbance(), max_time_s=15.0)
    out = []
    for t_kill in kill_times_s:
        k = int(np.searchsorted(flight.times_s, t_kill - 1e-9))
        j = max(int(np.searchsorted(flight.command_times_s, t_kill + 1e-9)) - 1, 0)
        plant = Plant(cfg.vehicle, cfg.limits, disturbance=disturbance(), x0=flight.states[k],
                      t0_s=float(flight.times_s[k]), u0=flight.commands[j])  # fmt: skip
        held = plant.advance_dense(None, opt.hold_s)
        failsafe = Failsafe(plant.vehicle, cfg.limits, opt.action)
        path = fly_failsafe(plant, failsafe, OBSERVE_S - opt.hold_s)
        times = np.concatenate([held.times_s, path.times_s[1:]])
        states = np.concatenate([held.states, path.states[1:]])
        result = judge(times, states, float(flight.times_s[k]), cfg.limits.thrust_max_n, cfg.vehicle.mass_kg,
                       cfg.vehicle.gravity_mps2, disturbed=bound > 0)  # fmt: skip
        result["final_phase"] = failsafe.phase.value
        # w on the position rows moves the vehicle at |w_p| whatever the thrust: holding a point
        # needs |v| = |w_p|, and stopping (v = 0) drifts at |w_p|; rest (< 0.3 m/s) needs |w_p| < 0.3.
        result.update(position_row_figures(disturbance(), times))
        out.append(result)
    return out


# ---- real processes over DDS
class Flight:
    """A plant and a planner as two processes on a leased ROS domain, watched from this process.

    The demo's machinery (``vhmpc_ros.tools.demo``): each node in its own session,
    localhost discovery, a temporary log directory; stopped by process group.
    """

    def __init__(self, lockstep: bool, plant_args: list[str], planner_args: list[str] = ()) -> None:
        import tempfile

        from vhmpc_ros.core.params import load_config
        from vhmpc_ros.tools import demo
        from vhmpc_ros.tools.ros_isolation import adopt_isolated_env, isolated_env, lease_domain_id

        self.cfg = load_config()
        self.lockstep = lockstep
        self.lease = lease_domain_id()
        self.log_dir = Path(tempfile.mkdtemp(prefix="vhmpc_faults_"))
        env = isolated_env(self.lease.domain_id, self.log_dir)
        adopt_isolated_env(env)
        clock = ["-p", "clock_mode:=lockstep", "-p", "use_sim_time:=true"] if lockstep else [
            "-p", "clock_mode:=realtime"]  # fmt: skip
        self.procs: dict[str, demo.NodeProcess] = {}
        for name, extra in (("plant", plant_args), ("planner", list(planner_args))):
            log_path = self.log_dir / f"{name}.log"
            with open(log_path, "wb") as log:
                popen = subprocess.Popen(
                    [*demo.node_executable(name), "--ros-args", *clock, *extra],
                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                    start_new_session=True,
                )  # fmt: skip
            self.procs[name] = demo.NodeProcess(name, popen, log_path)
        self.watcher = demo.Watcher(self.lease.domain_id, self.cfg, self.cfg.mission)
        self.nonfinite_setpoints = 0
        self.setpoints_seen = 0
        from geometry_msgs.msg import WrenchStamped

        from vhmpc_ros.ros import qos

        self.watcher.node.create_subscription(WrenchStamped, "cmd_wrench", self._count, qos.CMD_WRENCH_STREAM)

    def _count(self, msg: Any) -> None:
        w = msg.wrench
        values = [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]
        self.setpoints_seen += 1
        self.nonfinite_setpoints += int(not all(math.isfinite(v) for v in values))

    def wait(
        self, predicate: Any, timeout_s: float, what: str, alive: tuple[str, ...] = ("plant", "planner")
    ):
        """Spin until predicate() holds; raise RuntimeError on the deadline or if a node died."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            for name in alive:
                if not self.procs[name].running():
                    raise RuntimeError(f"{name} exited waiting for {what}:\n{self.procs[name].tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            self.watcher.spin_for(0.02)

    def odometry(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (times [s], states (n, 12)) of the odometry received, re-sent steps dropped."""
        rows: list[tuple[float, np.ndarray]] = []
        for t, x in self.watcher.odom:
            if not rows or t > rows[-1][0] + 1e-9:
                rows.append((t, x))
        return np.array([t for t, _ in rows]), np.array([x for _, x in rows]).reshape(-1, 12)

    def latest_odom_s(self) -> float:
        """Return the stamp of the latest odometry [s] (-inf before any)."""
        return self.watcher.odom[-1][0] if self.watcher.odom else -math.inf

    def start_mission(self, timeout_s: float = 120.0) -> float:
        """Publish the thesis mission once the planner listens; return the mission's start time [s]."""
        self.wait(lambda: self.watcher.waypoints_pub.get_subscription_count() > 0 and self.watcher.odom,
                  timeout_s, "the planner's waypoint subscription and odometry")  # fmt: skip
        self.watcher.publish_mission()

        def started() -> bool:
            report = self.watcher.mission_report(1)
            return report is not None and math.isfinite(float(report.get("mission_start_s", "nan")))

        self.wait(started, timeout_s, "the mission's first plan")
        return float(self.watcher.mission_report(1)["mission_start_s"])

    def set_plant_windows(self, name: str, windows: list[float], timeout_s: float = 20.0) -> None:
        """Set a plant fault window parameter at run time (``faults.*_drop_windows_s``)."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        client = self.watcher.node.create_client(SetParameters, "/plant/set_parameters")
        self.wait(client.service_is_ready, timeout_s, "the plant's parameter service")
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=windows)
        future = client.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=value)]))
        self.wait(future.done, timeout_s, "the plant's parameter answer")
        result = future.result().results[0]
        if not result.successful:
            raise RuntimeError(f"plant refused {name}: {result.reason}")
        self.watcher.node.destroy_client(client)

    def close(self) -> dict[str, int]:
        """Stop both nodes (a frozen one is thawed first) and release the domain; return the exit codes."""
        codes = {}
        for name, proc in self.procs.items():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.popen.pid, signal.SIGCONT)
            codes[name] = proc.stop()
        self.watcher.close()
        self.lease.release()
        shutil.rmtree(self.log_dir, ignore_errors=True)
        return codes


def plant_arguments(bound: float, opt: SweepOptions) -> list[str]:
    """Return the plant's -p overrides for a sweep run."""
    args = ["-p", f"setpoint_hold_s:={opt.hold_s!r}", "-p", f"failsafe_action:={opt.action}",
            "-p", "lockstep_timeout_s:=1.0"]  # fmt: skip
    if bound > 0:
        args += ["-p", f"disturbance.bound:={float(bound)!r}", "-p", "disturbance.profile:=random",
                 "-p", f"disturbance.seed:={int(opt.seed)}",
                 "-p", f"disturbance.components:={opt.components}"]  # fmt: skip
    return args


def process_kill(mode: str, bound: float, t_kill_s: float, opt: SweepOptions) -> dict[str, Any]:
    """Fly the thesis mission with real processes, kill (realtime) or freeze (lockstep) the planner at t_k."""
    flight = Flight(mode == "lockstep", plant_arguments(bound, opt))
    try:
        start = flight.start_mission()
        flight.wait(
            lambda: flight.latest_odom_s() >= start + t_kill_s, 120.0, f"t = {t_kill_s} s of the mission"
        )
        engagements_before = int(flight.watcher.plant.get("failsafe_engagements", "0"))
        planner = flight.procs["planner"]
        os.killpg(planner.popen.pid, signal.SIGKILL if mode == "realtime" else signal.SIGSTOP)
        last_command_s = flight.watcher.commands[-1][0]
        flight.wait(lambda: flight.latest_odom_s() >= last_command_s + OBSERVE_S, 120.0,
                    "the recovery", alive=("plant",))  # fmt: skip
        flight.watcher.spin_for(0.3)  # the last setpoints in flight
        last_command_s = flight.watcher.commands[-1][0]
        times, states = flight.odometry()
        vp = flight.cfg.vehicle
        result = judge(times, states, last_command_s, flight.cfg.limits.thrust_max_n, vp.mass_kg,
                       vp.gravity_mps2, disturbed=bound > 0)  # fmt: skip
        # judge() stamps the kill on the odometry's clock (the wall clock in realtime): the
        # sweep's axis is the mission time, as in lockstep and in process.
        result["t_kill_stamp_s"] = result["t_kill_s"]
        result["t_kill_s"] = result["t_kill_mission_s"] = float(last_command_s - start)
        result["failsafe_engagements_before_kill"] = engagements_before
        keys = ("failsafe_engagements", "failsafe_releases", "failsafe_phase", "skipped_s", "resends")
        result["plant"] = {k: flight.watcher.plant.get(k) for k in keys}
        result["nonfinite_setpoints"] = flight.nonfinite_setpoints
        if mode == "lockstep":  # the odometry is stamped with the plant's own time, as w is
            after = times >= last_command_s - 1e-9
            result.update(position_row_figures(sweep_disturbance(bound, opt), times[after]))
    finally:
        codes = flight.close()
    result["exit_codes"] = codes
    return result


def process_sweep(
    mode: str, bound: float, kill_times_s: tuple[float, ...], opt: SweepOptions
) -> list[dict[str, Any]]:
    """Run one process flight per kill time; a run that failed to fly is recorded with its error."""
    from vhmpc_ros.tools.cli_common import eta_text

    out = []
    start = time.perf_counter()
    for t_kill in kill_times_s:
        try:
            result = process_kill(mode, bound, t_kill, opt)
        except RuntimeError as exc:
            result = {"t_kill_s": t_kill, "error": str(exc)[-2000:], "passed": False}
        keys = ("max_tilt_deg", "altitude_loss_m", "horizontal_distance_m", "time_to_rest_s")
        shown = result["error"][-300:] if "error" in result else json.dumps({k: result[k] for k in keys})
        out.append(result)
        done = eta_text(len(out), len(kill_times_s), time.perf_counter() - start)
        print(f"  [{done}] W={bound:g} t_k={t_kill:.1f}: passed={result['passed']} {shown}", flush=True)
    return out


# ---- reporting
def worst(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Return the worst case of each figure and its margin to its limit over the kills."""

    def margin(r: dict[str, Any], key: str, lim: str) -> float:
        return r[lim] - r[key]

    errors = [r for r in results if "error" in r]
    results = [r for r in results if "error" not in r]
    if not results:
        return {"kills": 0, "errors": len(errors), "passed": 0}
    rest = [r["time_to_rest_s"] for r in results]
    return {
        "kills": len(results),
        "errors": len(errors),
        "passed": sum(r["passed"] for r in results),
        "max_tilt_deg": max(r["max_tilt_deg"] for r in results),
        "max_tilt_late_deg": max(
            math.inf if r["max_tilt_late_deg"] is None else r["max_tilt_late_deg"] for r in results
        ),
        "altitude_loss_m": max(r["altitude_loss_m"] for r in results),
        "least_altitude_margin_m": min(margin(r, "altitude_loss_m", "altitude_loss_max_m") for r in results),
        # The kills caught climbing lose no height (margin 1 m): this one says how the descents fared.
        "least_descending_altitude_margin_m": min(
            (margin(r, "altitude_loss_m", "altitude_loss_max_m") for r in results if r["vz_at_kill_mps"] < 0),
            default=None,
        ),
        "horizontal_distance_m": max(r["horizontal_distance_m"] for r in results),
        "least_horizontal_margin_m": min(
            margin(r, "horizontal_distance_m", "horizontal_max_m") for r in results
        ),
        "time_to_rest_s": None if any(v is None for v in rest) else max(rest),
        "rest_judged_on": sorted({r["rest_judged_on"] for r in results}),
        "max_ground_speed_1s_last_2s_mps": max(r["max_ground_speed_1s_last_2s_mps"] for r in results),
        "strict_rest_within_5s": sum(
            r["time_to_strict_rest_s"] is not None and r["time_to_strict_rest_s"] <= REST_WITHIN_S
            for r in results
        ),
    }


def figure(runs: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """Plot altitude loss, max tilt and time to rest per kill time against their limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    for i, (name, results) in enumerate(runs.items()):
        results = [r for r in results if "error" not in r]
        t = [r["t_kill_s"] for r in results]
        color = f"C{i}"
        axes[0].plot(t, [r["altitude_loss_m"] for r in results], "o-", color=color, label=f"{name} loss")
        axes[0].plot(t, [r["altitude_loss_max_m"] for r in results], "--", color=color, label=f"{name} limit")
        axes[1].plot(t, [r["max_tilt_deg"] for r in results], "o-", color=color, label=f"{name} max")
        axes[1].plot(
            t, [r["max_tilt_late_deg"] for r in results], "s:", color=color, label=f"{name} from 1.5 s"
        )
        rest = [np.nan if r["time_to_rest_s"] is None else r["time_to_rest_s"] for r in results]
        axes[2].plot(t, rest, "o-", color=color, label=name)
    axes[1].axhline(90.0, color="k", lw=1, label="flip (90 deg)")
    axes[1].axhline(LATE_TILT_MAX_DEG, color="k", lw=1, ls="--", label="30 deg from 1.5 s")
    axes[2].axhline(REST_WITHIN_S, color="k", lw=1, ls="--", label="5 s")
    titles = ("altitude loss [m]", "tilt after the kill [deg]", "time to rest [s]")
    finish_figure(fig, axes, titles, "kill time t_k [s]", path)


def finish_figure(fig: Any, axes: Any, titles: tuple[str, ...], xlabel: str, path: Path) -> None:
    """Title, label and grid each panel, save the figure and close it."""
    import matplotlib.pyplot as plt

    for ax, title in zip(axes, titles):
        ax.set_xlabel(xlabel)
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; write kill_sweep_<mode>.json and .png under --out."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=("inprocess", "realtime", "lockstep"), default="inprocess")
    parser.add_argument("--out", type=Path, default=Path("bench/results/kill_sweep"))
    parser.add_argument("--bounds", type=float, nargs="+", default=[0.0, 2.0], help="W values")
    parser.add_argument("--kill-times", type=float, nargs="+", default=list(KILL_TIMES_S))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hold-s", type=float, default=0.05, help="setpoint_hold_s of the plant")
    parser.add_argument("--action", choices=("hold", "land"), default="hold")
    parser.add_argument("--components", choices=("all", "translational"), default="all")
    args = parser.parse_args(argv)
    opt = SweepOptions(args.seed, args.hold_s, args.action, args.components)
    args.out.mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] = {"mode": args.mode, "load_average_start": list(os.getloadavg()),
                            **dataclasses.asdict(opt)}  # fmt: skip
    start = time.perf_counter()
    runs: dict[str, list[dict[str, Any]]] = {}
    for bound in args.bounds:
        name = f"W={bound:g}"
        if args.mode == "inprocess":
            runs[name] = inprocess_sweep(bound, tuple(args.kill_times), opt)
        else:
            runs[name] = process_sweep(args.mode, bound, tuple(args.kill_times), opt)
        print(f"{name}: {json.dumps(worst(runs[name]))}", flush=True)
    info["load_average_end"] = list(os.getloadavg())
    info["wall_time_s"] = time.perf_counter() - start
    summary = {"info": info, "worst": {k: worst(v) for k, v in runs.items()}, "kills": runs}
    stem = f"kill_sweep_{args.mode}" + ("_translational" if args.components == "translational" else "")
    (args.out / f"{stem}.json").write_text(json.dumps(summary, indent=1))
    figure(runs, args.out / f"{stem}.png")
    failed = [(k, r["t_kill_s"], [c for c, ok in r.get("ok", {"ran": False}).items() if not ok])
              for k, v in runs.items() for r in v if not r["passed"]]  # fmt: skip
    for f in failed:
        print(f"FAILED {f}")
    print(f"wrote {args.out / stem}.json")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
