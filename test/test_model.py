"""The quadrotor model of eq. 2.6: backends agree, equilibria hold, manoeuvres match hand results."""

from __future__ import annotations

import numpy as np
import pytest

from vhmpc_ros.core.model import dynamics_casadi, dynamics_numpy, hover_input, rk4_step, rotation_matrix
from vhmpc_ros.core.params import NU, NX, VehicleParams

VP = VehicleParams()
M, G = VP.mass_kg, VP.gravity_mps2
IXX, IYY, IZZ = VP.inertia_xx_kgm2, VP.inertia_yy_kgm2, VP.inertia_zz_kgm2


def _random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = rng.normal(size=(NX, n)) * np.array([5, 5, 5, 3, 3, 3, 0.5, 0.5, 3, 2, 2, 2])[:, None]
    u = np.vstack([rng.uniform(0, 2.5 * M * G, n), rng.uniform(-0.3, 0.3, (2, n)), rng.uniform(-0.1, 0.1, n)])
    return x, u


def test_casadi_and_numpy_agree_on_random_states_and_inputs() -> None:
    rng = np.random.default_rng(20240601)
    f = dynamics_casadi(VP)
    x, u = _random_states(rng, 200)
    fx_np = dynamics_numpy(x, u, VP)
    fx_ca = np.asarray(f.map(x.shape[1])(x, u))
    assert fx_np.shape == (NX, 200)
    np.testing.assert_allclose(fx_ca, fx_np, rtol=1e-12, atol=1e-12)


def test_numpy_columns_match_single_evaluations() -> None:
    rng = np.random.default_rng(7)
    x, u = _random_states(rng, 5)
    batch = dynamics_numpy(x, u, VP)
    for j in range(5):
        np.testing.assert_allclose(batch[:, j], dynamics_numpy(x[:, j], u[:, j], VP), rtol=1e-15)


def test_casadi_function_has_the_documented_signature() -> None:
    f = dynamics_casadi(VP)
    assert f.name_in() == ["x", "u"] and f.name_out() == ["xdot"]
    assert f.size1_in(0) == NX and f.size1_in(1) == NU and f.size1_out(0) == NX


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_hover_is_an_equilibrium_at_any_position_and_yaw(yaw: float) -> None:
    x = np.zeros(NX)
    x[0:3] = [3.0, -4.0, 12.0]
    x[8] = yaw
    u = hover_input(VP)
    np.testing.assert_array_equal(u, [M * G, 0, 0, 0])
    np.testing.assert_allclose(dynamics_numpy(x, u, VP), 0.0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(dynamics_casadi(VP)(x, u)).ravel(), 0.0, atol=1e-15)


def test_pure_yaw_torque_spins_up_quadratically() -> None:
    """From level hover, tau_z alone: r' = tau_z / Izz, so r = a t and psi = a t^2 / 2 (hand result)."""
    tau_z = 0.05  # [N m]
    a = tau_z / IZZ  # [rad/s^2]
    u = np.array([M * G, 0.0, 0.0, tau_z])
    x = np.zeros(NX)
    xdot = dynamics_numpy(x, u, VP)
    assert xdot[11] == pytest.approx(a, rel=1e-15)
    np.testing.assert_allclose(np.delete(xdot, 11), 0.0, atol=1e-15)
    dt, steps = 0.01, 100
    for _ in range(steps):
        x = rk4_step(x, u, dt, VP)  # RK4 is exact on this quadratic solution
    t = dt * steps
    assert x[11] == pytest.approx(a * t, rel=1e-12)
    assert x[8] == pytest.approx(0.5 * a * t**2, rel=1e-12)
    np.testing.assert_allclose(x[[0, 1, 2, 3, 4, 5, 6, 7, 9, 10]], 0.0, atol=1e-12)


@pytest.mark.parametrize("phi", [0.1, -0.4, 0.9])
def test_rolled_thrust_accelerates_along_minus_y(phi: float) -> None:
    """Roll phi about body x (FLU, ENU, psi = theta = 0): thrust axis R e_z = (0, -sin phi, cos phi).

    With Fz = m g / cos(phi) the vertical part balances gravity, leaving a_y = -g tan(phi).
    """
    x = np.zeros(NX)
    x[6] = phi
    u = np.array([M * G / np.cos(phi), 0.0, 0.0, 0.0])
    xdot = dynamics_numpy(x, u, VP)
    np.testing.assert_allclose(xdot[3:6], [0.0, -G * np.tan(phi), 0.0], atol=1e-13)


@pytest.mark.parametrize("psi", [0.0, np.pi / 2, -np.pi / 3])
def test_pitched_thrust_accelerates_along_the_body_heading(psi: float) -> None:
    """Pitch theta tilts thrust toward body +x, yaw psi turns that heading: a_xy = a_h (cos psi, sin psi)."""
    theta, thrust = 0.3, 6.0
    x = np.zeros(NX)
    x[7], x[8] = theta, psi
    xdot = dynamics_numpy(x, np.array([thrust, 0.0, 0.0, 0.0]), VP)
    a_h = thrust / M * np.sin(theta)
    np.testing.assert_allclose(
        xdot[3:6], [a_h * np.cos(psi), a_h * np.sin(psi), thrust / M * np.cos(theta) - G], atol=1e-13
    )


def test_thrust_direction_is_the_third_column_of_the_rotation() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        phi, theta, psi = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)
        x = np.zeros(NX)
        x[6:9] = phi, theta, psi
        xdot = dynamics_numpy(x, np.array([M * G, 0, 0, 0]), VP)
        r = rotation_matrix(phi, theta, psi)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(xdot[3:6], G * r[:, 2] - [0, 0, G], atol=1e-13)


def test_body_rates_and_gyroscopic_coupling_by_hand() -> None:
    """Level attitude: Euler rates equal body rates; q' = (Izz - Ixx) / Iyy p r + tau_y / Iyy."""
    p, q, r, tau_y = 0.4, -0.2, 1.5, 0.02
    x = np.zeros(NX)
    x[9:12] = p, q, r
    xdot = dynamics_numpy(x, np.array([M * G, 0.0, tau_y, 0.0]), VP)
    np.testing.assert_allclose(xdot[6:9], [p, q, r], atol=1e-15)
    assert xdot[9] == pytest.approx((IYY - IZZ) / IXX * q * r, rel=1e-14)
    assert xdot[10] == pytest.approx((IZZ - IXX) / IYY * p * r + tau_y / IYY, rel=1e-14)
    assert xdot[11] == pytest.approx(0.0, abs=1e-15)  # Ixx = Iyy: no p q coupling on r


def test_free_fall_without_thrust() -> None:
    rng = np.random.default_rng(11)
    x = rng.normal(size=NX)
    x[9:12] = 0.0
    xdot = dynamics_numpy(x, np.zeros(NU), VP)
    np.testing.assert_allclose(xdot[0:3], x[3:6])
    np.testing.assert_allclose(xdot[3:6], [0.0, 0.0, -G])
