"""Control ``u = [Fz, tau_x, tau_y, tau_z]`` <-> ``geometry_msgs/WrenchStamped``.

``force.z`` is the collective thrust [N] along body +z, ``torque`` the body
torques [N m], all in ``base_link``.  The vehicle has no lateral force, so
``force.x`` and ``force.y`` are always 0 out and must be 0 in.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
from geometry_msgs.msg import WrenchStamped

from msg_adapters.stamps import Stamp, as_time
from msg_adapters.validation import AdapterError, as_finite_array, require_finite, require_frame
from vhmpc_ros.core.params import NU

BODY_FRAME = "base_link"
WRENCH_FRAMES = (BODY_FRAME, "")  # '' is what a bare `ros2 topic pub` sends

_WRENCH_FIELDS = ["force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z"]


def wrench_from_control(u: np.ndarray, stamp: Stamp, frame_id: str = BODY_FRAME) -> WrenchStamped:
    """Return the setpoint message of a control vector; never one with a non-finite number.

    Parameters
    ----------
    u : array_like
        Shape (4,), finite: ``[Fz, tau_x, tau_y, tau_z]`` in N and N m.
    stamp : builtin_interfaces.msg.Time or float
        The time the setpoint applies to ([s] if a float).
    frame_id : str
        Body frame name.

    Returns
    -------
    geometry_msgs.msg.WrenchStamped
        ``force = (0, 0, Fz)``, ``torque = (tau_x, tau_y, tau_z)``.
    """
    u = as_finite_array(u, (NU,), "control")
    msg = WrenchStamped()
    msg.header.stamp = as_time(stamp)
    msg.header.frame_id = frame_id
    msg.wrench.force.z = float(u[0])
    t = msg.wrench.torque
    t.x, t.y, t.z = (float(v) for v in u[1:4])
    return msg


def control_from_wrench(msg: WrenchStamped, frame_ids: Collection[str] = WRENCH_FRAMES) -> np.ndarray:
    """Return the control vector of a setpoint message.

    Rejected with a reason: a frame other than ``frame_ids``, any non-finite
    number, a non-zero lateral force (it cannot be applied).  Range limits
    are not checked here: saturating is the receiver's decision.

    Parameters
    ----------
    msg : geometry_msgs.msg.WrenchStamped
        Thrust along body z and body torques.
    frame_ids : collection of str
        Accepted ``header.frame_id`` values.

    Returns
    -------
    numpy.ndarray
        Shape (4,): ``[Fz, tau_x, tau_y, tau_z]`` in N and N m.
    """
    require_frame(msg.header.frame_id, frame_ids, "wrench header.frame_id")
    f, t = msg.wrench.force, msg.wrench.torque
    raw = np.array([f.x, f.y, f.z, t.x, t.y, t.z])
    require_finite(raw, "wrench", _WRENCH_FIELDS)
    if raw[0] != 0.0 or raw[1] != 0.0:
        raise AdapterError(
            f"wrench: lateral force ({raw[0]:g}, {raw[1]:g}) N cannot be applied; "
            "only force.z (collective thrust) is used, force.x and force.y must be 0"
        )
    return raw[2:6].copy()
