"""ZYX Euler angles <-> unit quaternions, in the convention of ``vhmpc_ros.core.model``.

The attitude maps body (FLU) to world (ENU): ``R = Rz(psi) Ry(theta) Rx(phi)``,
so the quaternion is ``q = qz(psi) * qy(theta) * qx(phi)``, stored ``(x, y, z, w)``
as in ``geometry_msgs/Quaternion``.  The conversions are scipy's
(``Rotation`` with the intrinsic sequence ``"ZYX"``, scalar-last quaternions);
these functions add the validation and the angle order ``(phi, theta, psi)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from msg_adapters.validation import AdapterError

QUATERNION_NORM_MIN = 1e-6  # below this a quaternion carries no attitude
EULER_SEQUENCE = "ZYX"  # intrinsic: yaw about z, then pitch about the new y, then roll about the new x
GIMBAL_LOCK_ANGLE_RAD = 1e-7  # scipy's: a pitch this close to +-pi/2 is treated as the singularity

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
    x, y, z, w = Rotation.from_euler(EULER_SEQUENCE, angles[::-1]).as_quat()
    return float(x), float(y), float(z), float(w)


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
    return Rotation.from_quat(normalized_quaternion(q)).as_matrix()


def euler_from_quaternion(q: Sequence[float]) -> tuple[float, float, float]:
    """Return the ZYX Euler angles of a quaternion.

    scipy's quaternion-to-Euler method (Bernardes and Viollet, 2022) keeps
    full precision near ``theta = +-pi/2``.  At the singularity roll and yaw
    are not separable: within ``GIMBAL_LOCK_ANGLE_RAD`` of it roll is set to 0
    and the whole rotation about the vertical goes into yaw (scipy's rule; its
    warning is suppressed, the attitude is kept to that angle).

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
    rotation = Rotation.from_quat(normalized_quaternion(q))
    psi, theta, phi = rotation.as_euler(EULER_SEQUENCE, suppress_warnings=True)
    return float(phi), float(theta), float(psi)


def wrap_angle(angle_rad: float) -> float:
    """Return ``angle_rad`` wrapped to ``[-pi, pi)``; a non-finite angle gives nan.

    ``math.remainder`` is exact (IEEE remainder by the float 2 pi): an angle already in
    ``[-pi, pi)`` comes back unchanged and the result never leaves ``[-pi, pi)`` (its ``pi``
    end is read as ``-pi``). ``(a + pi) % (2 pi) - pi`` rounds twice, moving in-range
    angles by up to 4.4e-16 rad and returning ``pi`` for the double just below ``-pi``.
    """
    a = float(angle_rad)
    if not math.isfinite(a):
        return math.nan
    r = math.remainder(a, 2 * math.pi)
    return -math.pi if r >= math.pi else r


def unwrap_near(angle_rad: float, reference_rad: float) -> float:
    """Return ``angle_rad + 2 pi k`` closest to ``reference_rad`` (for continuous yaw)."""
    return reference_rad + wrap_angle(angle_rad - reference_rad)
