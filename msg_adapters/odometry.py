"""``nav_msgs/Odometry`` <-> the 12-state vector, per REP 105.

The pose is in the world frame ``odom``; the twist is in the child frame
``base_link``.  The state holds the world-frame velocity, so it is rotated:
``v_body = R^T v_world`` out, ``v_world = R v_body`` in.  The angular twist is
the body rates ``p, q, r`` unchanged.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
from nav_msgs.msg import Odometry

from msg_adapters.rotations import euler_from_quaternion, quaternion_from_euler, unwrap_near
from msg_adapters.stamps import Stamp, as_time
from msg_adapters.validation import AdapterError, as_finite_array, require_finite, require_frame
from vhmpc_ros.core.model import rotation_matrix
from vhmpc_ros.core.params import NX

WORLD_FRAME = "odom"
BODY_FRAME = "base_link"

_ODOM_FIELDS = [
    "pose.position.x",
    "pose.position.y",
    "pose.position.z",
    "pose.orientation.x",
    "pose.orientation.y",
    "pose.orientation.z",
    "pose.orientation.w",
    "twist.linear.x",
    "twist.linear.y",
    "twist.linear.z",
    "twist.angular.x",
    "twist.angular.y",
    "twist.angular.z",
]


def state_from_odometry(
    msg: Odometry,
    frame_ids: Collection[str] | None = (WORLD_FRAME,),
    child_frame_ids: Collection[str] | None = (BODY_FRAME,),
    yaw_reference_rad: float | None = None,
) -> np.ndarray:
    """Return the state vector measured by an odometry message.

    A wrong ``header.frame_id`` or ``child_frame_id`` is rejected: the meaning
    of the twist (body frame) and of the position (world frame) depends on
    them, and a silently misread frame would fly the vehicle somewhere else.
    Pass ``None`` to skip a frame check.  The covariances are not read.

    Parameters
    ----------
    msg : nav_msgs.msg.Odometry
        Pose in the world frame, twist in the body frame.
    frame_ids, child_frame_ids : collection of str or None
        Accepted ``header.frame_id`` and ``child_frame_id`` values.
    yaw_reference_rad : float, optional
        If given, yaw is returned as the ``2 pi`` multiple closest to it
        (continuous yaw); otherwise in ``[-pi, pi]``.

    Returns
    -------
    numpy.ndarray
        Shape (12,): ``[px,py,pz, vx,vy,vz, phi,theta,psi, p,q,r]`` in m, m/s,
        rad, rad/s; velocity in the world frame.
    """
    if frame_ids is not None:
        require_frame(msg.header.frame_id, frame_ids, "odometry header.frame_id")
    if child_frame_ids is not None:
        require_frame(msg.child_frame_id, child_frame_ids, "odometry child_frame_id")
    pose, twist = msg.pose.pose, msg.twist.twist
    o = pose.orientation
    raw = np.array(
        [
            pose.position.x,
            pose.position.y,
            pose.position.z,
            o.x,
            o.y,
            o.z,
            o.w,
            twist.linear.x,
            twist.linear.y,
            twist.linear.z,
            twist.angular.x,
            twist.angular.y,
            twist.angular.z,
        ]
    )
    require_finite(raw, "odometry", _ODOM_FIELDS)
    phi, theta, psi = euler_from_quaternion(raw[3:7])
    if yaw_reference_rad is not None:
        psi = unwrap_near(psi, yaw_reference_rad)
    x = np.empty(NX)
    x[0:3] = raw[0:3]
    x[3:6] = rotation_matrix(phi, theta, psi) @ raw[7:10]
    x[6:9] = phi, theta, psi
    x[9:12] = raw[10:13]
    require_finite(x, "odometry world velocity")  # reachable only by overflow
    return x


def odometry_from_state(
    x: np.ndarray,
    stamp: Stamp,
    frame_id: str = WORLD_FRAME,
    child_frame_id: str = BODY_FRAME,
) -> Odometry:
    """Return the odometry message of a state vector.

    Parameters
    ----------
    x : array_like
        Shape (12,), finite: world position [m] and velocity [m/s], ZYX Euler
        angles [rad], body rates [rad/s].
    stamp : builtin_interfaces.msg.Time or float
        Time of the measurement ([s] if a float).
    frame_id, child_frame_id : str
        World and body frame names.

    Returns
    -------
    nav_msgs.msg.Odometry
        Pose in ``frame_id``, twist (``R^T v``, body rates) in ``child_frame_id``;
        covariances left at zero.
    """
    x = as_finite_array(x, (NX,), "state")
    v_body = rotation_matrix(*x[6:9]).T @ x[3:6]
    if not np.all(np.isfinite(v_body)):  # reachable only by overflow of huge finite inputs
        raise AdapterError(f"state: body velocity overflowed ({v_body.tolist()})")
    msg = Odometry()
    msg.header.stamp = as_time(stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    p.x, p.y, p.z = (float(v) for v in x[0:3])
    o.x, o.y, o.z, o.w = quaternion_from_euler(*x[6:9])
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    lin.x, lin.y, lin.z = (float(v) for v in v_body)
    ang.x, ang.y, ang.z = (float(v) for v in x[9:12])
    return msg
