"""The planner as a managed node: lifecycle transitions in process, then over DDS between processes.

Over DDS the test's probe node drives the planner with ``lifecycle_msgs/srv/ChangeState``
and reads it back with ``GetState``, as ``ros2 lifecycle set/get`` do; the plant and the
planner run in lockstep, so the flights do not depend on the machine's load.
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from nodes_support import THESIS, Recorder, assert_flown, planner_back, planner_gone, start_nodes
from ros_harness import BOOTSTRAP_GUARD, executable
from sim_plant.failsafe import FailsafeGains, tilt_rad
from test_runtime import CFG, DET, SHORT, flight, lockstep_runtime
from vhmpc_ros.core.controller import VhMpc
from vhmpc_ros.core.runtime import Verdict

FAILSAFE = FailsafeGains()  # the plant's failsafe, as the nodes run it
SERVICE_TIMEOUT_S = 60.0  # a transition's answer (configure builds every NLP: seconds on a loaded machine)
FLIGHT_TIMEOUT_S = 180.0  # wall time for the lockstep flights below on a loaded 2-core machine


def speed(x: np.ndarray) -> float:
    return float(np.linalg.norm(x[3:6]))


# ---- in process: the runtime's side of the transitions


@pytest.fixture(scope="module")
def prepared() -> tuple[VhMpc, int]:
    """Return a controller with every NLP built (shared: building them takes seconds), and how many."""
    ctrl = VhMpc(DET)
    return ctrl, ctrl.prepare_any()


def prepared_runtime(prepared: tuple[VhMpc, int]):
    """Return a lockstep runtime whose prepare_all finds every NLP built already, with odometry at rest."""
    rt, _ = lockstep_runtime()
    assert rt.controller.reuse_solvers(prepared[0])
    assert rt.prepare_all()[0] == 0
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    return rt, f


def test_every_window_of_any_mission_is_built_once(prepared: tuple[VhMpc, int]) -> None:
    ctrl, built = prepared
    windows = ctrl.any_windows()
    rest = {(k, "rest") for k in range(1, ctrl.window_phases + 1)}  # the last targets of any mission
    assert set(windows) == rest | {(ctrl.window_phases, ctrl.window_terminal)}  # and the sliding window
    assert built == 2 * len(windows) == len(ctrl.problems)  # warm and cold of each
    assert ctrl.prepare_any() == 0
    # A mission of any length then builds nothing: the thesis mission, a long one, a one-target one.
    long = type(THESIS)(np.tile(THESIS.waypoints_m.reshape(-1, 3), (3, 1)), THESIS.final_position_m, 0.0)
    for mission in (THESIS, long, SHORT):
        new = VhMpc(DET, mission)
        assert new.reuse_solvers(ctrl)
        new.prepare()
        assert len(new.problems) == built


def test_a_suspended_runtime_commands_nothing_and_wake_replans_from_where_the_vehicle_is(
    prepared: tuple[VhMpc, int],
) -> None:
    rt, f = prepared_runtime(prepared)
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED
    f.steps(60)  # 0.6 s into the flight
    assert f.last().values["mission_nlps_built"] == 0  # configure built them all
    assert speed(f.plant.state) > 0.5
    assert rt.suspend().message == "not commanding: mission 1 kept"
    x = f.plant.state.copy()
    t = f.plant.time_s
    rt.on_odometry(t, x)
    answer = rt.answer_step(t)
    assert answer.setpoint is None and answer.output is None  # the failsafe's turn
    assert rt.setpoint(t) is None and rt.run_cycle(t) is None
    answer = rt.wake()
    assert answer.success and answer.message.startswith("commanding: mission 1 replanned from")
    f.fly_until(lambda: rt.controller.done, 20.0)
    assert rt.controller.done and rt.mission_id == 1


def test_release_drops_the_mission_and_every_nlp_and_the_closed_door_says_why(
    prepared: tuple[VhMpc, int],
) -> None:
    rt, f = prepared_runtime(prepared)
    rt.submit_mission(SHORT)
    f.steps(30)
    rt.suspend()
    answer = rt.release()
    assert answer.success and answer.message.startswith("released ") and "mission 1" in answer.message
    assert rt.controller.problems == () and rt.controller.mission is None
    rt.close_door("unconfigured")
    refused = rt.submit_mission(SHORT)
    assert refused.verdict is Verdict.REJECTED and refused.reason == "unconfigured"
    rt.close_door(None)
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED  # the same list: a new mission
    rt.wake()
    f.fly_until(lambda: rt.controller.done, 20.0)
    assert rt.controller.done and rt.mission_id == 2
    assert f.last().values["mission_nlps_built"] > 0  # built again after the release


def test_realtime_suspension_sends_nothing_and_is_no_stall_of_the_stream(prepared) -> None:
    from sim_plant.plant import Plant
    from test_runtime import STEP_S, ListLog
    from vhmpc_ros.core.controller import CommandSource
    from vhmpc_ros.core.runtime import PlannerRuntime, RuntimeSettings

    wall = [0.0]
    log = ListLog()
    settings = RuntimeSettings(lockstep=False, latency_compensation=False)
    rt = PlannerRuntime(DET, settings, log=log, wall=lambda: wall[0])
    assert rt.controller.reuse_solvers(prepared[0])
    plant = Plant(CFG.vehicle, CFG.limits)

    def tick(t: float) -> np.ndarray | None:
        wall[0] += STEP_S
        rt.on_odometry(t, plant.state)
        u = rt.setpoint(t)
        plant.advance(u, STEP_S)  # None: the plant holds its last input (the test's stand-in failsafe)
        return u

    rt.on_odometry(0.0, plant.state)
    rt.submit_mission(SHORT)
    assert rt.build_pending()
    t = 0.0
    for k in range(50):  # 0.5 s of flight, a cycle every 0.1 s
        t = k * STEP_S
        if k % 10 == 0:
            rt.run_cycle(t)
        assert tick(t) is not None
    assert rt.suspend().success and rt.suspended
    for k in range(300):  # 3 s suspended: nothing commanded, no cycle
        assert tick(t + (k + 1) * STEP_S) is None
        assert rt.run_cycle(t) is None
    t += 3.0
    answer = rt.wake()
    assert answer.message.startswith("commanding: mission 1 replanned from")
    assert tick(t) is not None and rt.law.source is CommandSource.HOVER  # braking until the replan
    out = rt.run_cycle(t)
    assert out.status.values["setpoint_gap_max_ms"] <= 1e3 * STEP_S + 1e-6  # the pause is no stall
    assert log.count("warning", "setpoint stream stalled") == 0
    assert not rt.wake().success and rt.suspend().success and not rt.suspend().success


class FakeNode:
    """What PlannerLifecycle needs of the planner node, recorded."""

    def __init__(self, runtime) -> None:
        from test_runtime import ListLog

        self.runtime = runtime
        self.log = ListLog()
        self.statuses: list = []
        self.streaming = False
        self.exit_delay_s: float | None = None

    def get_logger(self):
        return self.log

    def open_command_stream(self) -> None:
        self.streaming = True

    def close_command_stream(self) -> None:
        self.streaming = False

    def publish_status(self, name: str, status) -> None:
        self.statuses.append((name, status))

    def exit_soon(self, delay_s: float) -> None:
        self.exit_delay_s = delay_s


def test_every_transition_in_process_and_a_failed_configure_says_why(prepared) -> None:
    from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn

    from vhmpc_ros.core.runtime import Level
    from vhmpc_ros.ros.lifecycle import LIFECYCLE_STATUS, UNCONFIGURED_REASON, PlannerLifecycle

    rt, _ = prepared_runtime(prepared)
    node = FakeNode(rt)
    life = PlannerLifecycle(node, prepare_all=True)
    state = LifecycleState(state_id=1, label="unconfigured")
    assert rt.suspended and rt.submit_mission(SHORT).reason == UNCONFIGURED_REASON

    def broken() -> tuple[int, float]:
        raise RuntimeError("no memory for the NLPs")

    rt.prepare_all, working = broken, rt.prepare_all
    assert life.on_configure(state) == TransitionCallbackReturn.FAILURE
    name, status = node.statuses[-1]
    assert name == LIFECYCLE_STATUS and status.level is Level.ERROR
    assert "on_configure failed: RuntimeError('no memory for the NLPs')" in status.message
    assert node.log.count("error", "Traceback") == 1
    assert rt.submit_mission(SHORT).verdict is Verdict.REJECTED  # still unconfigured
    rt.prepare_all = working

    ok = TransitionCallbackReturn.SUCCESS
    assert life.on_configure(state) == ok and node.statuses[-1][1].values["state"] == "inactive"
    assert rt.submit_mission(SHORT).verdict is Verdict.ACCEPTED and rt.suspended and not node.streaming
    assert life.on_activate(state) == ok and node.streaming and not rt.suspended
    assert life.on_deactivate(state) == ok and not node.streaming and rt.suspended
    assert life.on_cleanup(state) == ok and rt.controller.problems == ()
    assert node.statuses[-1][1].message.startswith("unconfigured: released ")
    assert life.on_shutdown(state) == ok and node.exit_delay_s is not None
    assert node.statuses[-1][1].values["state"] == "finalized"


@pytest.mark.parametrize(
    "argv, reason",
    [
        (["set", "/planner"], "set takes a transition"),
        (["get", "/planner", "configure"], "set takes a transition (get takes none)"),
        (["set", "/planner", "launch"], "invalid choice: 'launch'"),
    ],
)
def test_the_lifecycle_command_refuses_bad_arguments_with_the_reason(argv, reason, capsys) -> None:
    from vhmpc_ros.tools.commands import lifecycle

    assert lifecycle.main(argv) == 2
    assert reason in capsys.readouterr().err


def test_the_lifecycle_and_trigger_commands_say_when_no_node_answers(capsys) -> None:
    from vhmpc_ros.tools.commands import lifecycle, trigger

    assert lifecycle.main(["get", "/nobody_here", "--timeout-s", "0.5"]) == 2
    assert "no service /nobody_here/get_state within 0.5 s" in capsys.readouterr().err
    assert trigger.main(["/nobody_here/hold", "--timeout-s", "0.5"]) == 2
    assert "no service /nobody_here/hold within 0.5 s" in capsys.readouterr().err


# ---- over DDS


class Lifecycle:
    """The probe's ChangeState / GetState clients of one lifecycle node."""

    def __init__(self, procs, probe, node: str = "/planner") -> None:
        from lifecycle_msgs.srv import ChangeState, GetState

        self.procs, self.probe = procs, probe
        self.change = probe.node.create_client(ChangeState, f"{node}/change_state")
        self.get = probe.node.create_client(GetState, f"{node}/get_state")
        for client in (self.change, self.get):
            procs.wait_for(client.service_is_ready, SERVICE_TIMEOUT_S, what=client.srv_name, spin=probe)

    def _call(self, client, request, what: str):
        future = client.call_async(request)
        self.procs.wait_for(future.done, SERVICE_TIMEOUT_S, what=what, spin=self.probe)
        return future.result()

    def state(self) -> str:
        from lifecycle_msgs.srv import GetState

        return self._call(self.get, GetState.Request(), "GetState").current_state.label

    def set(self, transition: str) -> bool:
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        ids = {
            "configure": Transition.TRANSITION_CONFIGURE,
            "activate": Transition.TRANSITION_ACTIVATE,
            "deactivate": Transition.TRANSITION_DEACTIVATE,
            "cleanup": Transition.TRANSITION_CLEANUP,
        }
        request = ChangeState.Request()
        if transition == "shutdown":
            request.transition.label = "shutdown"
        else:
            request.transition.id = ids[transition]
        return self._call(self.change, request, f"ChangeState {transition}").success


