"""Closed loop over DDS: the planner and plant processes fly missions in lockstep.

The test process publishes the waypoints with rclpy and judges each flight
itself from the plant's odometry (passage along the path between samples,
capture of the final rest state), independently of the planner's own view.
"""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import Pose, PoseArray

from nodes_support import (
    RHO_M,
    SHORT,
    THESIS,
    Recorder,
    assert_flown,
    judge_flight,
    start_nodes,
)
from ros_harness import ProbeNode, ProcessGroup
from vhmpc_ros.core.params import Mission

pytestmark = pytest.mark.ros

ADMISSIBLE_W = 1.0  # the bound the in-process closed-loop tests fly with


def test_thesis_mission_in_lockstep(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)

    rec.publish(THESIS)
    rec.wait_captured(procs, 1)

    verdict = assert_flown(rec, THESIS)  # passage, capture, bounds, nothing rejected
    # Measured: closest approaches 0.1 / 5.4 / 1.7 / 0.6 mm (as in process); 5 cm is ten times the worst.
    assert max(verdict.closest_m) < 0.05, verdict.closest_m
    # Measured 9.90 s of simulated time (in process 9.895 s); 3 % either side.
    assert 9.6 < verdict.capture_time_s - rec.mission_start_s(1) < 10.2
    assert len(rec.commands) > 900 and rec.paths, "setpoints and predicted paths were published"
    status = rec.status(1)
    assert status["clock_mode"] == "lockstep"
    assert float(status["mission_start_s"]) == 0.0  # lockstep time starts with the mission
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def test_thesis_mission_under_a_bounded_disturbance(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    disturbance = ["-p", f"disturbance.bound:={ADMISSIBLE_W}", "-p", "disturbance.profile:=random",
                   "-p", "disturbance.seed:=1"]  # fmt: skip
    start_nodes(procs, plant_args=disturbance)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)

    rec.publish(THESIS)
    rec.wait_captured(procs, 1)

    # A disturbance acting on the attitude itself is not bounded by the plan: measured
    # 1.390 rad here (+0.19 past the bound), 2.26 rad in process with another sequence
    # (test_closed_loop). Margin: the measured overshoot plus a quarter.
    verdict = assert_flown(rec, THESIS, tilt_margin_rad=0.25)
    assert max(verdict.closest_m) < 0.3, verdict.closest_m
    procs.wait_for(lambda: rec.plant, 10.0, what="plant diagnostics", spin=ros_node)
    applied = float(rec.plant[-1][2]["max_disturbance_norm"])
    assert 0.5 * ADMISSIBLE_W < applied <= ADMISSIBLE_W + 1e-9
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def test_a_mission_replaced_mid_flight_is_replanned_from_the_current_state(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    first = Mission(np.array([[6.0, 0.0, 4.0]]), np.array([6.0, 6.0, 4.0]), 0.0)
    second = Mission(np.array([[0.0, 3.0, 3.0]]), np.array([-1.0, 3.0, 1.0]), 0.0)
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(first)
    procs.wait_for(
        lambda: rec.odom and np.linalg.norm(rec.odom[-1][1][0:3]) > 2.0,
        60.0,
        what="the vehicle 2 m away from the start",
        spin=ros_node,
    )

    rec.publish(second)
    rec.wait_captured(procs, 2)

    start = rec.mission_start_s(2)
    first_plan = next(p for p in rec.paths if abs(p.stamp_s - start) < 1e-6)
    measured = next(x for t, x in rec.odom if abs(t - start) < 1e-6)
    assert np.linalg.norm(first_plan.positions_m[0] - measured[0:3]) < 1e-3  # from the measured state
    assert np.linalg.norm(measured[0:3]) > 2.0  # ... which was mid-flight, not the start
    assert np.linalg.norm(measured[3:6]) > 1.0  # ... and moving
    # The replanned flight stays upright (before the node tilt bound was tightened on plans that
    # leave the box between nodes: pitch -1.47 rad, then rolled through +-pi), within the tilt
    # bound plus the nominal flight's margin (measured 1.233 rad).
    assert_flown(rec, second, mission_id=2)
    t_first, x_first = rec.samples_since(rec.mission_start_s(1))
    assert judge_flight(t_first, x_first, first).capture_time_s is None  # the first was never finished
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()
    _, flown = rec.samples_since(start)
    speed_mps = np.linalg.norm(flown[:, 3:6], axis=1)
    # Measured: 8.39 m/s at the replacement, 9.38 at most after it (the plan turns it round).
    assert np.max(speed_mps) < speed_mps[0] + 2.0, (speed_mps[0], np.max(speed_mps))
    # Never below the new final point's altitude by more than rho (measured 1 mm below 1 m).
    assert np.min(flown[:, 2]) > second.final_position_m[2] - RHO_M, np.min(flown[:, 2])
    assert np.max(np.abs(flown[:, 9:12])) < 12.0  # body rates [rad/s]; measured 8.2 (14-20 when it rolled)


def test_an_invalid_waypoint_list_is_rejected_and_the_mission_continues(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    procs.wait_for(lambda: rec.status(1), 60.0, what="mission 1 flying", spin=ros_node)

    bad = PoseArray()
    bad.header.frame_id = "odom"
    pose = Pose()
    pose.position.x = float("nan")
    bad.poses = [pose]
    rec.waypoints_pub.publish(bad)
    procs.wait_for(lambda: rec.waypoint_errors, 30.0, what="the rejection in diagnostics", spin=ros_node)
    rec.waypoints_pub.publish(PoseArray())  # empty
    procs.wait_for(lambda: len(rec.waypoint_errors) >= 2, 30.0, what="the second rejection", spin=ros_node)
    rec.wait_captured(procs, 1)

    (level, message, values), (_, empty_message, _) = rec.waypoint_errors[:2]
    assert level == 2  # ERROR
    assert "poses[0].position.x" in message and "mission 1 keeps flying" in message
    assert "empty" in empty_message
    assert values["mission_id"] == "1"
    assert rec.status(2) is None
    assert_flown(rec, SHORT)
    procs.wait_for_output("planner", r"waypoint list rejected: .*non-finite", 10.0)
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()
