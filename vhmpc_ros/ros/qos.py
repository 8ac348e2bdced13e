"""The QoS profiles of the ROS interface (the topic table of docs/architecture.md), named once.

Every profile states history, depth, reliability, durability and liveliness
explicitly, so ``qos_check_compatible`` between two of ours gives a definite
answer rather than a "system default" warning.
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)


def _keep_last(depth: int, reliability: ReliabilityPolicy, durability: DurabilityPolicy) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=reliability,
        durability=durability,
        liveliness=LivelinessPolicy.AUTOMATIC,
    )


# odom: sensor data, the newest sample matters and a lost one is replaced 10 ms later.
ODOM = _keep_last(5, ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)

# waypoints: the subscription requests only volatile durability, which every
# publisher offers (a transient-local request never matches the volatile writer
# of `ros2 topic pub`). So the planner takes live missions only: one published
# before it subscribed is not delivered to it (test_qos). Our publishers offer
# transient local, so a latching reader started later (a monitor) still gets it.
WAYPOINTS_SUBSCRIPTION = _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
WAYPOINTS_PUBLISHER = _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)

# cmd_wrench: none may be dropped silently, and a control tick sends a schedule of stamped
# setpoints at once (11 with planner command_ahead_s 0.1; one at the default 0): the queue holds
# three ticks' worth of the longer schedule.
CMD_WRENCH = _keep_last(32, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)

# cmd_wrench in real time: a stream, like odometry. A reliable writer delivers in order, so one
# lost frame holds back every later setpoint until the writer repairs it: over a link losing
# 10 % of frames the plant saw setpoints older than its 0.05 s hold, engaged its failsafe 36
# times and handed back 2-3 s later, and the vehicle overturned at a handover. Best effort
# loses only the lost setpoint, replaced 10 ms later. Lockstep keeps CMD_WRENCH: there each
# answer is a step of simulated time and must arrive.
CMD_WRENCH_STREAM = _keep_last(32, ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)


def cmd_wrench(lockstep: bool) -> QoSProfile:
    """Return the cmd_wrench profile of the planner's publisher and the plant's subscription."""
    return CMD_WRENCH if lockstep else CMD_WRENCH_STREAM


PREDICTED_PATH = _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)

# diagnostics and clock: the ROS default profile (keep last 10, reliable, volatile),
# which the ROS tools that read them match; rclpy's own /clock subscription is
# best effort, depth 1, and accepts a reliable writer.
DIAGNOSTICS = _keep_last(10, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)

# vhmpc/markers: latched, so a viewer started late still gets the latest scene.
MARKERS = _keep_last(1, ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)
CLOCK = _keep_last(10, ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
