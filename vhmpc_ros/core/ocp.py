"""Multi-phase LGL pseudospectral optimal control through waypoints (thesis Chapter 3).

One phase per segment, N_k+1 LGL nodes each, joined at knots (double Lobatto points:
the knot state is shared, controls may jump). Each phase's duration is a decision
variable. The initial state, the interior waypoint positions and the final state
are imposed as variable bounds, so one built NLP is re-solved from any measured
state and mission with the same number of phases without rebuilding. Later
phases may use fewer nodes than the first (``nodes_later_phases``): the control
applied comes from the first phase, and each later phase is re-solved at full N
once it becomes the first.

NLP, for phases k = 1..K with nodes i = 0..N_k:

    min   sum_k (T_k / 2) sum_i w_i (1 + gamma * sqrt(||u_ki||^2 + eps^2))
    s.t.  sum_j D_ij x_kj - (T_k / 2) f(x_ki, u_ki) = 0        (collocation, eq. 3.9)
          x_10 = x0,  p(x_kN) = wp_k (k < K),  x_KN = x_f        (3.3 - 3.5)
          u_min <= u <= u_max,  |phi|, |theta| <= tilt_max,  T_min <= T_k <= T_max
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from vhmpc_ros.core.lgl import interpolate, lgl_diff_matrix, lgl_nodes, lgl_weights
from vhmpc_ros.core.model import dynamics_casadi, hover_input
from vhmpc_ros.core.params import NU, NX, Limits, MpcParams, VehicleParams
from vhmpc_ros.core.trajectory import Trajectory

NORM_SMOOTHING = 1e-3  # eps in sqrt(||u||^2 + eps^2); changes ||u|| by < 1e-7 N at hover thrust
TERMINALS = ("rest", "stop", "position")
_STOP_STATES = np.array([i for i in range(NX) if i != 8])  # every state but the heading psi
GUESS_ACCELERATION_MPS2 = 4.0  # a of the straight-line guess's bang-bang duration estimate 2 sqrt(d / a)


def running_cost(u: Any, gamma: Any, torque_regularization: float = 0.0, limits: Limits | None = None) -> Any:
    """Return the running cost L(u) of every OCP here at each column of u.

    L = 1 + gamma sqrt(||u||^2 + eps^2) + w ||tau / tau_max||^2 (w = 0: the
    thesis' integrand 1 + gamma ||u||, smoothed by eps = NORM_SMOOTHING).

    Parameters
    ----------
    u : (4, n) array, or a CasADi SX/MX matrix
        Inputs [Fz, tau_x, tau_y, tau_z] [N, N m], one node per column.
    gamma : float or CasADi symbol
        Weight of ||u||.
    torque_regularization : float
        w; ``limits`` gives tau_max when it is positive.

    Returns
    -------
    (n,) array, or a (1, n) CasADi row
    """
    symbolic = isinstance(u, (ca.SX, ca.MX))
    sum1 = ca.sum1 if symbolic else (lambda a: np.sum(a, axis=0))
    sqrt = ca.sqrt if symbolic else np.sqrt
    if not symbolic:
        u = np.asarray(u, dtype=float)
    cost = 1 + gamma * sqrt(sum1(u**2) + NORM_SMOOTHING**2)
    if torque_regularization > 0:
        if limits is None:
            raise ValueError("the torque term needs the limits (tau_max)")
        tau_max = np.array([limits.torque_xy_max_nm, limits.torque_xy_max_nm, limits.torque_z_max_nm])
        scale = ca.repmat(ca.DM(tau_max), 1, u.shape[1]) if symbolic else tau_max[:, None]
        cost = cost + torque_regularization * sum1((u[1:4, :] / scale) ** 2)
    return cost


def straight_line_guess(
    x0: np.ndarray,
    interior_targets: np.ndarray,
    final_state: np.ndarray,
    vehicle: VehicleParams,
    sigmas: Sequence[np.ndarray],
    duration_max_s: float = 30.0,
    fixed_duration_s: float | None = None,
) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Return a hover-attitude guess moving along straight lines between the targets.

    Positions follow a rest-to-rest smoothstep on each segment; durations the
    bang-bang estimate 2 sqrt(d / a), a = 4 m/s^2, clipped to [0.5, duration_max_s]
    (or ``fixed_duration_s`` for every phase).

    Parameters
    ----------
    x0 : (12,) array
        Initial state; the first sample is exactly x0.
    interior_targets : (K-1, 3) array
    final_state : (12,) array
        Its yaw is held along the way.
    sigmas : K arrays in [0, 1]
        Normalised times of each phase's samples.

    Returns
    -------
    durations : (K,) array [s]
    states : K arrays (n_k, 12)
    controls : K arrays (n_k, 4), hover thrust
    """
    points = np.vstack([x0[0:3], np.asarray(interior_targets).reshape(-1, 3), final_state[0:3]])
    if fixed_duration_s is not None:
        durations = np.full(len(sigmas), fixed_duration_s)
    else:
        dist = np.linalg.norm(np.diff(points, axis=0), axis=1)
        durations = np.clip(2.0 * np.sqrt(dist / GUESS_ACCELERATION_MPS2), 0.5, duration_max_s)
    states, controls = [], []
    for k, sigma in enumerate(sigmas):
        a, b = points[k], points[k + 1]
        shape = sigma**2 * (3 - 2 * sigma)  # smoothstep: zero velocity at both ends
        dshape = 6 * sigma * (1 - sigma)
        xk = np.zeros((sigma.size, NX))
        xk[:, 0:3] = a + shape[:, None] * (b - a)
        xk[:, 3:6] = dshape[:, None] * (b - a) / durations[k]
        xk[:, 8] = final_state[8]
        states.append(xk)
        controls.append(np.tile(hover_input(vehicle), (sigma.size, 1)))
    states[0][0] = x0
    return durations, states, controls


class SolveStatus(enum.Enum):
    """Outcome of one NLP solve."""

    OPTIMAL = "optimal"
    ACCEPTABLE = "acceptable"
    ITERATION_LIMIT = "iteration_limit"
    TIME_LIMIT = "time_limit"
    INFEASIBLE = "infeasible"
    FAILED = "failed"

    @property
    def usable(self) -> bool:
        """Return True when the solution satisfies the constraints to tolerance."""
        return self in (SolveStatus.OPTIMAL, SolveStatus.ACCEPTABLE)


_IPOPT_STATUS = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": SolveStatus.ITERATION_LIMIT,
    "Maximum_WallTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
    # Only a solve's deadline (``WaypointOcp.solve(deadline_s=...)``) requests a stop.
    "User_Requested_Stop": SolveStatus.TIME_LIMIT,
}