class Statuses:
    """Every ``planner: lifecycle`` and ``planner: waypoints`` status, in arrival order."""

    def __init__(self, probe) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        from vhmpc_ros.ros import qos

        self.lifecycle: list[tuple[str, dict[str, str]]] = []
        self.waypoints: list[str] = []
        probe.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos.DIAGNOSTICS)

    def _on_diag(self, msg) -> None:
        for s in msg.status:
            if s.name == "planner: lifecycle":
                self.lifecycle.append((s.message, {kv.key: kv.value for kv in s.values}))
            elif s.name == "planner: waypoints":
                self.waypoints.append(s.message)


def vhmpc_cli(procs, *argv: str) -> subprocess.CompletedProcess:
    """Run ``vhmpc ARGV`` in the test's ROS environment (bounded); return what it did."""
    env = {k: v for k, v in procs.env.items() if k != BOOTSTRAP_GUARD}
    command = [executable("vhmpc"), *argv]
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=2 * SERVICE_TIMEOUT_S)


def _no_commander(probe) -> bool:
    return probe.node.count_publishers("/cmd_wrench") == 0


@pytest.mark.ros
def test_managed_planner_configure_activate_deactivate_cleanup_shutdown_over_dds(procs, ros_node) -> None:
    start_nodes(procs, planner_args=("-p", "autostart:=false"))
    rec = Recorder(ros_node)
    statuses = Statuses(ros_node)
    life = Lifecycle(procs, ros_node)
    rec.wait_ready(procs)
    assert life.state() == "unconfigured" and _no_commander(ros_node)

    # Unconfigured: a mission is refused with the reason, nothing is lost but that message.
    rec.publish(THESIS)
    procs.wait_for(lambda: statuses.waypoints, 30.0, what="the refusal", spin=ros_node)
    assert "unconfigured: configure it first" in statuses.waypoints[-1]

    # Configure with the package's own stand-in for `ros2 lifecycle set` (no ros2cli wheels exist).
    cli = vhmpc_cli(procs, "lifecycle", "set", "/planner", "configure")
    assert cli.returncode == 0, (cli.stdout, cli.stderr, procs.report())
    assert cli.stdout.splitlines() == ["Transitioning successful", "inactive [2]"]
    assert life.state() == "inactive"
    procs.wait_for(lambda: statuses.lifecycle, 30.0, what="the lifecycle status", spin=ros_node)
    message, values = statuses.lifecycle[-1]
    nlps, prepare_s = int(values["nlps_prepared"]), float(values["prepare_s"])
    assert values["state"] == "inactive" and nlps >= 2 * VhMpc(CFG).window_phases and prepare_s > 0
    # Inactive: the mission is accepted, nothing is commanded (no publisher on cmd_wrench at all).
    rec.publish(THESIS)
    procs.wait_for_output("planner", r"mission 1 received", 30.0)
    for _ in range(20):  # 1 s of watching
        ros_node.spin_once(0.05)
    assert not rec.commands and not rec.planner and _no_commander(ros_node)

    # Activate: the mission flies, its first plan without any NLP build.
    assert life.set("activate") and life.state() == "active"
    procs.wait_for(lambda: rec.status(1), 60.0, what="mission 1's first status", spin=ros_node)
    first = rec.status(1)
    assert int(first["mission_nlps_built"]) == 0 and int(first["nlps"]) == nlps
    assert float(first["mission_build_s"]) < 0.1 * prepare_s  # the planner's own clock: no build
    procs.wait_for(
        lambda: rec.odom[-1][0] > rec.mission_start_s(1) + 1.5, FLIGHT_TIMEOUT_S, what="1.5 s", spin=ros_node
    )

    # Deactivate mid-flight: the planner stops commanding, the plant's failsafe brings it to rest.
    assert life.set("deactivate") and life.state() == "inactive"
    planner_gone(ros_node, procs)  # the plant's failsafe engages 0.5 s (wall) after its last answer
    procs.wait_for(lambda: _no_commander(ros_node), 30.0, what="cmd_wrench unpublished", spin=ros_node)
    t_off, x_off = rec.odom[-1]
    v_off = speed(x_off)
    assert v_off > 3.0  # it was flying fast
    n_commands = len(rec.commands)
    procs.wait_for(
        lambda: (
            rec.plant and rec.plant[-1][2].get("failsafe_phase") == "hold" and speed(rec.odom[-1][1]) < 0.1
        ),
        60.0,
        what="the failsafe holding the vehicle at rest",
        spin=ros_node,
    )
    assert len(rec.commands) == n_commands  # not one setpoint from the inactive planner
    times, states = rec.samples_since(t_off)
    x_rest = states[-1]
    # Upright throughout: never tilted beyond the hand-over's tilt or the failsafe's braking bound.
    assert np.max(tilt_rad(states)) <= max(tilt_rad(x_off), FAILSAFE.arrest_tilt_max_rad) + 0.05
    assert tilt_rad(x_rest) < 0.05
    # Near where it was: half a second at v_off (levelling), then the braking distance at the
    # failsafe's weakest commanded deceleration (stopping a climb: descent_accel_max_mps2).
    dist = float(np.linalg.norm(x_rest[0:3] - x_off[0:3]))
    assert dist <= 0.5 * v_off + v_off**2 / (2 * FAILSAFE.descent_accel_max_mps2), (dist, v_off)

    # Activate again: the mission is replanned from where the vehicle is and flown to the end.
    planner_back(ros_node, procs)
    assert life.set("activate")
    rec.wait_captured(procs, 1, timeout_s=FLIGHT_TIMEOUT_S)
    assert np.linalg.norm(rec.odom[-1][1][0:3] - THESIS.final_position_m) <= CFG.mpc.waypoint_tolerance_m
    rec.assert_nothing_rejected()

    # Cleanup releases the NLPs and the mission; shutdown ends the process cleanly.
    assert life.set("deactivate") and life.set("cleanup") and life.state() == "unconfigured"
    procs.wait_for(
        lambda: statuses.lifecycle[-1][1]["state"] == "unconfigured", 30.0, what="cleanup", spin=ros_node
    )
    assert statuses.lifecycle[-1][0].startswith(f"unconfigured: released {nlps} NLPs and mission 1")
    assert life.set("shutdown")
    assert procs["planner"].wait(timeout=30.0) == 0, procs.report()


