"""High-rate stabilising feedback: LQR on the linearisation at hover.

The thesis (end of Chapter 2) applies the MPC's plan between updates through
"high-frequency stabilising controllers". Here that is u = u*(t) + K (x*(t) - x)
with K the continuous-time LQR gain of the model linearised at level hover,
with the yaw of the error taken out so the gain holds at any heading.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.linalg import solve_continuous_are

from vhmpc_ros.core.model import dynamics_casadi, hover_input
from vhmpc_ros.core.params import NX, Limits, VehicleParams

# Bryson's rule: the largest acceptable deviation of each state and input.
STATE_SCALE = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 0.3, 0.3, 0.5, 2.0, 2.0, 2.0])
INPUT_FRACTION = 0.5  # of each input's range


def hover_linearisation(vehicle: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Return (A, B), the Jacobians of the model at level hover with zero yaw."""
    f = dynamics_casadi(vehicle)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", 4)
    jac = ca.Function("hover_linearisation", [x, u], [ca.jacobian(f(x, u), x), ca.jacobian(f(x, u), u)])
    a, b = (np.asarray(m) for m in jac(np.zeros(NX), hover_input(vehicle)))
    return a, b


def hover_lqr_gain(a: np.ndarray, b: np.ndarray, limits: Limits) -> np.ndarray:
    """Return the (4, 12) LQR gain K at level hover, for u = u_h + K (x_ref - x).

    Parameters
    ----------
    a, b : the hover linearisation (``hover_linearisation``).
    limits : input bounds (the input weights come from them).
    """
    lower, upper = limits.input_bounds()
    u_scale = INPUT_FRACTION * (upper - lower) / 2.0
    q = np.diag(1.0 / STATE_SCALE**2)
    r = np.diag(1.0 / u_scale**2)
    p = solve_continuous_are(a, b, q, r)
    return np.linalg.solve(r, b.T @ p)


def _world_to_yaw(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_frame_error(x_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Return x_ref - x with positions and velocities rotated into the current yaw frame."""
    err = x_ref - x
    rot = _world_to_yaw(x[8])
    err[0:3] = rot @ err[0:3]
    err[3:6] = rot @ err[3:6]
    err[8] = (err[8] + np.pi) % (2 * np.pi) - np.pi
    return err


class TrackingFeedback:
    """u = u_ff + K (x_ref - x), saturated; K from the hover LQR."""

    def __init__(self, vehicle: VehicleParams, limits: Limits) -> None:
        a, b = hover_linearisation(vehicle)
        self.gain = hover_lqr_gain(a, b, limits)
        self.limits = limits
        self.closed_loop = a - b @ self.gain
        # exp(A_cl t) = V exp(L t) V^-1: the eigenvectors are well conditioned (~1e2).
        self._eig, self._vec = np.linalg.eig(self.closed_loop)
        self._vec_inv = np.linalg.inv(self._vec)

    def decay(self, x_ref: np.ndarray, x: np.ndarray, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return how the deviation x - x_ref dies out under this feedback, by the linearisation.

        Returns (dx, du): (n, 12) state deviations at the times after now (world
        frame, at the heading of x) and the (n, 4) feedback inputs -K dx that make them.
        """
        err = -yaw_frame_error(x_ref, x)
        t = np.maximum(np.asarray(times_s, float), 0.0)
        modes = np.exp(np.outer(t, self._eig)) * (self._vec_inv @ err)  # (n, 12)
        e = np.real(modes @ self._vec.T)  # rows: exp(A_cl t_i) err, yaw frame
        du = -e @ self.gain.T
        rot = _world_to_yaw(float(x[8]))
        dx = e.copy()
        dx[:, 0:3] = e[:, 0:3] @ rot
        dx[:, 3:6] = e[:, 3:6] @ rot
        return dx, du

    def command(self, u_ff: np.ndarray, x_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Return the saturated feedback command."""
        return self.limits.clip_input(u_ff + self.gain @ yaw_frame_error(x_ref, x))
