"""Nodes under a namespace, frames by parameter, /diagnostics shared; several vehicles in one domain."""

from __future__ import annotations

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry

from ros_harness import ProbeNode, ProcessGroup, executable
from vhmpc_ros.ros import qos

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