@pytest.mark.ros
def test_a_standby_planner_takes_the_mission_over_when_the_active_one_is_deactivated(procs, ros_node) -> None:
    from diagnostic_msgs.msg import DiagnosticArray

    from nodes_support import LOCKSTEP, diag_values
    from nodes_support import SHORT as HOP
    from vhmpc_ros.ros import qos

    # The standby: in its own namespace (its statuses apart), on the pair's topics by remapping.
    topics = ("odom", "waypoints", "cmd_wrench", "vhmpc/predicted_path", "vhmpc/active_target")
    standby_args = ["-r", "__ns:=/standby", *(a for t in topics for a in ("-r", f"{t}:=/{t}"))]
    start_nodes(procs)
    procs.start(
        "standby", [executable("planner"), "--ros-args", *LOCKSTEP, "-p", "autostart:=false", *standby_args]
    )
    rec = Recorder(ros_node)
    standby: list[dict[str, str]] = []
    ros_node.node.create_subscription(
        DiagnosticArray,
        "/diagnostics",
        lambda m: standby.extend(diag_values(s) for s in m.status if s.name == "standby/planner: mpc"),
        qos.DIAGNOSTICS,
    )
    active, spare = Lifecycle(procs, ros_node), Lifecycle(procs, ros_node, "/standby/planner")
    rec.wait_ready(procs)
    assert spare.set("configure") and _one_commander(ros_node)  # inactive: not a commander
    rec.publish(HOP)  # both take it; only the active one flies it
    procs.wait_for(lambda: rec.odom[-1][0] > 0.8, FLIGHT_TIMEOUT_S, what="0.8 s of flight", spin=ros_node)
    assert not standby

    assert active.set("deactivate")
    planner_gone(ros_node, procs)
    procs.wait_for(lambda: _no_commander(ros_node), 30.0, what="no commander", spin=ros_node)
    t_off = rec.odom[-1][0]
    planner_back(ros_node, procs)
    assert spare.set("activate")

    def captured() -> bool:
        return bool(standby) and standby[-1]["phase"] == "captured"

    procs.wait_for(captured, FLIGHT_TIMEOUT_S, what="the standby's capture", spin=ros_node)
    assert float(standby[0]["mission_start_s"]) >= t_off - 1e-9  # planned from where the vehicle was
    assert np.linalg.norm(rec.odom[-1][1][0:3] - HOP.final_position_m) <= CFG.mpc.waypoint_tolerance_m
    # Never two commanders: the standby commanded only with no other publisher on cmd_wrench (its
    # activation looks at the graph at once, not at its view from its time as a standby).
    assert all(v["conflict"] == "" or v["commanding"] == "false" for v in standby)
    assert standby[-1]["conflict"] == "" and _one_commander(ros_node)
    rec.assert_nothing_rejected()


def _one_commander(probe) -> bool:
    return probe.node.count_publishers("/cmd_wrench") == 1


@pytest.mark.ros
def test_default_start_is_active_and_flies_the_thesis_mission(procs, ros_node) -> None:
    start_nodes(procs)  # no autostart parameter: configured and activated at start
    rec = Recorder(ros_node)
    life = Lifecycle(procs, ros_node)
    rec.wait_ready(procs)
    assert life.state() == "active"
    rec.publish(THESIS)
    rec.wait_captured(procs, 1, timeout_s=FLIGHT_TIMEOUT_S)
    assert_flown(rec, THESIS)
    assert int(rec.status(1)["mission_nlps_built"]) > 0  # built when the mission came, as before
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()
