"""ZYX Euler angles <-> unit quaternions, in the convention of ``vhmpc_ros.core.model``.

The attitude maps body (FLU) to world (ENU): ``R = Rz(psi) Ry(theta) Rx(phi)``,
so the quaternion is ``q = qz(psi) * qy(theta) * qx(phi)``, stored ``(x, y, z, w)``
as in ``geometry_msgs/Quaternion``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from msg_adapters.validation import AdapterError

QUATERNION_NORM_MIN = 1e-6  # below this a quaternion carries no attitude
GIMBAL_LOCK_COS = 1e-9  # cos(theta) below this: roll and yaw are not separable

Quaternion4 = tuple[float, float, float, float]


def quaternion_from_euler(phi: float, theta: float, psi: float) -> Quaternion4:
    """Return the unit quaternion of ZYX Euler angles.

    Parameters
    ----------
    phi, theta, psi : float
        Roll, pitch and yaw [rad], any finite values.

    Returns
    -------
    tuple of 4 float
        ``(x, y, z, w)`` with unit norm.
    """
    angles = np.array([phi, theta, psi], dtype=float)
    if not np.all(np.isfinite(angles)):
        raise AdapterError(f"euler angles: non-finite value in {angles.tolist()}")
    cr, sr = math.cos(angles[0] / 2), math.sin(angles[0] / 2)
    cp, sp = math.cos(angles[1] / 2), math.sin(angles[1] / 2)
    cy, sy = math.cos(angles[2] / 2), math.sin(angles[2] / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def normalized_quaternion(q: Sequence[float], what: str = "quaternion") -> np.ndarray:
    """Return ``q = (x, y, z, w)`` scaled to unit norm, or raise AdapterError.

    Parameters
    ----------
    q : sequence of 4 float
        Quaternion ``(x, y, z, w)``; any non-zero finite norm is accepted.
    what : str
        Name used in the error message.

    Returns
    -------
    numpy.ndarray
        Shape (4,), unit norm.
    """
    arr = np.asarray(q, dtype=float)
    if arr.shape != (4,):
        raise AdapterError(f"{what}: expected 4 components (x, y, z, w), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise AdapterError(f"{what}: non-finite component in {arr.tolist()}")
    norm = float(np.linalg.norm(arr))
    if norm < QUATERNION_NORM_MIN:
        raise AdapterError(f"{what}: norm {norm:.3g} is too small to define an attitude")
    return arr / norm


def rotation_matrix_from_quaternion(q: Sequence[float]) -> np.ndarray:
    """Return the body-to-world rotation matrix (3, 3) of ``q = (x, y, z, w)`` (normalised first)."""
    x, y, z, w = normalized_quaternion(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_from_quaternion(q: Sequence[float]) -> tuple[float, float, float]:
    """Return the ZYX Euler angles of a quaternion.

    Pitch comes from ``atan2(-R20, hypot(R00, R10))`` rather than ``asin(-R20)``,
    which keeps full precision near ``theta = +-pi/2``.  At the singularity
    itself (``cos(theta) < GIMBAL_LOCK_COS``) roll is set to 0 and the whole
    rotation about the vertical goes into yaw.

    Parameters
    ----------
    q : sequence of 4 float
        ``(x, y, z, w)``, finite and non-zero; it is normalised first.

    Returns
    -------
    tuple of 3 float
        ``(phi, theta, psi)`` [rad] with ``phi, psi`` in ``[-pi, pi]`` and
        ``theta`` in ``[-pi/2, pi/2]``.
    """
    r = rotation_matrix_from_quaternion(q)
    cos_theta = math.hypot(r[0, 0], r[1, 0])
    theta = math.atan2(-r[2, 0], cos_theta)
    if cos_theta < GIMBAL_LOCK_COS:
        return 0.0, theta, math.atan2(-r[0, 1], r[1, 1])
    return math.atan2(r[2, 1], r[2, 2]), theta, math.atan2(r[1, 0], r[0, 0])


def wrap_angle(angle_rad: float) -> float:
    """Return ``angle_rad`` wrapped to ``[-pi, pi)``."""
    return (float(angle_rad) + math.pi) % (2 * math.pi) - math.pi


def unwrap_near(angle_rad: float, reference_rad: float) -> float:
    """Return ``angle_rad + 2 pi k`` closest to ``reference_rad`` (for continuous yaw)."""
    return reference_rad + wrap_angle(angle_rad - reference_rad)