def status_from_ipopt(return_status: str) -> SolveStatus:
    """Return the SolveStatus of an IPOPT ``return_status`` string (unknown ones: FAILED)."""
    return _IPOPT_STATUS.get(return_status, SolveStatus.FAILED)


@dataclasses.dataclass(frozen=True)
class OcpSolution:
    """What one solve returned; the caller branches on ``status``."""

    status: SolveStatus
    solver_status: str
    trajectory: Trajectory | None
    cost: float
    iterations: int
    solve_time_s: float
    primal: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    constraint_violation: float = float("nan")


@dataclasses.dataclass(frozen=True)
class OcpSettings:
    """Structure and solver settings of one NLP (changing any of them rebuilds it)."""

    n_phases: int
    nodes_per_phase: int = 12  # N of the first phase (of every phase unless nodes_later_phases)
    nodes_later_phases: int | None = None  # N of phases 2..K; None: nodes_per_phase
    # "rest": all 12 final states fixed; "stop": at rest at the final position with the
    # heading free; "position": position only.
    terminal: str = "rest"
    fixed_duration_s: float | None = None  # one fixed horizon for all phases (fixed-horizon MPC)
    duration_min_s: float = 0.02
    duration_max_s: float = 30.0
    warm_start: bool = False
    tol: float = 1e-8
    acceptable_tol: float = 1e-5
    acceptable_iter: int = 5  # acceptable iterates in a row that end a solve (1: the first)
    acceptable_constr_viol_tol: float = 1e-2
    max_iter: int = 3000
    max_wall_time_s: float | None = None  # IPOPT wall-time limit per solve
    # IPOPT stops at the first iteration past the deadline a solve is given (``solve(deadline_s=...)``).
    deadline_stop: bool = False
    torque_regularization: float = 0.0  # weight of (T/2) sum w_i ||tau_i / tau_max||^2
    # The next target's position (the first interior knot, or the final position when one
    # phase is left) within a box of this half-width around it instead of exactly on it.
    next_target_box_m: float = 0.0
    extra_options: tuple = ()  # further (name, value) solver options

    @classmethod
    def from_mpc(cls, mpc: MpcParams, n_phases: int, **changes: Any) -> OcpSettings:
        """Return the settings cfg.mpc gives an NLP of n_phases (N, phase-duration bounds, torque term).

        ``changes`` set any other field (terminal, tolerances, budget, ...) or override these.
        """
        base = {
            "n_phases": n_phases,
            "nodes_per_phase": mpc.nodes_per_phase,
            "duration_min_s": mpc.phase_duration_min_s,
            "duration_max_s": mpc.phase_duration_max_s,
            "torque_regularization": mpc.torque_regularization,
        }
        return cls(**{**base, **changes})

    def __post_init__(self) -> None:
        if not 1 <= self.n_phases <= 50:
            raise ValueError(f"n_phases must be in [1, 50], got {self.n_phases}")
        if not 2 <= self.nodes_per_phase <= 60:
            raise ValueError(f"nodes_per_phase N must be in [2, 60], got {self.nodes_per_phase}")
        if self.nodes_later_phases is not None and not 2 <= self.nodes_later_phases <= 60:
            raise ValueError(f"nodes_later_phases must be in [2, 60], got {self.nodes_later_phases}")
        if self.terminal not in TERMINALS:
            raise ValueError(f"terminal must be one of {TERMINALS}, got {self.terminal!r}")
        if not 0 < self.duration_min_s < self.duration_max_s:
            raise ValueError("need 0 < duration_min_s < duration_max_s")
        if not self.next_target_box_m >= 0:
            raise ValueError(f"next_target_box_m must be >= 0, got {self.next_target_box_m}")

    @property
    def phase_nodes(self) -> tuple[int, ...]:
        """Return N_k, the polynomial degree of every phase."""
        later = self.nodes_per_phase if self.nodes_later_phases is None else self.nodes_later_phases
        return (self.nodes_per_phase,) + (later,) * (self.n_phases - 1)

    @property
    def trajectory_nodes(self) -> int:
        """Return the N of the uniform grid the returned trajectories use (max N_k)."""
        return max(self.phase_nodes)


