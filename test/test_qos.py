"""The QoS profiles of vhmpc_ros.ros.qos by what they do: who matches whom, who gets what.

No test here restates a profile's fields; each checks a consequence a user meets:
a tool's reader or writer matching ours (by the middleware's own check, or against
the profile rclpy actually uses), and, over DDS, which late joiner receives a
mission published before it started.
"""

from __future__ import annotations

import pytest
from rclpy.qos import (
    DurabilityPolicy,
    QoSCompatibility,
    QoSProfile,
    ReliabilityPolicy,
    qos_check_compatible,
    qos_profile_sensor_data,
    qos_profile_system_default,
)

from vhmpc_ros.ros import qos

RELIABLE, BEST_EFFORT = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT
VOLATILE, TRANSIENT_LOCAL = DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL

# What `ros2 topic pub` and a plain `create_publisher(..., 1)` offer: a volatile reliable writer.
TOPIC_PUB_EXPLICIT = QoSProfile(depth=1, reliability=RELIABLE, durability=VOLATILE)


def compatibility(publisher: QoSProfile, subscription: QoSProfile) -> QoSCompatibility:
    return qos_check_compatible(publisher, subscription)[0]


@pytest.mark.parametrize(
    "publisher, subscription",
    [
        (TOPIC_PUB_EXPLICIT, qos.WAYPOINTS_SUBSCRIPTION),
        (qos.WAYPOINTS_PUBLISHER, qos.WAYPOINTS_SUBSCRIPTION),
        (qos.ODOM, qos.ODOM),
        (qos.CMD_WRENCH, qos.CMD_WRENCH),
        (qos.CMD_WRENCH_STREAM, qos.CMD_WRENCH_STREAM),
        (qos.CMD_WRENCH, qos.CMD_WRENCH_STREAM),  # a reliable `ros2 topic pub` into a realtime plant
        (qos.cmd_wrench(lockstep=True), qos.cmd_wrench(lockstep=True)),
        (qos.cmd_wrench(lockstep=False), qos.cmd_wrench(lockstep=False)),
        (qos.PREDICTED_PATH, qos.PREDICTED_PATH),
        (qos.DIAGNOSTICS, qos.DIAGNOSTICS),
        (qos.CLOCK, qos.CLOCK),
    ],
)
def test_pairs_that_must_match(publisher: QoSProfile, subscription: QoSProfile) -> None:
    assert compatibility(publisher, subscription) == QoSCompatibility.OK


@pytest.mark.parametrize(
    "publisher, subscription",
    [
        # `ros2 topic pub` uses the system-default preset unless told otherwise;
        # the middleware resolves it to a reliable volatile writer.
        (qos_profile_system_default, qos.WAYPOINTS_SUBSCRIPTION),
    ],
)
def test_pairs_with_system_default_policies_never_conflict(
    publisher: QoSProfile, subscription: QoSProfile
) -> None:
    # A system-default policy on either side makes the check say "cannot tell" (a
    # warning) until the middleware resolves it; it must never be an error.
    assert compatibility(publisher, subscription) != QoSCompatibility.ERROR


def test_a_transient_local_waypoint_subscription_would_miss_topic_pub() -> None:
    # Why the subscription requests volatile durability.
    latched = QoSProfile(depth=1, reliability=RELIABLE, durability=TRANSIENT_LOCAL)
    assert compatibility(TOPIC_PUB_EXPLICIT, latched) == QoSCompatibility.ERROR


def test_best_effort_odometry_reaches_a_reliable_reader_never() -> None:
    # Readers of odom must use qos.ODOM (or another best-effort profile).
    reliable_reader = QoSProfile(depth=5, reliability=RELIABLE)
    assert compatibility(qos.ODOM, reliable_reader) == QoSCompatibility.ERROR


def test_a_sensor_data_reader_of_odometry_matches() -> None:
    # What rviz2 and most drivers' consumers use for odometry (its liveliness is "system
    # default", so the check can only say it cannot tell before the middleware resolves it).
    assert compatibility(qos.ODOM, qos_profile_sensor_data) != QoSCompatibility.ERROR


@pytest.mark.ros
def test_the_clock_reaches_the_subscription_rclpy_makes_for_use_sim_time(ros_node) -> None:
    """The profile is read off a real sim-time node's /clock reader, not restated."""
    from rclpy.parameter import Parameter

    from ros_harness import ProbeNode

    probe = ProbeNode("sim_time_reader")
    try:
        probe.node.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, True)])
        infos = ros_node.spin_until(
            lambda: ros_node.node.get_subscriptions_info_by_topic("/clock"), 30.0, what="the /clock reader"
        )
        for info in infos:
            # The graph reports unset deadlines as "infinite", which the check counts as set:
            # compare the policies a reader actually requests.
            got = info.qos_profile
            reader = QoSProfile(
                depth=max(got.depth, 1), reliability=got.reliability, durability=got.durability
            )
            assert compatibility(qos.CLOCK, reader) != QoSCompatibility.ERROR, (
                got.reliability,
                got.durability,
            )
    finally:
        probe.close()


def _late_joiner_receives(ros_node, subscription: QoSProfile) -> bool:
    """Publish a mission with our waypoint publisher, then start a reader; return whether it got it."""
    from geometry_msgs.msg import PoseArray

    from ros_harness import ProbeNode

    pub = ros_node.node.create_publisher(PoseArray, "late_joiner_waypoints", qos.WAYPOINTS_PUBLISHER)
    mission = PoseArray()
    mission.header.frame_id = "odom"
    pub.publish(mission)
    reader = ProbeNode("late_joiner")
    try:
        got: list[PoseArray] = []
        reader.node.create_subscription(PoseArray, "late_joiner_waypoints", got.append, subscription)
        reader.spin_until(lambda: pub.get_subscription_count() > 0, 30.0, what="the reader matched")
        # Matched: a historical sample, if it is sent at all, follows within the discovery
        # round trip; 2 s is far beyond it (0.3-2 s for two fresh processes).
        try:
            reader.spin_until(lambda: got, 2.0, what="the earlier mission")
        except AssertionError:
            pass
        return bool(got)
    finally:
        reader.close()
        ros_node.node.destroy_publisher(pub)


@pytest.mark.ros
def test_a_mission_published_before_the_planner_started_is_not_delivered_to_it(ros_node) -> None:
    """The planner's volatile request takes live missions only: publish after it subscribed."""
    assert not _late_joiner_receives(ros_node, qos.WAYPOINTS_SUBSCRIPTION)


@pytest.mark.ros
def test_a_transient_local_tool_started_later_receives_the_latest_mission(ros_node) -> None:
    """Why our publishers offer transient local: a latching reader (a monitor) gets the mission."""
    latched = QoSProfile(depth=1, reliability=RELIABLE, durability=TRANSIENT_LOCAL)
    assert _late_joiner_receives(ros_node, latched)
