"""The planner under bad input and faults of its own, over DDS with real processes.

Each test is a row of the safety issue's fault table or a fault injected into the
planner process itself (its controller patched before the node starts), and asserts
the outcome: the mission kept and completed, the planner alive, nothing non-finite
published, and the diagnostics or log saying why. Lockstep wherever the outcome
does not depend on wall time.
"""

from __future__ import annotations

import collections
import signal
import sys
import time

import numpy as np
import pytest

from bench.long_mission import lawnmower, peak_rss_mb
from nodes_support import (
    CFG,
    FLOWN_TILT_MARGIN_RAD,
    LOCKSTEP,
    REALTIME,
    SHORT,
    THESIS,
    Recorder,
    assert_flown,
    start_nodes,
)
from oracle import assert_commands_within_bounds, assert_flown_within_tilt
from ros_harness import ProbeNode, ProcessGroup, executable
from vhmpc_ros.core.controller import WINDOW_PHASES
from vhmpc_ros.core.params import Mission

pytestmark = pytest.mark.ros

STARTUP_TIMEOUT_S = 60.0
EXIT_TIMEOUT_S = 20.0  # a clean stop takes 0.2-0.3 s idle; a hung one never ends
ERROR = 2
ODOM_TIMEOUT_S = 0.3  # the planner's odom_timeout_s
NO_BUDGET = ("-p", "mpc.solve_budget_s:=0.0")  # realtime flights that complete on a loaded machine
COPIES = 100  # copies of the flying mission published at once


def _odometry(x: np.ndarray, probe: ProbeNode):
    """Return odometry of x stamped now; a non-finite x gives a message with a NaN velocity."""
    from msg_adapters import odometry_from_state

    msg = odometry_from_state(np.nan_to_num(x), probe.node.get_clock().now())
    if not np.all(np.isfinite(x)):
        msg.twist.twist.linear.x = float("nan")
    return msg


