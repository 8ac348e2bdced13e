"""The QoS profiles of vhmpc_ros.ros.qos: the values of the topic table, and who matches whom."""

from __future__ import annotations

import pytest
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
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
# rclpy's /clock subscription (rclpy.time_source).
CLOCK_SUBSCRIPTION = QoSProfile(depth=1, reliability=BEST_EFFORT)


@pytest.mark.parametrize(
    "profile, depth, reliability, durability",
    [
        (qos.ODOM, 5, BEST_EFFORT, VOLATILE),
        (qos.WAYPOINTS_SUBSCRIPTION, 1, RELIABLE, VOLATILE),
        (qos.WAYPOINTS_PUBLISHER, 1, RELIABLE, TRANSIENT_LOCAL),
        (qos.CMD_WRENCH, 1, RELIABLE, VOLATILE),
        (qos.PREDICTED_PATH, 1, RELIABLE, VOLATILE),
        (qos.DIAGNOSTICS, 10, RELIABLE, VOLATILE),
        (qos.CLOCK, 10, RELIABLE, VOLATILE),
    ],
)
def test_profile_values(profile: QoSProfile, depth: int, reliability, durability) -> None:
    assert profile.history == HistoryPolicy.KEEP_LAST
    assert (profile.depth, profile.reliability, profile.durability) == (depth, reliability, durability)


def test_odom_is_the_sensor_data_profile() -> None:
    for name in ("history", "depth", "reliability", "durability"):
        assert getattr(qos.ODOM, name) == getattr(qos_profile_sensor_data, name)


def compatibility(publisher: QoSProfile, subscription: QoSProfile) -> QoSCompatibility:
    return qos_check_compatible(publisher, subscription)[0]


@pytest.mark.parametrize(
    "publisher, subscription",
    [
        (TOPIC_PUB_EXPLICIT, qos.WAYPOINTS_SUBSCRIPTION),
        (qos.WAYPOINTS_PUBLISHER, qos.WAYPOINTS_SUBSCRIPTION),
        (qos.ODOM, qos.ODOM),
        (qos.CMD_WRENCH, qos.CMD_WRENCH),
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
        (qos.CLOCK, CLOCK_SUBSCRIPTION),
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
