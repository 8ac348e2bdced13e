"""The 12-state Euler-angle quadrotor model of thesis eq. 2.6, defined once.

State ``x = [px,py,pz, vx,vy,vz, phi,theta,psi, p,q,r]`` (world ENU position and
velocity, ZYX Euler angles, body rates); input ``u = [Fz, tau_x, tau_y, tau_z]``.
The same expression builds the CasADi function used by the optimizer and the
numpy evaluation used by the plant, so planner and plant cannot drift apart.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np

from vhmpc_ros.core.params import NU, NX, VehicleParams


@dataclasses.dataclass(frozen=True)
class Drag:
    """Linear aerodynamic drag F_D, tau_D (thesis eq. 2.2); ignored by the planner."""

    linear_n_per_mps: float = 0.0  # F_D = -c v, applied in the body frame
    angular_nm_per_radps: float = 0.0  # tau_D = -c omega


class _Numpy:
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    tan = staticmethod(np.tan)

    @staticmethod
    def stack(rows: list[Any]) -> np.ndarray:
        return np.stack(np.broadcast_arrays(*rows), axis=0)


class _Casadi:
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    tan = staticmethod(ca.tan)

    @staticmethod
    def stack(rows: list[Any]) -> Any:
        return ca.vertcat(*rows)


def _rhs(x: Any, u: Any, vp: VehicleParams, drag: Drag, lib: Any) -> Any:
    """Evaluate f(x, u) of eq. 2.6 with the given math backend (x[i] indexes states)."""
    m, g = vp.mass_kg, vp.gravity_mps2
    ixx, iyy, izz = vp.inertia_xx_kgm2, vp.inertia_yy_kgm2, vp.inertia_zz_kgm2
    vx, vy, vz = x[3], x[4], x[5]
    phi, theta, psi = x[6], x[7], x[8]
    p, q, r = x[9], x[10], x[11]
    fz, tx, ty, tz = u[0], u[1], u[2], u[3]
    cphi, sphi = lib.cos(phi), lib.sin(phi)
    cth, sth = lib.cos(theta), lib.sin(theta)
    cpsi, spsi = lib.cos(psi), lib.sin(psi)
    a = fz / m
    # Third column of R = Rz(psi) Ry(theta) Rx(phi): thrust direction in the world.
    ax = (cpsi * sth * cphi + spsi * sphi) * a
    ay = (spsi * sth * cphi - cpsi * sphi) * a
    az = (cth * cphi) * a - g
    if drag.linear_n_per_mps:
        # Body-frame drag -c R^T v rotated back to the world is -c v.
        k = drag.linear_n_per_mps / m
        ax, ay, az = ax - k * vx, ay - k * vy, az - k * vz
    tx_d, ty_d, tz_d = tx, ty, tz
    if drag.angular_nm_per_radps:
        c = drag.angular_nm_per_radps
        tx_d, ty_d, tz_d = tx - c * p, ty - c * q, tz - c * r
    return lib.stack(
        [
            vx,
            vy,
            vz,
            ax,
            ay,
            az,
            p + sphi * sth / cth * q + cphi * sth / cth * r,
            cphi * q - sphi * r,
            sphi / cth * q + cphi / cth * r,
            (iyy - izz) / ixx * q * r + tx_d / ixx,
            (izz - ixx) / iyy * p * r + ty_d / iyy,
            (ixx - iyy) / izz * p * q + tz_d / izz,
        ]
    )


def dynamics_numpy(x: np.ndarray, u: np.ndarray, vp: VehicleParams, drag: Drag = Drag()) -> np.ndarray:
    """Return f(x, u).

    Parameters
    ----------
    x : (12,) or (12, n) array
        State(s).
    u : (4,) or (4, n) array
        Input(s) [N, N m].
    vp : VehicleParams
    drag : Drag, optional
        Aerodynamic drag (the planner's model has none).

    Returns
    -------
    (12,) or (12, n) array
        State derivative.
    """
    return _rhs(np.asarray(x, float), np.asarray(u, float), vp, drag, _Numpy)


def dynamics_casadi(vp: VehicleParams, drag: Drag = Drag()) -> ca.Function:
    """Return the CasADi SX function ``f(x[12], u[4]) -> xdot[12]``."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    return ca.Function("f", [x, u], [_rhs(x, u, vp, drag, _Casadi)], ["x", "u"], ["xdot"])


def hover_input(vp: VehicleParams) -> np.ndarray:
    """Return the input that holds any level, motionless state in equilibrium."""
    return np.array([vp.hover_thrust_n, 0.0, 0.0, 0.0])


def rotation_matrix(phi: float, theta: float, psi: float) -> np.ndarray:
    """Return R = Rz(psi) Ry(theta) Rx(phi), body (FLU) to world (ENU)."""
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    return np.array(
        [
            [cpsi * cth, cpsi * sth * sphi - spsi * cphi, cpsi * sth * cphi + spsi * sphi],
            [spsi * cth, spsi * sth * sphi + cpsi * cphi, spsi * sth * cphi - cpsi * sphi],
            [-sth, cth * sphi, cth * cphi],
        ]
    )


def rk4_step(
    x: np.ndarray,
    u: np.ndarray,
    dt: float,
    vp: VehicleParams,
    drag: Drag = Drag(),
    w: np.ndarray | None = None,
) -> np.ndarray:
    """Advance x by one RK4 step of length dt [s] with u (and additive w) held."""
    wv = np.zeros(NX) if w is None else w

    def f(xx: np.ndarray) -> np.ndarray:
        return dynamics_numpy(xx, u, vp, drag) + wv

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