def test_stale_or_invalid_odometry_stops_the_setpoints_and_says_so(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    from nav_msgs.msg import Odometry

    from msg_adapters import seconds_from_time
    from vhmpc_ros.ros import qos

    procs.start("planner", [executable("planner"), "--ros-args", *REALTIME])
    rec = Recorder(ros_node)
    odom_pub = ros_node.node.create_publisher(Odometry, "odom", qos.ODOM)
    x = np.zeros(12)
    x[2] = 1.0

    def pumping(done, state=x):
        odom_pub.publish(_odometry(state, ros_node))
        return done()

    procs.wait_for(lambda: pumping(lambda: rec.waypoints_pub.get_subscription_count() > 0 and rec.commands),
                   STARTUP_TIMEOUT_S, what="setpoints", spin=ros_node)  # fmt: skip
    rec.publish(SHORT)
    procs.wait_for(lambda: pumping(lambda: (s := rec.status(1)) and s["source"] == "solved"),
                   STARTUP_TIMEOUT_S, what="a solved cycle", spin=ros_node)  # fmt: skip

    def reported(text: str) -> float | None:
        hits = [v for level, message, v in rec.planner if level == ERROR and text in message]
        return float(hits[0]["time_s"]) if hits else None

    # Odometry stops: the planner stops commanding (no open-loop hover) and says so.
    last = _odometry(x, ros_node)
    last_odom_s = seconds_from_time(last.header.stamp)  # the planner ages odometry by its stamp
    odom_pub.publish(last)

    def stale_reports() -> list[float]:
        return [float(v["time_s"]) for level, m, v in rec.planner if level == ERROR and "odometry stale" in m]

    procs.wait_for(lambda: len([t for t in stale_reports() if t > last_odom_s]) >= 3, 10.0,
                   what="three stale reports", spin=ros_node)  # fmt: skip
    # A setpoint is stamped with the time it applies: now + the link's lead (diagnostics), and each
    # tick sends the schedule of the next command_ahead_s too.
    lead_s = max(float(v["setpoint_lead_ms"]) for _, _, v in rec.planner) * 1e-3
    ahead_s = CFG.planner.command_ahead_s
    late = [t for t, _ in rec.commands if t > last_odom_s + ODOM_TIMEOUT_S + lead_s + ahead_s + 1e-3]
    assert not late, f"{len(late)} setpoints computed more than {ODOM_TIMEOUT_S} s after the last odometry"
    # Invalid odometry: the same.
    procs.wait_for(lambda: pumping(lambda: reported("odometry invalid"), x * np.nan),
                   10.0, what="the non-finite report", spin=ros_node)  # fmt: skip
    invalid_s = reported("odometry invalid")
    for _ in range(20):
        pumping(lambda: None, x * np.nan)
        ros_node.spin_once(0.01)
    assert not [t for t, _ in rec.commands if t > invalid_s + lead_s + ahead_s + 1e-3]
    # Odometry back: setpoints again, closed loop.
    n_before = len(rec.commands)
    procs.wait_for(lambda: pumping(lambda: len(rec.commands) > n_before + 20), 10.0,
                   what="setpoints after the odometry came back", spin=ros_node)  # fmt: skip

    assert rec.rejected["cmd_wrench"] == 0
    status = rec.status(1)
    assert int(status["odom_losses"]) >= 1 and int(status["odom_errors"]) >= 1
    procs.wait_for_output("planner", r"odometry stale .*: not commanding", 5.0)
    procs.wait_for_output(
        "planner", r"odometry rejected: odometry: non-finite value nan at twist\.linear\.x", 5.0
    )
    procs.wait_for_output("planner", r"odometry back after", 5.0)
    assert procs.stop_all() == {"planner": 0}, procs.report()


def test_refused_and_repeated_lists_leave_the_flying_mission_alone(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    """1000 poses, a pose at 1e9 m, then 100 copies of the flying mission: mission 1 flies on.

    The thesis mission (9.9 s), so that it is still flying when the refusals arrive: a
    lockstep flight may run faster than the wall clock on an idle machine.
    """
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(THESIS)
    procs.wait_for(lambda: rec.status(1) is not None, STARTUP_TIMEOUT_S, "mission 1", spin=ros_node)
    start = rec.mission_start_s(1)
    procs.wait_for(lambda: rec.odom[-1][0] > start + 0.5, 60.0, "0.5 s of flight", spin=ros_node)

    ring = np.array([[np.cos(a), np.sin(a), 1.0] for a in np.linspace(0.0, 2 * np.pi, 1000)]) * [5, 5, 1]
    refused = [Mission(ring[:-1], ring[-1]), Mission(np.zeros((0, 3)), np.array([1e9, 1e9, 1e9]))]
    for k, mission in enumerate(refused, start=1):
        rec.publish(mission)
        procs.wait_for(lambda n=k: len(rec.waypoint_errors) >= n, 20.0, f"refusal {k}", spin=ros_node)
    for _ in range(COPIES):  # the same mission at up to 50 Hz (a count, not a wall-clock span)
        rec.publish(THESIS)
        ros_node.spin_once(0.02)
    rec.wait_captured(procs, 1)

    reasons = [message for _, message, _ in rec.waypoint_errors]
    assert (
        "1000 poses, more than max_waypoints = 500" in reasons[0] and "mission 1 keeps flying" in reasons[0]
    )
    assert "outside the workspace" in reasons[1] and "mission 1 keeps flying" in reasons[1]
    assert all(level == ERROR for level, _, _ in rec.waypoint_errors)
    assert {v["mission_id"] for _, _, v in rec.planner} == {"1"}  # no restart, no new number
    assert rec.mission_start_s(1) == start
    assert int(rec.status(1)["missions_duplicate"]) >= 5  # the copies that arrived (depth 1), all ignored
    assert_flown(rec, THESIS)
    log = procs["planner"].output()
    assert log.count("identical to mission 1") == 1  # logged once
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


SETTLING_TILT_MARGIN_RAD = 0.15  # 1.35 rad: a mission started while the vehicle settles


def test_a_second_planner_is_detected_and_yields(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    """A second planner comes up while mission 1 flies; mission 2 then reaches both."""
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    procs.wait_for(lambda: rec.status(1) is not None, STARTUP_TIMEOUT_S, "mission 1", spin=ros_node)

    procs.start("planner2", [executable("planner"), "--ros-args", *LOCKSTEP])
    procs.wait_for_output("planner2", r"another (publisher|node named).*: not commanding while it lasts",
                          STARTUP_TIMEOUT_S)  # fmt: skip
    procs.wait_for_output("planner", r"another (publisher|node named).*: keeping mission 1 flying", 30.0)
    rec.wait_captured(procs, 1)
    # Seeing planner 1's command publisher does not mean planner2 has matched the test's
    # waypoint publisher yet: mission 2 must reach both.
    procs.wait_for(lambda: rec.waypoints_pub.get_subscription_count() >= 2, STARTUP_TIMEOUT_S,
                   "both planners subscribed to the waypoints", spin=ros_node)  # fmt: skip
    second = Mission(np.array([[2.0, 2.0, 3.0]]), np.array([0.0, 2.0, 3.0]), 0.0)
    rec.publish(second)
    procs.wait_for_output("planner2", r"mission 1 received", STARTUP_TIMEOUT_S)  # its own numbering
    procs.wait_for(lambda: rec.captured(2) and rec.odom[-1][0] > float(rec.status(2)["capture_time_s"]) + 0.5,
                   150.0, "mission 2 captured", spin=ros_node)  # fmt: skip
    # planner2 builds its first NLPs for it while planner 1 (NLPs built) answers every lockstep
    # step: it starts flying later, and its statuses come after mission 2's capture (the one
    # failure in three full runs, then 3 in 15 runs of this test alone: the record ended first).
    silent = lambda: [v for _, m, v in rec.planner if v["phase"] != "idle" and "not commanding" in m]  # noqa: E731
    procs.wait_for(lambda: silent(), 60.0, "planner2's statuses of mission 2", spin=ros_node)

    # Each planner numbers its own missions: planner2 calls the second mission its first.
    mine = [v for level, m, v in rec.planner if v["mission_id"] == "2" and "keeps flying" in m]
    theirs = silent()
    seen = collections.Counter((v["mission_id"], v["phase"], m.split(": ")[-1]) for _, m, v in rec.planner)
    assert mine and all(v["commanding"] == "true" for v in mine), (seen, procs.report())
    # planner2 flew it silently
    assert theirs and all(v["commanding"] == "false" for v in theirs), (seen, procs.report())
    assert all(level == ERROR for level, m, _ in rec.planner if "another" in m)
    # Mission 2 starts at a step that depends on when the test's message arrives (wall time), up
    # to 0.4 s after mission 1's capture, from a vehicle still settling into its hold: measured
    # 1.131-1.241 rad in 10 runs (6 beside a busy core), and 1.274 rad once (the nominal margin
    # allows 1.25 rad).
    assert_flown(rec, second, mission_id=2, tilt_margin_rad=SETTLING_TILT_MARGIN_RAD)
    assert procs.stop("planner2") == 0, procs.report()
    # planner2 was stopped on purpose: only the other two may not exit meanwhile.
    procs.wait_for_output("planner", r"no other publisher any more", 30.0, fail_on_exit=["planner", "plant"])
    assert procs.stop_all() == {"plant": 0, "planner": 0, "planner2": 0}, procs.report()


REPLACEMENT_TILT_MARGIN_RAD = 0.25  # 1.45 rad after a mission replaced in flight: see below


def test_long_lists_are_flown_in_a_window_with_bounded_memory(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    """50 poses replacing a flying mission, then 200: each planned at once, flown, memory bounded.

    A 200-waypoint survey takes about 70 s of flight: the first five waypoints of each are
    flown here; the window, the NLP count and the RSS do not grow with the mission.
    """
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    procs.wait_for(lambda: rec.status(1) is not None, STARTUP_TIMEOUT_S, "mission 1", spin=ros_node)
    start = rec.mission_start_s(1)
    procs.wait_for(lambda: rec.odom[-1][0] > start + 0.5, 60.0, "0.5 s of flight", spin=ros_node)
    last = {}
    for mission_id, n_poses in ((2, 50), (3, 200)):
        mission = lawnmower(n_poses, altitude_m=1.0 + mission_id)  # distinct lists
        sent_s = rec.odom[-1][0]
        rec.publish(mission)
        passed = lambda m=mission_id: (s := rec.status(m)) is not None and int(s["active_waypoint"]) >= 5  # noqa: E731
        procs.wait_for(passed, 90.0, f"mission {mission_id}: five waypoints passed", spin=ros_node)
        # Lockstep: the list is built and solved at the step it arrives (simulated time waits).
        assert rec.mission_start_s(mission_id) - sent_s <= 2 * CFG.mpc.cycle_period_s + 0.05
        statuses = [v for _, _, v in rec.planner if v["mission_id"] == str(mission_id)]
        assert int(statuses[-1]["n_targets"]) == n_poses
        assert max(int(v["n_phases"]) for v in statuses) <= WINDOW_PHASES  # a sliding window
        # Re-solves that miss at a passage fly the previous plan (WARN); none falls back to braking.
        sources = collections.Counter(v["source"] for v in statuses)
        assert sources["solved"] >= 0.5 * len(statuses) and sources["hover"] == 0, sources
        last[n_poses] = statuses[-1]
        assert peak_rss_mb(procs["planner"].pid) <= 400.0
    # The 200-pose window needs no NLP the 50-pose one did not (same windows).
    assert int(last[200]["nlps"]) == int(last[50]["nlps"]) <= 2 * (WINDOW_PHASES + 1)
    times, flown = rec.samples_since(rec.mission_start_s(1))
    # Each list replaces a flying mission at a step that depends on when the test's message
    # arrives (wall time), and the first plan from a moving state overshoots its node bound
    # between nodes: in three idle runs at most 1.240-1.250 rad, above the 1.2 rad bound for
    # 0.09-0.28 s in all; once, in a loaded make test, 1.343 rad. Asserted: well short of a
    # flip and of the plant's attitude guard (1.7 rad), and beyond the bound plus the nominal
    # margin for at most 0.5 s.
    assert_flown_within_tilt(flown, CFG.limits, REPLACEMENT_TILT_MARGIN_RAD)
    tilt = np.max(np.abs(flown[:, 6:8]), axis=1)
    beyond = tilt > CFG.limits.tilt_max_rad + FLOWN_TILT_MARGIN_RAD
    assert np.sum(beyond) * float(np.median(np.diff(times))) <= 0.5, (np.sum(beyond), np.max(tilt))
    assert_commands_within_bounds(np.array([u for _, u in rec.commands]), CFG.limits)
    rec.assert_nothing_rejected()
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


@pytest.mark.parametrize("count", [2, 3])
def test_sigints_in_quick_succession_mid_flight_stop_the_planner_cleanly(
    procs: ProcessGroup, ros_node: ProbeNode, count: int
) -> None:
    """What Ctrl-C on ``timeout 90 planner`` does: SIGINT direct and forwarded, and once more."""
    start_nodes(procs, clock=REALTIME)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(THESIS)
    procs.wait_for(lambda: (s := rec.status(1)) is not None and int(s["cycle"]) >= 10, 60.0,
                   what="ten MPC cycles of the mission", spin=ros_node)  # fmt: skip

    planner = procs["planner"]
    planner.interrupted = True  # the harness must not add a SIGINT of its own
    for _ in range(count):
        planner.signal_group(signal.SIGINT)
        time.sleep(0.001)

    assert planner.wait(timeout=EXIT_TIMEOUT_S) == 0, procs.report()
    assert "Traceback" not in planner.output(), procs.report()
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


# ---- faults injected into the planner process

INJECT = """
import dataclasses, os, sys
import numpy as np
from vhmpc_ros.core import controller, runtime
from vhmpc_ros.ros import planner_node

FAULT = os.environ["VHMPC_TEST_FAULT"]
calls = {"cycle": 0, "runtime": 0}
real_cycle = controller.VhMpc.cycle
real_runtime_cycle = runtime.PlannerRuntime._cycle


class Killed(BaseException):
    pass


def cycle(self, t_s, x):
    calls["cycle"] += 1
    n = calls["cycle"]
    if FAULT == "controller" and 10 <= n < 15:
        raise RuntimeError("injected cycle fault")
    report = real_cycle(self, t_s, x)
    if FAULT == "controller" and 20 <= n < 25 and self.plan is not None:
        self.plan = dataclasses.replace(self.plan, controls=self.plan.controls * np.nan)
    return report


def runtime_cycle(self, now_s):
    calls["runtime"] += self.controller.phase.value == "flying"
    if FAULT == "thread" and calls["runtime"] == 5:  # mid-flight
        raise Killed()  # escapes every handler: the solver thread dies
    return real_runtime_cycle(self, now_s)


# FAULT == "adapters": the node's last guards. A few calls of each output adapter get a
# non-finite argument, so the adapter refuses it and the node must skip that one message.
NAN = float("nan")
CORRUPT = {  # adapter: (the calls corrupted, which argument, how)
    "wrench_from_control": ({100, 150, 200, 250}, 0, lambda u: u * NAN),
    "path_from_plan": ({5, 6}, 1, lambda states: states * NAN),
    "markers_from_scene": ({2}, 0, lambda scene: dataclasses.replace(scene, final_yaw_rad=NAN)),
}


def corrupting(real, which, index, corrupt):
    count = [0]

    def call(*args, **kwargs):
        count[0] += 1
        if count[0] in which:
            args = (*args[:index], corrupt(args[index]), *args[index + 1 :])
        return real(*args, **kwargs)

    return call


if FAULT == "adapters":
    for name, (which, index, corrupt) in CORRUPT.items():
        setattr(planner_node, name, corrupting(getattr(planner_node, name), which, index, corrupt))
controller.VhMpc.cycle = cycle
runtime.PlannerRuntime._cycle = runtime_cycle
sys.argv[0] = "planner"
raise SystemExit(planner_node.main())
"""


def _start_faulty(procs: ProcessGroup, fault: str, clock, planner_args=()) -> None:
    procs.start("plant", [executable("plant"), "--ros-args", *clock])
    procs.start("planner", [sys.executable, "-c", INJECT, "--ros-args", *clock, *planner_args],
                env={"VHMPC_TEST_FAULT": fault})  # fmt: skip


def test_a_controller_that_raises_or_plans_nan_never_reaches_the_vehicle(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    _start_faulty(procs, "controller", LOCKSTEP)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    rec.wait_captured(procs, 1)

    faulty = [(m, v) for level, m, v in rec.planner if level == ERROR]
    assert any("injected cycle fault" in m and v["command_source"] == "brake" for m, v in faulty), faulty
    assert any("not finite" in m for m, _ in faulty), faulty
    status = rec.status(1)
    assert int(status["cycle_exceptions"]) == 5 and int(status["nonfinite_plans"]) >= 1
    assert_flown(rec, SHORT)  # every setpoint finite and in the box, nothing rejected, mission flown
    procs.wait_for_output("planner", r"raised RuntimeError\('injected cycle fault'\)[\s\S]*Traceback", 5.0)
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def test_a_message_its_adapter_refuses_is_skipped_and_the_flight_goes_on(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    """The node's last guard: a setpoint, path or marker array that fails validation is not sent."""
    _start_faulty(procs, "adapters", LOCKSTEP)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    rec.wait_captured(procs, 1)

    for what in ("setpoint", "predicted path", "markers"):
        procs.wait_for_output("planner", rf"{what} not published: .*non-finite", 5.0)
    # Lockstep re-sends an unanswered step, so each skipped setpoint is answered on the re-send:
    # the mission is flown, every setpoint that left the node is finite and in the box.
    assert_flown(rec, SHORT)
    assert rec.paths, "no predicted path at all"
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


@pytest.mark.filterwarnings("ignore")
def test_a_solver_thread_that_dies_mid_flight_is_restarted(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    _start_faulty(procs, "thread", REALTIME, NO_BUDGET)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(THESIS)
    procs.wait_for_output("planner", r"vhmpc_solver thread died; restarted", 120.0)

    def restart_index() -> int | None:
        return next((k for k, s in enumerate(rec.planner) if s[2].get("thread_restarts") == "1"), None)

    # Diagnostics may arrive after the log line: wait for the status that counts the restart,
    # then for five solved cycles after it.
    procs.wait_for(lambda: restart_index() is not None, 30.0, "the restart status", spin=ros_node)
    first = restart_index()
    procs.wait_for(
        lambda: sum(v["source"] == "solved" for _, _, v in rec.planner[first:]) >= 5,
        60.0, "five solved cycles after the restart", spin=ros_node,
    )  # fmt: skip
    level, message, values = rec.planner[first]  # the first status counting the restart reports it
    assert level == ERROR and "vhmpc_solver thread died" in message and values["phase"] == "flying", message
    assert rec.commands and rec.rejected["cmd_wrench"] == 0  # every setpoint finite
    # The flight itself is not judged: in real time on a loaded machine its outcome depends on
    # the load (the lockstep fault tests judge flights).
    procs.wait_for_output("planner", r"vhmpc_solver thread died; restarted", 5.0)
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


@pytest.mark.parametrize("count", [1, 3])
def test_the_sigint_handler_only_raises_a_flag(count: int) -> None:
    """The handler a second signal can interrupt must hold no lock: it assigns one attribute."""
    from vhmpc_ros.ros.node_common import stop_on_signals

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for sig in previous:
            stop = stop_on_signals()
            handler = signal.getsignal(sig)
            for _ in range(count):
                signal.raise_signal(sig)
            assert stop.is_set(), sig
            assert set(handler.__code__.co_names) == {"raised"}  # no call, so no lock taken
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
