"""Nodes under a namespace, frames by parameter, /diagnostics shared; several vehicles in one domain."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry

from ros_harness import ProbeNode, ProcessGroup, executable
from test_record import FLIGHT_TIMEOUT_S, SHORT_MISSION
from vhmpc_ros.core.params import load_config
from vhmpc_ros.ros import qos
from vhmpc_ros.tools.fleet import VEHICLE_SPACING_M
from vhmpc_ros.tools.record import read_messages, recorded_flight

CFG = load_config()

STARTUP_TIMEOUT_S = 60.0
UAV1 = ["--ros-args", "-r", "__ns:=/uav1", "-p", "odom_frame:=uav1/odom", "-p", "base_frame:=uav1/base_link"]


@pytest.mark.ros
def test_plant_in_a_namespace_publishes_relative_topics_in_its_frames(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    odom: list[Odometry] = []
    statuses: list[str] = []
    ros_node.node.create_subscription(Odometry, "/uav1/odom", odom.append, qos.ODOM)
    ros_node.node.create_subscription(
        DiagnosticArray, "/diagnostics", lambda m: statuses.extend(s.name for s in m.status), qos.DIAGNOSTICS
    )
    procs.start("plant", [executable("plant"), *UAV1])
    procs.wait_for(
        lambda: odom and statuses, STARTUP_TIMEOUT_S, what="odometry and diagnostics", spin=ros_node
    )
    assert (odom[-1].header.frame_id, odom[-1].child_frame_id) == ("uav1/odom", "uav1/base_link")
    assert "uav1/plant: simulation" in statuses
    topics = dict(ros_node.node.get_topic_names_and_types())
    assert "/odom" not in topics and "/uav1/diagnostics" not in topics
    assert {"/uav1/odom", "/uav1/plant/disturbance", "/diagnostics"} <= set(topics)


@pytest.mark.ros
def test_two_vehicles_fly_their_own_missions_in_one_domain(procs: ProcessGroup, tmp_path: Path) -> None:
    config = tmp_path / "short.yaml"
    config.write_text(SHORT_MISSION)
    out = tmp_path / "fleet"
    argv = [executable("vhmpc"), "demo", "--lockstep", "--vehicles", "2", "--config", config, "--record"]
    demo = procs.start("demo", [*argv, "--out", out])
    assert demo.wait(timeout=2 * FLIGHT_TIMEOUT_S) == 0, procs.report()  # two pairs share two cores

    fleet = json.loads((out / "fleet.json").read_text())
    assert fleet["success"] and [v["namespace"] for v in fleet["vehicles"]] == ["uav1", "uav2"]
    rho = CFG.mpc.waypoint_tolerance_m
    for i, ns in enumerate(("uav1", "uav2")):
        summary = json.loads((out / ns / "sim.json").read_text())
        offset = np.array([i * VEHICLE_SPACING_M, 0.0, 0.0])
        assert summary["success"] and summary["exit_codes"] == {"plant": 0, "planner": 0, "recorder": 0}
        assert np.allclose(summary["final"]["position_m"], np.array([2.0, 2.0, 1.0]) + offset)
        assert np.allclose(summary["waypoints"][0]["position_m"], np.array([2.0, 0.0, 1.0]) + offset)
        assert all(
            rec["passed"] and rec["min_distance_m"] <= rho
            for rec in [*summary["waypoints"], summary["final"]]
        )
        assert summary["final_error_m"] <= rho
        # Every cycle's status counted, to the end of the flight: the planner's own count of its
        # solves equals the summary's (a watcher behind on a loaded machine once lost the tail).
        assert summary["statuses_complete"] and summary["diagnostics_missed"] == 0
        assert summary["cycles"] == summary["planner_cycles"] > 0
        assert sum(summary["solve_status_counts"].values()) == summary["cycles"]
    # One record of the whole domain: each vehicle's topics, frames and clock apart, one /diagnostics.
    msgs = {t: [] for t in ("/uav1/odom", "/uav2/odom", "/uav1/clock", "/uav2/clock", "/diagnostics")}
    for rec in read_messages(out / "flight.mcap", set(msgs)):
        msgs[rec.topic].append(rec.msg)
    assert all(msgs.values()), {t: len(v) for t, v in msgs.items()}
    for ns in ("uav1", "uav2"):
        assert {(m.header.frame_id, m.child_frame_id) for m in msgs[f"/{ns}/odom"]} == {
            (f"{ns}/odom", f"{ns}/base_link")
        }
    # vhmpc plot --namespace reads each vehicle's own mission (in its own frame) from the record.
    for i, ns in enumerate(("uav1", "uav2")):
        mission = recorded_flight(out / "flight.mcap", ns).mission
        final = np.array([2.0 + i * VEHICLE_SPACING_M, 2.0, 1.0])
        assert mission is not None and np.allclose(mission.final_position_m, final)
    names = {s.name for m in msgs["/diagnostics"] for s in m.status}
    assert {
        "uav1/planner: mpc",
        "uav2/planner: mpc",
        "uav1/plant: simulation",
        "uav2/plant: simulation",
    } <= names


@pytest.mark.ros
def test_planner_in_a_namespace_accepts_its_frames_and_reports_on_diagnostics(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    from geometry_msgs.msg import WrenchStamped

    commands: list[WrenchStamped] = []
    statuses: dict[str, str] = {}
    commands_qos = qos.CMD_WRENCH_STREAM  # best effort: matches the realtime planner's writer
    ros_node.node.create_subscription(WrenchStamped, "/uav1/cmd_wrench", commands.append, commands_qos)
    ros_node.node.create_subscription(
        DiagnosticArray, "/diagnostics", lambda m: statuses.update({s.name: s.message for s in m.status}),
        qos.DIAGNOSTICS,
    )  # fmt: skip
    procs.start("plant", [executable("plant"), *UAV1])
    procs.start("planner", [executable("planner"), *UAV1])
    # odometry from uav1/base_link is accepted: the idle planner holds hover (it commands)
    procs.wait_for(lambda: commands, STARTUP_TIMEOUT_S, what="setpoints on /uav1/cmd_wrench", spin=ros_node)
    assert {m.header.frame_id for m in commands} == {"uav1/base_link"}
    # A status published before the first odometry ("no odometry yet") may arrive after the first
    # setpoints (two topics, no order between them): wait for the one that says what it does now.
    procs.wait_for(
        lambda: statuses.get("uav1/planner: mpc", "").startswith("idle: holding hover"),
        10.0, what="the planner's status: idle, holding hover", spin=ros_node,
    )  # fmt: skip
