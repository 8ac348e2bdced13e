"""``geometry_msgs/PoseArray`` <-> ``Mission``.

The poses' positions in order are the mission; the last pose is the final
rest point (hover, yaw from its orientation), the others are interior
waypoints whose orientations are ignored.  A single pose is a plain
"go to and hover" mission.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
from geometry_msgs.msg import Pose, PoseArray

from msg_adapters.rotations import euler_from_quaternion, quaternion_from_euler
from msg_adapters.stamps import Stamp, as_time
from msg_adapters.validation import AdapterError, as_finite_array, require_finite, require_frame
from vhmpc_ros.core.params import Mission

WAYPOINT_FRAMES = ("", "odom")  # '' is what a bare `ros2 topic pub` sends
DUPLICATE_TOLERANCE_M = 1e-6

_POSE_FIELDS = [
    "position.x",
    "position.y",
    "position.z",
    "orientation.x",
    "orientation.y",
    "orientation.z",
    "orientation.w",
]


def _pose_numbers(pose: Pose) -> list[float]:
    p, o = pose.position, pose.orientation
    return [p.x, p.y, p.z, o.x, o.y, o.z, o.w]


def mission_from_pose_array(
    msg: PoseArray,
    frame_ids: Collection[str] = WAYPOINT_FRAMES,
    duplicate_tolerance_m: float = DUPLICATE_TOLERANCE_M,
) -> Mission:
    """Return the validated mission of a waypoint list.

    Rejected with a reason: a frame other than ``frame_ids``; no poses; any
    non-finite number (orientations included); a zero-norm orientation on the
    last pose; two consecutive positions closer than ``duplicate_tolerance_m``
    (a phase of zero length).

    Parameters
    ----------
    msg : geometry_msgs.msg.PoseArray
        Interior waypoints then the final rest point, positions in metres.
    frame_ids : collection of str
        Accepted ``header.frame_id`` values.
    duplicate_tolerance_m : float
        Minimum distance [m] between consecutive positions.

    Returns
    -------
    vhmpc_ros.core.params.Mission
        ``waypoints_m`` (n, 3) with ``n = len(msg.poses) - 1``,
        ``final_position_m`` (3,), ``final_yaw_rad`` in ``[-pi, pi]``.
    """
    require_frame(msg.header.frame_id, frame_ids, "waypoints header.frame_id")
    if len(msg.poses) == 0:
        raise AdapterError("waypoints: the pose list is empty (need at least the final rest point)")
    numbers = np.array([_pose_numbers(pose) for pose in msg.poses])
    labels = [f"poses[{i}].{field}" for i in range(len(msg.poses)) for field in _POSE_FIELDS]
    require_finite(numbers, "waypoints", labels)
    positions = numbers[:, 0:3]
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    close = np.flatnonzero(steps < duplicate_tolerance_m)
    if close.size:
        i = int(close[0])
        raise AdapterError(
            f"waypoints: poses[{i}] and poses[{i + 1}] are {steps[i]:.3g} m apart, "
            f"closer than {duplicate_tolerance_m:g} m (consecutive duplicate)"
        )
    last = len(msg.poses) - 1
    try:
        _, _, yaw = euler_from_quaternion(numbers[last, 3:7])
    except AdapterError as exc:
        raise AdapterError(f"waypoints: poses[{last}] (final rest point) orientation: {exc}") from exc
    return Mission(
        waypoints_m=positions[:last].copy(),
        final_position_m=positions[last].copy(),
        final_yaw_rad=yaw,
    )


def final_orientation_norm(msg: PoseArray) -> float:
    """Return the norm of the last pose's orientation quaternion (nan if there is no pose).

    The final yaw comes from the normalised quaternion; the planner warns when the
    norm is not close to 1 (a sender that mixes up fields or scales), and refuses
    a zero or non-finite one (:func:`mission_from_pose_array`).
    """
    if len(msg.poses) == 0:
        return float("nan")
    o = msg.poses[-1].orientation
    return float(np.linalg.norm([o.x, o.y, o.z, o.w]))


def pose_array_from_mission(mission: Mission, stamp: Stamp, frame_id: str = "odom") -> PoseArray:
    """Return the waypoint message of a mission.

    Parameters
    ----------
    mission : vhmpc_ros.core.params.Mission
        Interior waypoints (n, 3) and the final rest point (3,) [m], yaw [rad].
    stamp : builtin_interfaces.msg.Time or float
        Header stamp ([s] if a float).
    frame_id : str
        World frame name.

    Returns
    -------
    geometry_msgs.msg.PoseArray
        n + 1 poses; interior ones with identity orientation, the last with
        the final yaw.
    """
    waypoints = as_finite_array(np.reshape(mission.waypoints_m, (-1, 3)), (-1, 3), "mission.waypoints_m")
    final = as_finite_array(mission.final_position_m, (3,), "mission.final_position_m")
    qx, qy, qz, qw = quaternion_from_euler(0.0, 0.0, mission.final_yaw_rad)
    msg = PoseArray()
    msg.header.stamp = as_time(stamp)
    msg.header.frame_id = frame_id
    for point in np.vstack([waypoints, final]):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in point)
        msg.poses.append(pose)
    o = msg.poses[-1].orientation
    o.x, o.y, o.z, o.w = qx, qy, qz, qw
    return msg
