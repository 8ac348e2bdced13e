"""hold / resume / cancel: the runtime's verbs in a lockstep flight, then the planner's services over DDS."""

from __future__ import annotations

import numpy as np
import pytest

from test_runtime import CFG, OTHER, SHORT, flight, flying_short, lockstep_runtime
from vhmpc_ros.core.controller import Phase
from vhmpc_ros.core.params import Mission
from vhmpc_ros.core.runtime import Verdict

RHO = CFG.mpc.waypoint_tolerance_m


def speed(x: np.ndarray) -> float:
    return float(np.linalg.norm(x[3:6]))


def test_hold_hovers_where_it_is_and_resume_finishes_the_mission() -> None:
    rt, _, f = flying_short(60)  # 0.6 s into the flight: moving
    assert speed(f.plant.state) > 0.5
    answer = rt.hold()
    at = f.plant.state[0:3].copy()
    assert answer.success and "holding at" in answer.message and "mission 1 kept" in answer.message
    f.steps(400)  # 4 s held
    x = f.plant.state
    assert speed(x) < 0.1 and np.linalg.norm(x[0:3] - at) < 2.0  # stopped near where it was held
    assert not rt.controller.done and rt.controller.phase is Phase.FLYING and rt.mission_id == 1
    assert f.last().values["held"] is True and "holding at" in f.last().message
    assert rt.hold().message.startswith("already holding")

    answer = rt.resume()
    assert answer.success and "resumed mission 1: replanning from" in answer.message
    f.fly_until(lambda: rt.controller.done, 20.0)
    assert rt.controller.done and rt.mission_id == 1
    assert np.linalg.norm(f.plant.state[0:3] - SHORT.final_position_m) <= RHO
    assert f.last().values["held"] is False
    assert not rt.resume().success  # not holding any more


def test_cancel_drops_the_mission_and_hovers() -> None:
    rt, _, f = flying_short(60)
    answer = rt.cancel()
    assert answer.success and answer.message.startswith("cancelled mission 1: hovering at")
    f.steps(500)
    x = f.plant.state
    assert speed(x) < 0.1 and rt.controller.phase is Phase.IDLE and not rt.controller.done
    assert np.linalg.norm(x[0:3] - SHORT.final_position_m) > RHO  # it did not go on to the end
    assert f.last().values["phase"] == "idle"
    assert not rt.cancel().success  # nothing left to cancel
    # The same list published again is a new mission, flown to the end.
    again = rt.submit_mission(SHORT)
    assert again.verdict is Verdict.ACCEPTED and again.mission_id == 2
    f.fly_until(lambda: rt.controller.done, 20.0)
    assert rt.controller.done and rt.mission_id == 2


def test_cancel_also_drops_a_mission_waiting_to_start() -> None:
    rt, _, f = flying_short(30)
    assert rt.submit_mission(OTHER).verdict is Verdict.ACCEPTED  # mission 2, not started yet
    answer = rt.cancel()
    assert answer.success and "mission 2 (waiting)" in answer.message
    f.steps(300)
    assert rt.mission_id == 1 and rt.controller.phase is Phase.IDLE


def test_hold_before_any_odometry_says_why_not() -> None:
    rt, _ = lockstep_runtime()
    answer = rt.hold()
    assert not answer.success and "no odometry" in answer.message
    f = flight(rt)
    rt.on_odometry(0.0, f.plant.state)
    answer = rt.hold()
    assert answer.success and answer.message == "holding at [0.0, 0.0, 0.0] m: no mission flying"


# ---- over DDS: the planner's services and its markers, between separate processes


def _trigger(procs, probe, name: str):
    from std_srvs.srv import Trigger

    client = probe.node.create_client(Trigger, name)
    procs.wait_for(client.service_is_ready, 60.0, what=f"service {name}", spin=probe)
    future = client.call_async(Trigger.Request())
    procs.wait_for(future.done, 30.0, what=f"the answer of {name}", spin=probe)
    return future.result()


@pytest.mark.ros
def test_services_hold_resume_cancel_and_latched_markers_over_dds(procs, ros_node) -> None:
    from visualization_msgs.msg import MarkerArray

    from nodes_support import SHORT as NODE_SHORT
    from nodes_support import Recorder, start_nodes
    from test_lifecycle import vhmpc_cli
    from vhmpc_ros.ros import qos

    start_nodes(procs)  # lockstep plant and planner
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(NODE_SHORT)
    procs.wait_for(lambda: rec.odom and rec.odom[-1][0] > 0.6, 120.0, what="0.6 s of flight", spin=ros_node)

    answer = _trigger(procs, ros_node, "/planner/hold")
    assert answer.success and "holding at" in answer.message and "mission 1 kept" in answer.message
    t_hold = rec.odom[-1][0]
    procs.wait_for(lambda: rec.odom[-1][0] > t_hold + 4.0, 120.0, what="4 s held", spin=ros_node)
    assert speed(rec.odom[-1][1]) < 0.1 and not rec.captured(1)
    assert rec.status(1)["held"] == "true"

    cli = vhmpc_cli(procs, "trigger", "/planner/resume")  # as ros2 service call does, without ros2cli
    assert cli.returncode == 0, (cli.stdout, cli.stderr)
    assert cli.stdout.startswith("success: true, message: 'resumed mission 1: replanning from")
    rec.wait_captured(procs, 1)
    assert np.linalg.norm(rec.odom[-1][1][0:3] - NODE_SHORT.final_position_m) <= RHO

    # A viewer that subscribes late gets the latest scene (transient local): every target passed.
    scenes: list[MarkerArray] = []
    ros_node.node.create_subscription(MarkerArray, "/vhmpc/markers", scenes.append, qos.MARKERS)
    procs.wait_for(lambda: scenes, 30.0, what="the latched markers", spin=ros_node)
    spheres = [m for m in scenes[-1].markers if m.ns in ("waypoints", "final") and m.type == m.SPHERE]
    assert len(spheres) == 2 and all(m.color.g > m.color.r for m in spheres)  # green: passed
    assert any(m.ns == "trail" and len(m.points) > 10 for m in scenes[-1].markers)

    other = Mission(np.array([[-2.0, 2.0, 2.0]]), np.array([-2.0, -1.0, 2.0]), 0.0)
    rec.publish(other)
    procs.wait_for(
        lambda: (s := rec.status(2)) and s["phase"] == "flying", 120.0, what="mission 2", spin=ros_node
    )
    answer = _trigger(procs, ros_node, "/planner/cancel")
    assert answer.success and answer.message.startswith("cancelled mission 2: hovering at")
    t_cancel = rec.odom[-1][0]
    procs.wait_for(
        lambda: rec.odom[-1][0] > t_cancel + 4.0, 120.0, what="4 s after the cancel", spin=ros_node
    )
    assert speed(rec.odom[-1][1]) < 0.1 and not rec.captured(2)
    assert rec.planner[-1][2]["phase"] == "idle"
    cli = vhmpc_cli(procs, "trigger", "/planner/resume")  # nothing held: refused, and why
    assert cli.returncode == 1 and cli.stdout == "success: false, message: 'not holding: nothing to resume'\n"
    rec.assert_nothing_rejected()
