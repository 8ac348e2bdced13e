"""msg_adapters.rotations against independent references: closed-form quaternions, the model's matrix."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from msg_adapters import euler_from_quaternion, quaternion_from_euler, rotation_matrix_from_quaternion
from msg_adapters.rotations import GIMBAL_LOCK_ANGLE_RAD
from vhmpc_ros.core.model import rotation_matrix

PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=200)
angle = st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False, allow_infinity=False)


def hamilton(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Return the Hamilton product ``p * q`` of scalar-last quaternions."""
    (px, py, pz, pw), (qx, qy, qz, qw) = p, q
    return np.array(
        [
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz,
        ]
    )


def axis_quaternion(axis: int, angle_rad: float) -> np.ndarray:
    q = np.zeros(4)
    q[axis], q[3] = math.sin(angle_rad / 2), math.cos(angle_rad / 2)
    return q


def same_rotation(p, q) -> bool:
    """Return whether two unit quaternions are the same attitude (q and -q are)."""
    return abs(abs(float(np.dot(p, q))) - 1.0) < 1e-12


@PROPERTY
@given(angle, angle, angle)
def test_quaternion_is_the_product_yaw_pitch_roll(phi: float, theta: float, psi: float) -> None:
    expected = hamilton(hamilton(axis_quaternion(2, psi), axis_quaternion(1, theta)), axis_quaternion(0, phi))
    assert same_rotation(quaternion_from_euler(phi, theta, psi), expected)


@PROPERTY
@given(angle, angle, angle)
def test_matrix_of_the_quaternion_is_the_models(phi: float, theta: float, psi: float) -> None:
    q = quaternion_from_euler(phi, theta, psi)
    np.testing.assert_allclose(
        rotation_matrix_from_quaternion(q), rotation_matrix(phi, theta, psi), atol=1e-12
    )


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("offset", [0.0, 1e-12, 1e-8, 1e-6, 1e-4])
def test_pitch_near_the_vertical_keeps_precision_and_warns_nothing(sign: float, offset: float) -> None:
    theta = sign * (math.pi / 2 - offset)
    q = quaternion_from_euler(0.3, theta, -0.7)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        phi2, theta2, psi2 = euler_from_quaternion(q)
    assert abs(theta2 - theta) < 1e-9
    # Within scipy's 1e-7 rad of the vertical roll is folded into yaw: the attitude is off by O(offset).
    attitude_tol = 1e-9 + (2 * offset if offset < GIMBAL_LOCK_ANGLE_RAD else 0.0)
    np.testing.assert_allclose(
        rotation_matrix(phi2, theta2, psi2), rotation_matrix(0.3, theta, -0.7), atol=attitude_tol
    )
    if offset == 0.0:
        assert phi2 == 0.0  # roll and yaw are not separable: all of it goes into yaw


def test_quarter_turns_have_the_textbook_quaternions() -> None:
    half = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion_from_euler(0.0, 0.0, math.pi / 2), [0, 0, half, half], atol=1e-15)
    np.testing.assert_allclose(quaternion_from_euler(math.pi / 2, 0.0, 0.0), [half, 0, 0, half], atol=1e-15)
    np.testing.assert_allclose(quaternion_from_euler(0.0, math.pi / 2, 0.0), [0, half, 0, half], atol=1e-15)
    assert euler_from_quaternion((0, 0, half, half)) == pytest.approx((0.0, 0.0, math.pi / 2), abs=1e-15)
