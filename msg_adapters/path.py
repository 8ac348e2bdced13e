"""A planned trajectory -> ``nav_msgs/Path``."""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path

from msg_adapters.rotations import quaternion_from_euler
from msg_adapters.stamps import Stamp, as_time, seconds_from_time, time_from_seconds
from msg_adapters.validation import AdapterError, as_finite_array
from vhmpc_ros.core.params import NX


def path_from_plan(
    times_s: np.ndarray,
    states: np.ndarray,
    stamp: Stamp,
    frame_id: str = "odom",
) -> Path:
    """Return the path message of a planned trajectory.

    Parameters
    ----------
    times_s : array_like
        Shape (N,), finite, non-decreasing: time of each sample [s] relative
        to ``stamp``.
    states : array_like
        Shape (N, 12), finite: the planned states at ``times_s``.
    stamp : builtin_interfaces.msg.Time or float
        Time the plan starts ([s] if a float); the path's header stamp.
    frame_id : str
        World frame name.

    Returns
    -------
    nav_msgs.msg.Path
        One pose per sample, stamped ``stamp + times_s[i]``, position and
        ZYX-Euler attitude of the plan.
    """
    times = as_finite_array(times_s, (-1,), "plan times")
    xs = as_finite_array(states, (times.size, NX), "plan states")
    if np.any(np.diff(times) < 0):
        i = int(np.flatnonzero(np.diff(times) < 0)[0])
        raise AdapterError(f"plan times: decrease at index {i + 1} ({times[i]} -> {times[i + 1]} s)")
    start = as_time(stamp)
    start_s = seconds_from_time(start)
    msg = Path()
    msg.header.stamp = start
    msg.header.frame_id = frame_id
    for t, x in zip(times, xs, strict=True):
        pose = PoseStamped()
        pose.header.stamp = time_from_seconds(start_s + t)
        pose.header.frame_id = frame_id
        p, o = pose.pose.position, pose.pose.orientation
        p.x, p.y, p.z = (float(v) for v in x[0:3])
        o.x, o.y, o.z, o.w = quaternion_from_euler(*x[6:9])
        msg.poses.append(pose)
    return msg