class WaypointOcp:
    """The K-phase NLP, built once with CasADi SX and re-solved with new data."""

    def __init__(self, vehicle: VehicleParams, limits: Limits, settings: OcpSettings) -> None:
        self.vehicle = vehicle
        self.limits = limits
        self.settings = settings
        n = settings.nodes_per_phase
        self.tau = lgl_nodes(n)  # of the first phase
        self.weights = lgl_weights(n)
        self.diff = lgl_diff_matrix(n)
        self.phase_nodes = settings.phase_nodes
        # First state / control column of every phase (knots shared between phases).
        self._x_start = np.concatenate([[0], np.cumsum(self.phase_nodes)]).astype(int)
        self._u_start = np.concatenate([[0], np.cumsum(np.add(self.phase_nodes, 1))]).astype(int)
        self.n_state_cols = int(self._x_start[-1]) + 1
        self.n_control_cols = int(self._u_start[-1])
        # Exact resampling between each phase's grid and the uniform trajectory grid.
        n_traj = settings.trajectory_nodes
        tau_traj = lgl_nodes(n_traj)
        self._to_traj = {m: _resampling_matrix(lgl_nodes(m), tau_traj) for m in set(self.phase_nodes)}
        self._from_traj = {m: _resampling_matrix(tau_traj, lgl_nodes(m)) for m in set(self.phase_nodes)}
        self._f = dynamics_casadi(vehicle)
        self._deadline: _Deadline | None = None  # set by _nlpsol when settings.deadline_stop
        self._build()

    # ---- layout of the decision vector w = [T (K), vec(X) (12 x K N+1), vec(U) (4 x K (N+1))]
    def _split(self, w: ca.SX | np.ndarray) -> tuple:
        k = self.settings.n_phases
        nx_tot = NX * self.n_state_cols
        t = w[0:k]
        x = ca.reshape(w[k : k + nx_tot], NX, self.n_state_cols) if isinstance(w, ca.SX) else None
        u = ca.reshape(w[k + nx_tot :], NU, self.n_control_cols) if isinstance(w, ca.SX) else None
        return t, x, u

    @property
    def n_vars(self) -> int:
        """Return the length of the decision vector."""
        return self.settings.n_phases + NX * self.n_state_cols + NU * self.n_control_cols

    def _phase_terms(self, k: int, t_k: ca.SX, xk: ca.SX, uk: ca.SX, gamma: ca.SX) -> tuple[ca.SX, ca.SX]:
        """Return (collocation defects, cost) of phase k from its duration, states and controls."""
        n = self.phase_nodes[k]
        dmat = ca.DM(lgl_diff_matrix(n).T)
        g = ca.vec(ca.mtimes(xk, dmat) - 0.5 * t_k * self._f.map(n + 1)(xk, uk))
        running = running_cost(uk, gamma, self.settings.torque_regularization, self.limits).T
        return g, 0.5 * t_k * ca.dot(ca.DM(lgl_weights(n)), running)

    def _build(self) -> None:
        w = ca.SX.sym("w", self.n_vars)
        gamma = ca.SX.sym("gamma")
        t, x, u = self._split(w)
        g, cost = [], 0
        for k, n in enumerate(self.phase_nodes):
            xs, us = self._x_start[k], self._u_start[k]
            g_k, cost_k = self._phase_terms(k, t[k], x[:, xs : xs + n + 1], u[:, us : us + n + 1], gamma)
            g.append(g_k)
            cost += cost_k
        nlp = {"x": w, "p": gamma, "f": cost, "g": ca.vertcat(*g)}
        self._solver = self._nlpsol(nlp)
        self._n_g = int(nlp["g"].shape[0])

    def _nlpsol(self, nlp: dict) -> ca.Function:
        """Return the solver of the NLP (IPOPT with MUMPS; a backend may use another)."""
        s = self.settings
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": s.tol,
            "ipopt.acceptable_tol": s.acceptable_tol,
            "ipopt.acceptable_iter": s.acceptable_iter,
            "ipopt.acceptable_constr_viol_tol": s.acceptable_constr_viol_tol,
            "ipopt.max_iter": s.max_iter,
            "ipopt.fixed_variable_treatment": "make_parameter",
            "ipopt.linear_solver": "mumps",
        }
        if s.max_wall_time_s is not None:
            opts["ipopt.max_wall_time"] = float(s.max_wall_time_s)
        if s.warm_start:
            opts.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.warm_start_bound_push": 1e-6,
                    "ipopt.warm_start_bound_frac": 1e-6,
                    "ipopt.warm_start_slack_bound_push": 1e-6,
                    "ipopt.warm_start_slack_bound_frac": 1e-6,
                    "ipopt.warm_start_mult_bound_push": 1e-6,
                    "ipopt.mu_init": 1e-4,
                }
            )
        if s.deadline_stop:
            self._deadline = _Deadline(int(nlp["x"].shape[0]), int(nlp["g"].shape[0]), int(nlp["p"].shape[0]))
            opts["iteration_callback"] = self._deadline
        opts.update(dict(s.extra_options))  # last: they may override the warm-start values
        return ca.nlpsol("vhmpc_ocp", "ipopt", nlp, opts)

    # ---- bounds
    def bounds(
        self,
        x0: np.ndarray,
        interior_targets: np.ndarray,
        final_state: np.ndarray,
        tilt_max_rad: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (lbx, ubx) pinning x0, the knot positions and the final state.

        ``tilt_max_rad``: the bound on |phi|, |theta| at the nodes (None: the limit's).
        """
        s, lim = self.settings, self.limits
        tilt_max = lim.tilt_max_rad if tilt_max_rad is None else float(tilt_max_rad)
        k_ph = s.n_phases
        inf = np.inf
        if s.fixed_duration_s is not None:
            t_lo = t_hi = np.full(k_ph, s.fixed_duration_s)
        else:
            t_lo, t_hi = np.full(k_ph, s.duration_min_s), np.full(k_ph, s.duration_max_s)
        x_lo = np.full((NX, self.n_state_cols), -inf)
        x_hi = np.full((NX, self.n_state_cols), inf)
        x_lo[6:8, :], x_hi[6:8, :] = -tilt_max, tilt_max
        # The bound holds at the nodes only, so a measured state may be tilted past it.
        # The node after x0 (a few percent into the phase) may stay as tilted as x0 is:
        # forcing it back within the bound made such re-solves slow or infeasible.
        if self.n_state_cols > 2:
            tilt0 = np.maximum(np.abs(np.asarray(x0[6:8], float)), tilt_max)
            x_lo[6:8, 1], x_hi[6:8, 1] = -tilt0, tilt0
        x_lo[:, 0] = x_hi[:, 0] = x0
        for k in range(1, k_ph):
            x_lo[0:3, self._x_start[k]] = x_hi[0:3, self._x_start[k]] = interior_targets[k - 1]
        if s.terminal == "rest":
            x_lo[:, -1] = x_hi[:, -1] = final_state
        elif s.terminal == "stop":
            x_lo[_STOP_STATES, -1] = x_hi[_STOP_STATES, -1] = final_state[_STOP_STATES]
        else:
            x_lo[0:3, -1] = x_hi[0:3, -1] = final_state[0:3]
        if s.next_target_box_m > 0:
            col = self._x_start[1] if k_ph > 1 else -1
            centre = x_lo[0:3, col].copy()
            x_lo[0:3, col], x_hi[0:3, col] = centre - s.next_target_box_m, centre + s.next_target_box_m
        u_lo, u_hi = lim.input_bounds()
        u_lo = np.repeat(u_lo[:, None], self.n_control_cols, axis=1)
        u_hi = np.repeat(u_hi[:, None], self.n_control_cols, axis=1)
        lbx = np.concatenate([t_lo, x_lo.ravel(order="F"), u_lo.ravel(order="F")])
        ubx = np.concatenate([t_hi, x_hi.ravel(order="F"), u_hi.ravel(order="F")])
        return lbx, ubx

    # ---- conversions between the decision vector and a Trajectory
    def pack(self, traj: Trajectory) -> np.ndarray:
        """Return the decision vector of a trajectory with this NLP's K and the max N_k.

        Each phase is resampled on its own LGL grid (the identity when N_k = N).
        """
        s = self.settings
        if traj.n_phases != s.n_phases or traj.nodes_per_phase != s.trajectory_nodes:
            raise ValueError("trajectory shape does not match the NLP")
        x_cols = [traj.states[0, 0]]
        u_cols = []
        for k, n in enumerate(self.phase_nodes):
            resample = self._from_traj[n]
            xk = resample @ traj.states[k]
            x_cols.extend(xk[1:])
            u_cols.append(resample @ traj.controls[k])
        x = np.array(x_cols).T
        u = np.vstack(u_cols).T
        return np.concatenate([traj.durations_s, x.ravel(order="F"), u.ravel(order="F")])

    def unpack(self, w: np.ndarray, t0_s: float = 0.0) -> Trajectory:
        """Return the trajectory held in a decision vector."""
        s = self.settings
        k_ph = s.n_phases
        durations = np.asarray(w[:k_ph], float).copy()
        nx_tot = NX * self.n_state_cols
        x = np.asarray(w[k_ph : k_ph + nx_tot]).reshape(self.n_state_cols, NX)
        u = np.asarray(w[k_ph + nx_tot :]).reshape(self.n_control_cols, NU)
        states, controls = [], []
        for k, n in enumerate(self.phase_nodes):
            xs, us = self._x_start[k], self._u_start[k]
            xk, uk = x[xs : xs + n + 1], u[us : us + n + 1]
            if n != s.trajectory_nodes:  # exact: a degree-N_k polynomial on a finer grid
                xk = self._to_traj[n] @ xk
                uk = self._to_traj[n] @ uk
                xk[0], xk[-1] = x[xs], x[xs + n]  # keep the knots bit-exact
            states.append(xk)
            controls.append(uk)
        return Trajectory(t0_s, durations, np.stack(states), np.stack(controls))

    def initial_guess(
        self, x0: np.ndarray, interior_targets: np.ndarray, final_state: np.ndarray
    ) -> Trajectory:
        """Return :func:`straight_line_guess` on this NLP's LGL nodes as a trajectory."""
        s = self.settings
        sigma = 0.5 * (lgl_nodes(s.trajectory_nodes) + 1.0)
        durations, states, controls = straight_line_guess(
            x0,
            interior_targets,
            final_state,
            self.vehicle,
            [sigma] * s.n_phases,
            s.duration_max_s,
            s.fixed_duration_s,
        )
        states = np.stack(states)
        states[-1, -1, 0:3] = final_state[0:3]
        if s.terminal in ("rest", "stop"):
            states[-1, -1] = final_state
        return Trajectory(0.0, durations, states, np.stack(controls))

    # ---- solve
    def solve(
        self,
        x0: np.ndarray,
        interior_targets: np.ndarray,
        final_state: np.ndarray,
        gamma: float,
        guess: Trajectory | None = None,
        multipliers: tuple[np.ndarray, np.ndarray] | None = None,
        t0_s: float = 0.0,
        tilt_max_rad: float | None = None,
        deadline_s: float | None = None,
    ) -> OcpSolution:
        """Solve from x0 through the targets; never raises on a solver failure.

        Parameters
        ----------
        x0 : (12,) initial (measured) state.
        interior_targets : (K-1, 3) waypoint positions at the interior knots [m].
        final_state : (12,) state at the end of the last phase (only its position
            is used when ``settings.terminal == "position"``).
        gamma : weight of ||u|| in the running cost.
        guess : a trajectory with this NLP's shape to start from (warm start).
        multipliers : (lam_g, lam_x) from a previous solve of the same shape.
        t0_s : absolute time stamp given to the returned trajectory.
        tilt_max_rad : bound on |phi|, |theta| at the nodes [rad] (None: the limit's);
            a tighter one keeps the polynomial between the nodes inside the limit.
        deadline_s : ``time.perf_counter()`` time after which the solve stops at its next
            iteration (status TIME_LIMIT), besides ``settings.max_wall_time_s``; needs
            ``settings.deadline_stop`` (None: no deadline).
        """
        if deadline_s is not None and self._deadline is None:
            raise ValueError("a solve deadline needs an NLP built with deadline_stop")
        interior_targets = np.asarray(interior_targets, float).reshape(-1, 3)
        lbx, ubx = self.bounds(x0, interior_targets, final_state, tilt_max_rad)
        if guess is None:
            guess = self.initial_guess(x0, interior_targets, final_state)
        w0 = np.clip(self.pack(guess), lbx, ubx)
        args = {"x0": w0, "lbx": lbx, "ubx": ubx, "lbg": 0.0, "ubg": 0.0, "p": gamma}
        if multipliers is not None:
            args["lam_g0"], args["lam_x0"] = multipliers
        start = time.perf_counter()
        if self._deadline is not None:
            self._deadline.at_s = np.inf if deadline_s is None else float(deadline_s)
        try:
            res = self._solver(**args)
            stats = self._solver.stats()
        except RuntimeError as exc:  # evaluation errors surface here
            return OcpSolution(
                SolveStatus.FAILED, str(exc), None, float("nan"), 0, time.perf_counter() - start
            )
        finally:
            if self._deadline is not None:
                self._deadline.at_s = np.inf
        elapsed = time.perf_counter() - start
        solver_status = str(stats.get("return_status", "unknown"))
        status = status_from_ipopt(solver_status)
        w = np.asarray(res["x"]).ravel()
        if not np.all(np.isfinite(w)):
            status = SolveStatus.FAILED
        iterations = int(stats.get("iter_count", 0))
        return OcpSolution(
            status=status,
            solver_status=solver_status,
            trajectory=self.unpack(w, t0_s),
            cost=float(res["f"]),
            iterations=iterations,
            solve_time_s=elapsed,
            primal=w,
            lam_g=np.asarray(res["lam_g"]).ravel(),
            lam_x=np.asarray(res["lam_x"]).ravel(),
            constraint_violation=float(np.max(np.abs(np.asarray(res["g"])))) if self._n_g else 0.0,
        )

    # ---- warm start across windows
    def carry_multipliers(
        self, source: WaypointOcp, lam_g: np.ndarray, lam_x: np.ndarray, first_phase: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return (lam_g, lam_x) for this NLP from a solve of ``source``.

        Source phase ``first_phase + k`` supplies this NLP's phase k; where the node
        counts differ, multipliers are resampled per unit LGL weight (as costates
        are), and phases past the source's last get zeros.
        """
        g_out = np.zeros(self._n_g)
        x_out = np.zeros(self.n_vars)
        src_g = source._phase_rows(lam_g)
        src_t, src_x, src_u = source._phase_vars(lam_x)
        dst_t, dst_x, dst_u = self._phase_vars(x_out)  # views into x_out
        row = 0
        for k, n in enumerate(self.phase_nodes):
            size = (n + 1) * NX
            j = first_phase + k
            if j < source.settings.n_phases:
                m = source.phase_nodes[j]
                g_out[row : row + size] = _resample_density(src_g[j], m, n).ravel()
                dst_t[k] = src_t[j]
                dst_x[k][:] = _resample_density(src_x[j], m, n)
                dst_u[k][:] = _resample_density(src_u[j], m, n)
            row += size
        return g_out, x_out

    def _phase_rows(self, lam_g: np.ndarray) -> list[np.ndarray]:
        """Return the collocation multipliers of every phase, each (N_k+1, 12)."""
        out, row = [], 0
        for n in self.phase_nodes:
            out.append(np.asarray(lam_g[row : row + (n + 1) * NX]).reshape(n + 1, NX))
            row += (n + 1) * NX
        return out

    def _phase_vars(self, v: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Return (T (K,), [X_k (N_k+1, 12)], [U_k (N_k+1, 4)]) as views into a variable vector."""
        k_ph = self.settings.n_phases
        nx_tot = NX * self.n_state_cols
        x = v[k_ph : k_ph + nx_tot].reshape(self.n_state_cols, NX)
        u = v[k_ph + nx_tot :].reshape(self.n_control_cols, NU)
        xs = [x[a : a + n + 1] for a, n in zip(self._x_start, self.phase_nodes)]
        us = [u[a : a + n + 1] for a, n in zip(self._u_start, self.phase_nodes)]
        return v[:k_ph], xs, us


class IterationCallback(ca.Callback):
    """The base of an nlpsol ``iteration_callback``: called with the iterate after every iteration.

    ``eval`` gets the nlpsol outputs (x, f, g, lam_x, lam_g, lam_p) and returns [1] to ask
    the solver to stop (IPOPT: ``User_Requested_Stop``), [0] to go on.
    """

    def __init__(self, name: str, n_x: int, n_g: int, n_p: int) -> None:
        ca.Callback.__init__(self)
        self._sizes = {"x": n_x, "lam_x": n_x, "g": n_g, "lam_g": n_g, "f": 1, "lam_p": n_p}
        self.construct(name, {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[ca.nlpsol_out(i)], 1)


class _Deadline(IterationCallback):
    """Asks IPOPT to stop once ``time.perf_counter()`` passes ``at_s``.

    Per call, unlike IPOPT's ``max_wall_time`` (fixed when the NLP is built), so that
    several solves in one cycle share what is left of its budget. Measured: no cost
    per iteration beyond the run-to-run noise (docs/performance.md).
    """

    def __init__(self, n_x: int, n_g: int, n_p: int) -> None:
        self.at_s = np.inf
        super().__init__("vhmpc_deadline", n_x, n_g, n_p)

    def eval(self, arg: list) -> list:
        return [1 if time.perf_counter() > self.at_s else 0]


def _resample_density(values: np.ndarray, n_from: int, n_to: int) -> np.ndarray:
    """Return node multipliers (N_from+1, m) moved to an N_to grid per unit LGL weight.

    The end rows (knot multipliers) are carried as they are.
    """
    if n_from == n_to:
        return values
    w_from, w_to = lgl_weights(n_from), lgl_weights(n_to)
    density = _resampling_matrix(lgl_nodes(n_from), lgl_nodes(n_to)) @ (values / w_from[:, None])
    out = density * w_to[:, None]
    out[0], out[-1] = values[0], values[-1]
    return out


def _resampling_matrix(nodes: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Return M with M @ values = the interpolating polynomial through (nodes, values) at query."""
    m = interpolate(nodes, np.eye(nodes.shape[0]), query)
    m[np.isclose(m, 0.0, atol=1e-15)] = 0.0
    return m
