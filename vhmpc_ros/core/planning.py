"""The offline optimal trajectory through a mission (thesis Chapter 3), with its checks.

``plan_mission`` builds the K-phase LGL problem, solves it once from rest and
verifies the result three ways: the waypoints and the final state are met, how
constant the covector-mapping Hamiltonian is within each phase, and how close
each phase's polynomial is to a real trajectory of the model (integrated open
loop under the interpolated control). ``PlanResult.summary()`` is the content of
``plan.json``.

With ``switch_knots`` the plan is refined at its thrust switches (knots at the
switches, as in the pseudospectral knotting methods of Ross and Fahroo, and the
switching times as decision variables): each phase is split into intervals where
the thrust of the first solve crosses from one bound to the other, the thrust of
each interval is held at its arc's bound, the intervals' durations are free and
only the knots at the waypoints pin the position. The MPC's NLP is not changed by
this: it is an option of the offline plan.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any, Protocol

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from vhmpc_ros.core import costates as cst
from vhmpc_ros.core.controller import MUMPS_OPTIONS
from vhmpc_ros.core.json_values import finite_or_none
from vhmpc_ros.core.lgl import barycentric_weights, interpolate, lgl_nodes
from vhmpc_ros.core.model import dynamics_casadi, dynamics_numpy
from vhmpc_ros.core.ocp import (
    NORM_SMOOTHING,
    IterationCallback,
    OcpSettings,
    OcpSolution,
    SolveStatus,
    WaypointOcp,
    running_cost,
)
from vhmpc_ros.core.params import NU, NX, Config, Limits, Mission, VehicleParams
from vhmpc_ros.core.trajectory import Trajectory

DEFAULT_PLAN_NODES = 20  # N of the offline plan (README, "Offline plan": why 20)
NODES_RANGE = (2, 60)  # what OcpSettings accepts
MAX_WAYPOINTS = 49  # OcpSettings allows 50 phases: the waypoints plus the final point
OPEN_LOOP_RTOL = 1e-10
OPEN_LOOP_ATOL = 1e-10
OPEN_LOOP_STEPS_PER_SPACING = 2  # max_step = (smallest node spacing of the phase) / this
DUPLICATE_DISTANCE_M = 1e-6  # consecutive points closer than this make a zero-length phase
KNOT_CONTINUOUS_STATES = tuple(range(3, NX))  # not pinned at a waypoint knot: their costate is continuous
HAMILTONIAN_ESTIMATOR = (
    "least-squares member of the LGL costate family (raw -nu/w plus the null space of the interior "
    "costate equations) closing the end-node costate equations, dH/du = 0, sum w H = 0 and the "
    "knot continuity of the velocity, attitude and rate costates; at the nodes on the tilt bound the "
    "density of the bound's multiplier is re-estimated with them, of the bound's sign"
)
TILT_ARC_TOL_RAD = 1e-3  # a node within this of the tilt bound lies on the constrained arc
HAMILTONIAN_SPREAD_NODES = "interior nodes 1..N-1 of each phase (all nodes: hamiltonian_rel_spread_all)"
HAMILTONIAN_SPREAD_NODES_KNOTTED = (
    "interior nodes 1..N-1 of every interval of each phase: the end nodes of the intervals (the waypoint "
    "and switch knots), where the LGL costate equations are not imposed, are left out (all nodes: "
    "hamiltonian_rel_spread_all)"
)
DEFAULT_INTERVAL_NODES = 10  # N of each interval of the mesh refined at the thrust switches
SWITCH_KNOT_MIN_TAU = 1e-3  # no switch knot closer than this to an interval's end (tau in [-1, 1])
# The refined solve runs to IPOPT's tolerance: the MPC's rule of ending at a few acceptable
# iterates in a row is for its cycle budget (0 disables it; the offline plan has no budget).
REFINED_ACCEPTABLE_ITER = 0
DURATION_BOUND_RTOL = 1e-3  # an interval this close to a duration bound (relative) is on it (IPOPT: 2e-4)
SWITCH_SEARCH_POINTS = 201  # samples of the thrust polynomial between two arcs, to find its crossing


class PlanProgress(Protocol):
    """What ``plan_mission`` reports to while it works."""

    def stage(self, name: str) -> None:
        """Announce a stage: "build", "solve", "verify"."""

    def step(self, count: int, **info: float) -> None:
        """Report solver iteration ``count`` (objective, infeasibility)."""


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """The solved plan, its checks and the numbers behind ``plan.json``."""

    status: SolveStatus
    solver_status: str
    solution: OcpSolution
    mission: Mission
    initial_state: np.ndarray  # (12,)
    nodes_per_phase: int
    gamma: float
    torque_regularization: float
    build_time_s: float
    waypoint_errors_m: np.ndarray  # (K-1,) ||p(t_k) - wp_k||
    final_state_error: float  # max abs over the 12 states at t_f
    hamiltonian: np.ndarray  # (K, N+1) H at every node, from the fitted costates
    hamiltonian_rel_spread: np.ndarray  # (K,) (max - min) / max(|mean|, 1) over the interior nodes
    phase_open_loop_errors_m: np.ndarray  # (K,)
    phase_open_loop_errors_saturated_m: np.ndarray  # (K,) the same with u*(t) clipped to its bounds
    input_bound_overshoot: np.ndarray  # (4,) largest excess of u*(t) over its bounds between nodes
    costates: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0, NX)))  # (K, N+1, 12)
    hamiltonian_raw: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))  # -nu/w
    hamiltonian_weighted_mean: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    hamiltonian_comparison: dict[str, dict[str, list[float | None]]] = dataclasses.field(default_factory=dict)
    thrust_bounds_n: tuple[float, float] = (0.0, 0.0)
    # The mesh: the mission phase of each NLP interval (None: one interval per phase).
    interval_phase: np.ndarray | None = None
    switch_knots: bool = False  # the refinement at the thrust switches was asked for
    mesh_passes: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # what the refinement did
    # sum w H / sum w of each interval (raw multipliers): zero by each free duration's stationarity.
    hamiltonian_weighted_mean_intervals: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    # Per interval with the thrust held at a bound: the minimum principle's sign check.
    switching_check: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    # The tilt-bound multiplier on the constrained arcs: re-estimated by the costate fit.
    tilt_bound_multiplier: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Per interval: -1 at its duration's lower bound, +1 at its upper bound, 0 inside. There
    # the duration's stationarity has the bound's multiplier: sum w H >= 0 at the lower bound
    # (a shorter interval would be cheaper), <= 0 at the upper one, instead of = 0.
    duration_at_bound: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))

    @property
    def phase_of_interval(self) -> np.ndarray:
        """Return the mission phase of every interval of the NLP, shape (intervals,)."""
        if self.interval_phase is not None:
            return np.asarray(self.interval_phase, int)
        return np.arange(self.mission.waypoints_m.shape[0] + 1)

    @property
    def phase_durations_s(self) -> np.ndarray:
        """Return the duration of each mission phase (the sum of its intervals) [s]."""
        traj = self.trajectory
        if traj is None:
            return np.array([])
        ip = self.phase_of_interval
        return np.array([np.sum(traj.durations_s[ip == k]) for k in range(int(ip[-1]) + 1)])

    def per_phase(self, values: np.ndarray) -> list[np.ndarray]:
        """Return, per mission phase, the node values of its intervals concatenated.

        ``values`` has one row of N+1 node values per interval; a knot inside a phase
        contributes both its nodes (the end of one interval, the start of the next).
        """
        return _group(values, self.phase_of_interval)

    @property
    def trajectory(self) -> Trajectory | None:
        """Return the optimal trajectory (None when the solver returned none)."""
        return self.solution.trajectory

    @property
    def total_time_s(self) -> float:
        """Return the mission time, the sum of the phase durations [s]."""
        traj = self.trajectory
        return float(np.sum(traj.durations_s)) if traj is not None else float("nan")

    def thrust_arcs(self) -> list[list[dict[str, Any]]]:
        """Return, per phase, H's level on each run of nodes with the thrust at a bound (docs/theory.md)."""
        traj = self.trajectory
        if traj is None or not self.hamiltonian.size:
            return []
        lo, hi = self.thrust_bounds_n
        ip = self.phase_of_interval
        return [
            [
                {**dataclasses.asdict(a), "phase": int(ip[k]), "interval": k}
                for a in cst.bang_arcs(traj.controls[k][:, 0], lo, hi, self.hamiltonian[k])
            ]
            for k in range(self.hamiltonian.shape[0])
        ]

    def summary(self) -> dict[str, Any]:
        """Return the JSON-ready summary (the ``plan.json`` contract plus extras)."""
        traj = self.trajectory
        sol = self.solution
        durations = self.phase_durations_s
        ham_phases = self.per_phase(self.hamiltonian) if self.hamiltonian.size else []
        knotted = self.interval_phase is not None
        return {
            "status": self.status.value,
            "phase_durations_s": _floats(durations),
            "total_time_s": finite_or_none(self.total_time_s),
            "waypoint_errors_m": _floats(self.waypoint_errors_m),
            "final_state_error": finite_or_none(self.final_state_error),
            "hamiltonian_rel_spread": _floats(self.hamiltonian_rel_spread),
            "hamiltonian_spread_nodes": HAMILTONIAN_SPREAD_NODES_KNOTTED
            if knotted
            else HAMILTONIAN_SPREAD_NODES,
            "hamiltonian_weighted_mean": _floats(self.hamiltonian_weighted_mean),
            "hamiltonian_weighted_mean_intervals": _floats(self.hamiltonian_weighted_mean_intervals),
            "interval_duration_at_bound": [int(v) for v in self.duration_at_bound],
            "phase_open_loop_errors_m": _floats(self.phase_open_loop_errors_m),
            "solve_time_s": finite_or_none(sol.solve_time_s),
            "iterations": int(sol.iterations),
            "nodes_per_phase": int(self.nodes_per_phase),
            # Beyond the contract.
            "solver_status": self.solver_status,
            "gamma": float(self.gamma),
            "torque_regularization": float(self.torque_regularization),
            "cost": finite_or_none(sol.cost),
            "constraint_violation": finite_or_none(sol.constraint_violation),
            "build_time_s": finite_or_none(self.build_time_s),
            "phase_open_loop_errors_saturated_m": _floats(self.phase_open_loop_errors_saturated_m),
            "input_bound_overshoot": _floats(self.input_bound_overshoot),
            "hamiltonian_mean": _floats([np.mean(h) for h in ham_phases]),
            "hamiltonian_rel_spread_all": _floats([relative_spread(h) for h in ham_phases]),
            "hamiltonian_interior_max_abs": _floats(
                [np.max(np.abs(h)) for h in self.per_phase(self.hamiltonian[:, 1:-1])]
            )
            if self.hamiltonian.shape[-1] > 2
            else [],
            "hamiltonian_estimator": HAMILTONIAN_ESTIMATOR,
            "hamiltonian_thrust_arcs": self.thrust_arcs(),
            "hamiltonian_estimator_comparison": self.hamiltonian_comparison,
            "hamiltonian": [_floats(row) for row in ham_phases],
            "hamiltonian_raw_rel_spread": _floats(relative_spread(self.hamiltonian_raw))
            if self.hamiltonian_raw.size
            else [],
            "knot_times_s": _floats(np.concatenate([[0.0], np.cumsum(durations)]) + traj.t0_s)
            if traj is not None
            else [],
            "switch_knots": bool(self.switch_knots),
            "intervals_per_phase": [int(np.sum(self.phase_of_interval == k)) for k in range(len(durations))],
            "interval_knot_times_s": _floats(traj.knot_times_s) if traj is not None else [],
            "mesh_passes": self.mesh_passes,
            "switching_function_check": self.switching_check,
            "tilt_bound_multiplier": self.tilt_bound_multiplier,
            "waypoints_m": [_floats(p) for p in self.mission.waypoints_m],
            "final_state": _floats(self.mission.final_state()),
            "initial_state": _floats(self.initial_state),
        }


def plan_mission(
    cfg: Config,
    mission: Mission | None = None,
    nodes: int = DEFAULT_PLAN_NODES,
    gamma: float | None = None,
    torque_regularization: float | None = None,
    initial_state: np.ndarray | None = None,
    progress: PlanProgress | None = None,
    switch_knots: bool = False,
    interval_nodes: int = DEFAULT_INTERVAL_NODES,
    tilt_arc_tol_rad: float = TILT_ARC_TOL_RAD,
) -> PlanResult:
    """Solve the optimal trajectory through a mission and verify it.

    Parameters
    ----------
    cfg : Config
        Vehicle, limits and method parameters.
    mission : Mission, optional
        Waypoints and final rest point; ``cfg.mission`` (the thesis mission) by default.
    nodes : int
        N, the polynomial degree of each phase (N+1 LGL nodes).
    gamma : float, optional
        Weight of ||u|| in the cost; ``cfg.mpc.gamma`` by default.
    torque_regularization : float, optional
        Weight of the convex torque term (``OcpSettings``); ``cfg.mpc.torque_regularization``
        by default, 0 is the thesis' cost exactly.
    initial_state : (12,) array, optional
        Start state; at rest at the origin by default.
    progress : PlanProgress, optional
        Receives the stages and every solver iteration.
    switch_knots : bool
        Refine the solution at its thrust switches (docs/theory.md, "Knots at the thrust
        switches"): split every phase where its thrust crosses from one bound to the
        other into intervals of ``interval_nodes`` + 1 nodes, hold the thrust of each
        interval at the bound of its arc, leave the interval durations (the switching
        times) and the position at the new knots free, and re-solve from the first
        solution resampled. The result is the refined solve when it is usable
        (``mesh_passes`` says what happened), else the first solve.
    interval_nodes : int
        N of each interval of the refined mesh.
    tilt_arc_tol_rad : float
        The costate fit re-estimates the tilt bound's multiplier at the nodes within this
        of the bound [rad] (``tilt_bound_side``; 0: only at nodes exactly on it).

    Returns
    -------
    PlanResult
        Never raises on a solver failure: ``status`` says what happened.

    Raises
    ------
    ValueError
        On a malformed mission, N (or interval_nodes) out of range, a negative or
        non-finite gamma or tilt_arc_tol_rad.
    """
    mission = cfg.mission if mission is None else mission
    gamma = cfg.mpc.gamma if gamma is None else float(gamma)
    reg = cfg.mpc.torque_regularization if torque_regularization is None else float(torque_regularization)
    x0 = np.zeros(NX) if initial_state is None else np.asarray(initial_state, float).reshape(NX)
    _check_inputs(mission, nodes, gamma, reg, x0)
    _check_nodes(interval_nodes, "nodes per interval")
    if not (np.isfinite(tilt_arc_tol_rad) and tilt_arc_tol_rad >= 0.0):
        raise ValueError(f"tilt_arc_tol_rad must be finite and >= 0, got {tilt_arc_tol_rad}")
    n_phases = mission.waypoints_m.shape[0] + 1

    phase_of = np.arange(n_phases)
    ocp, sol, build_time_s = _build_and_solve(cfg, mission, x0, nodes, gamma, reg, phase_of, None, progress)
    passes: list[dict[str, Any]] = []
    if switch_knots and sol.status is SolveStatus.OPTIMAL and sol.trajectory is not None:
        refined = split_at_switches(sol.trajectory, phase_of, cfg.limits, interval_nodes)
        if refined is None:
            passes.append({"intervals": int(phase_of.size), "status": "no thrust switch to place a knot at"})
        else:
            guess, new_phase_of = refined
            held = arc_thrust(guess, cfg.limits)
            new = _build_and_solve(
                cfg,
                mission,
                x0,
                interval_nodes,
                gamma,
                reg,
                new_phase_of,
                guess,
                progress,
                held,
                acceptable_iter=REFINED_ACCEPTABLE_ITER,
            )
            passes.append(
                {
                    "intervals": int(new_phase_of.size),
                    "status": new[1].status.value,
                    "solver_status": new[1].solver_status,
                    "iterations": int(new[1].iterations),
                    "coarse_total_time_s": float(np.sum(sol.trajectory.durations_s)),
                }
            )
            if new[1].status.usable:
                ocp, sol, build_time_s = new
                phase_of, nodes = new_phase_of, interval_nodes

    _stage(progress, "verify")
    result = _verify(ocp, sol, cfg, mission, x0, nodes, gamma, reg, build_time_s, phase_of, tilt_arc_tol_rad)
    return dataclasses.replace(result, switch_knots=bool(switch_knots), mesh_passes=passes)


def _build_and_solve(
    cfg: Config,
    mission: Mission,
    x0: np.ndarray,
    nodes: int,
    gamma: float,
    reg: float,
    phase_of: np.ndarray,
    guess: Trajectory | None,
    progress: PlanProgress | None,
    held_thrust_n: np.ndarray | None = None,
    acceptable_iter: int | None = None,
) -> tuple[WaypointOcp, OcpSolution, float]:
    """Build the NLP of one mesh (``phase_of``: the mission phase of each interval) and solve it.

    ``acceptable_iter``: IPOPT's acceptable-iterate rule (None: the MPC's setting).
    """
    _stage(progress, "build")
    start = time.perf_counter()
    n_int = int(phase_of.size)
    monitor = _IterationMonitor(n_int, nodes) if progress is not None else None
    iteration_options = (("iteration_callback", monitor),) if monitor is not None else ()
    settings = OcpSettings.from_mpc(
        cfg.mpc,
        n_int,
        nodes_per_phase=nodes,
        terminal="rest",
        torque_regularization=reg,
        extra_options=MUMPS_OPTIONS + iteration_options,  # the MPC's MUMPS settings: 1.4-3x faster here
        **({} if acceptable_iter is None else {"acceptable_iter": int(acceptable_iter)}),
    )
    if n_int == mission.waypoints_m.shape[0] + 1:
        ocp = WaypointOcp(cfg.vehicle, cfg.limits, settings)
        targets = mission.waypoints_m
    else:
        ocp = _KnottedOcp(cfg.vehicle, cfg.limits, settings, phase_of, held_thrust_n)
        targets = knot_targets(mission, phase_of, guess)
    build_time_s = time.perf_counter() - start

    _stage(progress, "solve")
    if monitor is not None:
        monitor.listener = progress
    sol = ocp.solve(x0, targets, mission.final_state(), gamma, guess=guess)
    if monitor is not None:
        monitor.listener = None
    return ocp, sol, build_time_s


class _KnottedOcp(WaypointOcp):
    """The mission NLP on a finer mesh: knots inside a phase leave the position free.

    ``WaypointOcp`` pins the position at every knot between its phases; here only the
    knots where the mission phase changes are waypoints, and the others (switch knots)
    join two intervals of one phase with the whole state continuous and free.
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        limits: Limits,
        settings: OcpSettings,
        phase_of: np.ndarray,
        thrust_n: np.ndarray | None = None,
    ):
        self.phase_of = np.asarray(phase_of, int)
        if self.phase_of.size != settings.n_phases:
            raise ValueError("phase_of needs one mission phase per interval")
        self.thrust_n = None if thrust_n is None else np.asarray(thrust_n, float)
        super().__init__(vehicle, limits, settings)

    def bounds(
        self,
        x0: np.ndarray,
        interior_targets: np.ndarray,
        final_state: np.ndarray,
        tilt_max_rad: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return ``WaypointOcp.bounds`` with the position free at the switch knots."""
        lbx, ubx = super().bounds(x0, interior_targets, final_state, tilt_max_rad)
        if self.thrust_n is not None:
            first_u = self.settings.n_phases + NX * self.n_state_cols
            for k, n in enumerate(self.phase_nodes):
                if np.isfinite(self.thrust_n[k]):
                    cols = first_u + NU * (int(self._u_start[k]) + np.arange(n + 1))
                    lbx[cols] = ubx[cols] = self.thrust_n[k]
        for k in np.nonzero(self.phase_of[1:] == self.phase_of[:-1])[0] + 1:
            first = self.settings.n_phases + NX * int(self._x_start[k])
            lbx[first : first + 3], ubx[first : first + 3] = -np.inf, np.inf
        return lbx, ubx


def arc_thrust(traj: Trajectory, limits: Limits) -> np.ndarray:
    """Return the thrust bound each interval of a split trajectory is held at, nan where it stays free [N].

    ``split_at_switches`` leaves bang arcs at one bound only in each interval: that
    bound; an interval with no node at a bound keeps its thrust free. (Holding only the
    intervals mostly at a bound was tried on the thesis mission: the free ones ring
    again, H's spread doubles and the cost is higher.)
    """
    lo, hi = limits.thrust_min_n, limits.thrust_max_n
    out = np.full(traj.n_phases, np.nan)
    for k in range(traj.n_phases):
        thrust = traj.controls[k][:, 0]
        arcs = cst.bang_arcs(thrust, lo, hi, np.zeros_like(thrust))
        if arcs:
            out[k] = hi if arcs[0].at_upper else lo
    return out


def knot_targets(mission: Mission, phase_of: np.ndarray, guess: Trajectory | None) -> np.ndarray:
    """Return the position at each interior knot of a mesh: its waypoint, or the guess's at a switch knot."""
    rows = []
    for k in range(1, phase_of.size):
        if phase_of[k] != phase_of[k - 1]:
            rows.append(mission.waypoints_m[phase_of[k - 1]])
        else:
            rows.append(guess.states[k, 0, 0:3] if guess is not None else np.zeros(3))
    return np.array(rows, float).reshape(-1, 3)


def switch_points(thrust_n: np.ndarray, tau: np.ndarray, lower_n: float, upper_n: float) -> list[float]:
    """Return where a phase's thrust switches from one bound to the other, as tau in (-1, 1).

    Parameters
    ----------
    thrust_n : (N+1,) thrust at the LGL nodes ``tau`` [N].
    tau : (N+1,) the nodes.
    lower_n, upper_n : the thrust bounds [N].

    Returns
    -------
    list of float
        For each pair of consecutive bang arcs (``costates.bang_arcs``) at opposite
        bounds, where the interpolated thrust crosses mid-range between them (the
        first crossing; the middle of the gap when the polynomial does not cross).
        Arcs at the same bound (an unsaturated stretch between them) give none.
    """
    arcs = cst.bang_arcs(thrust_n, lower_n, upper_n, np.zeros_like(thrust_n))
    bary = barycentric_weights(tau)
    middle = 0.5 * (lower_n + upper_n)
    out = []
    for a, b in zip(arcs, arcs[1:]):
        if a.at_upper == b.at_upper:
            continue
        grid = np.linspace(tau[a.last], tau[b.first], SWITCH_SEARCH_POINTS)
        excess = interpolate(tau, thrust_n, grid, weights=bary) - middle
        cross = np.nonzero(np.sign(excess[:-1]) != np.sign(excess[1:]))[0]
        if cross.size:
            i = int(cross[0])
            point = grid[i] - excess[i] * (grid[i + 1] - grid[i]) / (excess[i + 1] - excess[i])
        else:
            point = 0.5 * (grid[0] + grid[-1])
        if -1.0 + SWITCH_KNOT_MIN_TAU < point < 1.0 - SWITCH_KNOT_MIN_TAU:
            out.append(float(point))
    return out


def split_at_switches(
    traj: Trajectory, phase_of: np.ndarray, limits: Limits, nodes: int | None = None
) -> tuple[Trajectory, np.ndarray] | None:
    """Return the trajectory resampled on a mesh with a knot at each thrust switch, or None if none.

    Each interval with switches (``switch_points``) becomes one interval per arc, each
    with N+1 LGL nodes where the interval's polynomials are evaluated (controls clipped
    to their bounds); the durations split in proportion. ``nodes``: N of the new
    intervals (None: the trajectory's). Returns the new trajectory (the initial guess
    of the refined NLP) and the mission phase of each new interval.
    """
    tau = traj.tau
    new_tau = tau if nodes is None else lgl_nodes(nodes)
    bary = barycentric_weights(tau)
    u_lo, u_hi = limits.input_bounds()
    durations, states, controls, phases = [], [], [], []
    for j in range(traj.n_phases):
        cuts = [
            -1.0,
            *switch_points(traj.controls[j][:, 0], tau, limits.thrust_min_n, limits.thrust_max_n),
            1.0,
        ]
        for a, b in zip(cuts, cuts[1:]):
            query = a + 0.5 * (b - a) * (new_tau + 1.0)
            states.append(interpolate(tau, traj.states[j], query, weights=bary))
            controls.append(np.clip(interpolate(tau, traj.controls[j], query, weights=bary), u_lo, u_hi))
            durations.append(0.5 * (b - a) * traj.durations_s[j])
            phases.append(int(phase_of[j]))
    if len(durations) == traj.n_phases:
        return None
    refined = Trajectory(traj.t0_s, np.array(durations), np.stack(states), np.stack(controls))
    return refined, np.array(phases, int)


def waypoint_errors(traj: Trajectory, mission: Mission) -> np.ndarray:
    """Return ||p(t_k) - wp_k|| at the end of each interior phase, shape (K-1,) [m]."""
    ends = traj.states[:-1, -1, 0:3]
    return np.linalg.norm(ends - mission.waypoints_m.reshape(-1, 3), axis=1)


def final_state_error(traj: Trajectory, mission: Mission) -> float:
    """Return max_i |x_i(t_f) - x_f,i| over the 12 states."""
    return float(np.max(np.abs(traj.states[-1, -1] - mission.final_state())))


def relative_spread(values: np.ndarray) -> np.ndarray:
    """Return (max - min) / max(|mean|, 1) along the last axis (per phase for (K, N+1))."""
    values = np.asarray(values, float)
    scale = np.maximum(np.abs(np.mean(values, axis=-1)), 1.0)
    return (np.max(values, axis=-1) - np.min(values, axis=-1)) / scale


def integrate_phase(
    traj: Trajectory,
    phase: int,
    vehicle: VehicleParams,
    rtol: float = OPEN_LOOP_RTOL,
    atol: float = OPEN_LOOP_ATOL,
    dense_output: bool = False,
    saturate: Limits | None = None,
) -> Any:
    """Integrate the model over one phase from its first node under its interpolated control.

    Parameters
    ----------
    traj : Trajectory
    phase : int
        Phase index k.
    vehicle : VehicleParams
    rtol, atol : float
        Tolerances of scipy's DOP853.
    dense_output : bool
        Ask solve_ivp for a continuous solution.
    saturate : Limits, optional
        Clip the interpolated control to these input bounds, as the actuators would
        (between nodes the polynomial of a bang-bang thrust overshoots its bounds).

    Returns
    -------
    scipy.integrate OdeResult
        ``y[:, -1]`` is the state at the end of the phase. The step is capped at half
        the smallest node spacing so no feature of u*(t) between nodes is stepped over.
    """
    t_start, t_end = traj.knot_times_s[phase], traj.knot_times_s[phase + 1]
    duration = t_end - t_start
    tau = traj.tau
    bary = barycentric_weights(tau)
    controls = traj.controls[phase]

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        tau_q = np.clip(2.0 * (t - t_start) / duration - 1.0, -1.0, 1.0)
        u = interpolate(tau, controls, tau_q, weights=bary)
        return dynamics_numpy(x, u if saturate is None else saturate.clip_input(u), vehicle)

    max_step = 0.5 * duration * float(np.min(np.diff(tau))) / OPEN_LOOP_STEPS_PER_SPACING
    return solve_ivp(
        rhs,
        (t_start, t_end),
        traj.states[phase, 0],
        method="DOP853",
        rtol=rtol,
        atol=atol,
        max_step=max_step,
        dense_output=dense_output,
    )


def phase_open_loop_errors(
    traj: Trajectory, vehicle: VehicleParams, saturate: Limits | None = None
) -> np.ndarray:
    """Return ||p_model(t_k+1) - p_node(t_k+1)|| per phase, shape (K,) [m].

    Each phase starts from its own first node state, so the numbers measure how far
    each polynomial is from a trajectory of the model, not the open-loop drift of the
    whole mission.
    """
    errors = np.empty(traj.n_phases)
    for k in range(traj.n_phases):
        res = integrate_phase(traj, k, vehicle, saturate=saturate)
        errors[k] = np.linalg.norm(res.y[0:3, -1] - traj.states[k, -1, 0:3]) if res.success else np.nan
    return errors


def input_bound_overshoot(traj: Trajectory, limits: Limits, per_phase: int = 200) -> np.ndarray:
    """Return how far u*(t) leaves its bounds between the nodes, per input, shape (4,) [N, N m].

    The bounds hold at the nodes only; a polynomial through a bang-bang thrust rings
    past them in between. Zero means the interpolated control stays inside everywhere.
    """
    _, _, us = traj.sample(per_phase)
    lower, upper = limits.input_bounds()
    return np.maximum(np.max(np.maximum(us - upper, lower - us), axis=0), 0.0)


def check_mission(mission: Mission, initial_position_m: np.ndarray | None = None) -> None:
    """Raise ValueError unless the mission's points are finite and no two consecutive coincide."""
    wps = np.asarray(mission.waypoints_m, float)
    final = np.asarray(mission.final_position_m, float)
    if wps.ndim != 2 or wps.shape[1] != 3 or wps.shape[0] < 1:
        raise ValueError("the mission needs at least one waypoint (x,y,z)")
    if wps.shape[0] > MAX_WAYPOINTS:
        raise ValueError(f"at most {MAX_WAYPOINTS} waypoints, got {wps.shape[0]}")
    if final.shape != (3,):
        raise ValueError("the final point must be x,y,z")
    if not (np.all(np.isfinite(wps)) and np.all(np.isfinite(final)) and np.isfinite(mission.final_yaw_rad)):
        raise ValueError("mission coordinates must be finite")
    start = np.zeros(3) if initial_position_m is None else np.asarray(initial_position_m, float)
    chain = np.vstack([start, wps, final])
    names = ["the start"] + [f"waypoint {i + 1}" for i in range(wps.shape[0])] + ["the final point"]
    gaps = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    for i, gap in enumerate(gaps):
        if gap < DUPLICATE_DISTANCE_M:
            raise ValueError(f"{names[i + 1]} coincides with {names[i]} at {_point_text(chain[i])}")


def _check_nodes(nodes: int, name: str) -> None:
    if isinstance(nodes, bool) or not isinstance(nodes, (int, np.integer)):
        raise ValueError(f"{name} N must be an integer, got {nodes!r}")
    lo, hi = NODES_RANGE
    if not lo <= nodes <= hi:
        raise ValueError(f"{name} N must be in [{lo}, {hi}], got {nodes}")


def _check_inputs(mission: Mission, nodes: int, gamma: float, reg: float, x0: np.ndarray) -> None:
    _check_nodes(nodes, "nodes per phase")
    if not np.isfinite(gamma) or gamma < 0:
        raise ValueError(f"gamma must be finite and >= 0, got {gamma}")
    if not np.isfinite(reg) or reg < 0:
        raise ValueError(f"torque regularization must be finite and >= 0, got {reg}")
    if not np.all(np.isfinite(x0)):
        raise ValueError("the initial state must be finite")
    check_mission(mission, x0[0:3])


def _verify(
    ocp: WaypointOcp,
    sol: OcpSolution,
    cfg: Config,
    mission: Mission,
    x0: np.ndarray,
    nodes: int,
    gamma: float,
    reg: float,
    build_time_s: float,
    phase_of: np.ndarray,
    tilt_arc_tol_rad: float = TILT_ARC_TOL_RAD,
) -> PlanResult:
    traj = sol.trajectory
    n_phases = int(phase_of[-1]) + 1
    knotted = phase_of.size != n_phases
    if traj is None or sol.lam_g is None:
        wp_err, final_err, ham = np.full(n_phases - 1, np.nan), np.nan, np.zeros((0, 0))
        lam, ham_raw, ham_wmean = np.zeros((0, 0, NX)), np.zeros((0, 0)), np.full(n_phases, np.nan)
        interval_means = np.full(phase_of.size, np.nan)
        switching = []
        comparison = {}
        tilt_fit = {}
        spread = ol_err = ol_sat = np.full(n_phases, np.nan)
        overshoot = np.full(4, np.nan)
    else:
        last = _last_intervals(phase_of)
        wp_err = np.linalg.norm(traj.states[last[:-1], -1, 0:3] - mission.waypoints_m.reshape(-1, 3), axis=1)
        final_err = final_state_error(traj, mission)
        phases = phase_kkt(ocp, sol, gamma, tilt_arc_tol_rad)
        knots = knot_continuity(phase_of)
        fit = cst.fit_costates(phases, knot_continuous=knots)
        lam = np.stack(fit.costates)
        tilt_fit = {**tilt_bound_multiplier(phases, fit), "tolerance_rad": float(tilt_arc_tol_rad)}
        ham = np.stack([cst.hamiltonian(p, lam_k) for p, lam_k in zip(phases, lam)])
        ham_raw = np.stack([cst.hamiltonian(p, cst.raw_costates(p)) for p in phases])
        interval_means = np.array([cst.weighted_mean(p, h) for p, h in zip(phases, ham_raw)])
        switching = switching_check(ocp, phases, lam, phase_of)
        ham_wmean = np.array(
            [
                np.average(interval_means[phase_of == k], weights=traj.durations_s[phase_of == k])
                for k in range(n_phases)
            ]
        )
        comparison = hamiltonian_comparison(phases, lam, phase_of)
        spread = np.array([relative_spread(h) for h in _group(ham[:, 1:-1], phase_of)])
        ol_err = _phase_max(phase_open_loop_errors(traj, cfg.vehicle), phase_of)
        ol_sat = _phase_max(phase_open_loop_errors(traj, cfg.vehicle, saturate=cfg.limits), phase_of)
        overshoot = input_bound_overshoot(traj, cfg.limits)
    return PlanResult(
        status=sol.status,
        solver_status=sol.solver_status,
        solution=sol,
        mission=mission,
        initial_state=x0,
        nodes_per_phase=nodes,
        gamma=gamma,
        torque_regularization=reg,
        build_time_s=build_time_s,
        waypoint_errors_m=wp_err,
        final_state_error=final_err,
        hamiltonian=ham,
        hamiltonian_rel_spread=spread,
        phase_open_loop_errors_m=ol_err,
        phase_open_loop_errors_saturated_m=ol_sat,
        input_bound_overshoot=overshoot,
        costates=lam,
        hamiltonian_raw=ham_raw,
        hamiltonian_weighted_mean=ham_wmean,
        hamiltonian_comparison=comparison,
        thrust_bounds_n=(cfg.limits.thrust_min_n, cfg.limits.thrust_max_n),
        interval_phase=phase_of if knotted else None,
        hamiltonian_weighted_mean_intervals=interval_means,
        duration_at_bound=duration_at_bound(ocp, traj),
        switching_check=switching,
        tilt_bound_multiplier=tilt_fit,
    )


def duration_at_bound(ocp: WaypointOcp, traj: Trajectory | None) -> np.ndarray:
    """Return, per interval, -1 / +1 where its duration is on its lower / upper bound, else 0."""
    if traj is None:
        return np.zeros(0, int)
    lo, hi = ocp.settings.duration_min_s, ocp.settings.duration_max_s
    t = np.asarray(traj.durations_s, float)
    return np.where(
        t <= lo * (1 + DURATION_BOUND_RTOL), -1, np.where(t >= hi * (1 - DURATION_BOUND_RTOL), 1, 0)
    )


def tilt_bound_multiplier(phases: list[cst.PhaseKkt], fit: cst.CostateFit) -> dict[str, Any]:
    """Return how the fit re-estimated the tilt bound's multiplier density on the constrained arcs.

    ``entries``: the (node, angle) pairs re-estimated; ``largest``: the largest |density|
    there; ``alternation`` and ``kkt_alternation``: per interval, ``density_alternation``
    of the re-estimated density and of the KKT's (None: no three consecutive interior
    nodes on the bound). ``_verify`` adds ``tolerance_rad``.
    """
    largest = 0.0
    alternation, kkt_alternation = [], []
    for p, density in zip(phases, fit.bound_density):
        side = np.zeros((p.degree + 1, p.nx), int) if p.bound_side is None else np.asarray(p.bound_side)
        if np.any(side != 0):
            largest = max(largest, float(np.max(np.abs(density[side != 0]))))
        kkt = 2.0 * p.state_bound_mult / (p.duration_s * p.weights[:, None])
        alternation.append(density_alternation(density, side))
        kkt_alternation.append(density_alternation(kkt, side))
    return {
        "entries": int(fit.reestimated),
        "note": fit.note,
        "largest": largest,
        "alternation": alternation,
        "kkt_alternation": kkt_alternation,
    }


def density_alternation(density: np.ndarray, side: np.ndarray) -> float | None:
    """Return max |d_i - (d_i-1 + d_i+1) / 2| over three consecutive interior nodes on a bound.

    The node-to-node mode that PSOPT's 1/4-1/2-1/4 average removes. ``density``, ``side``:
    (N+1, nx) as in ``CostateFit.bound_density`` and ``PhaseKkt.bound_side``. None when no
    three consecutive interior nodes are on a bound.
    """
    on = np.asarray(side) != 0
    triple = on[1:-3] & on[2:-2] & on[3:-1]  # nodes 1..N-1 only, centred on 2..N-2
    if not np.any(triple):
        return None
    dev = np.abs(density[2:-2] - 0.5 * (density[1:-3] + density[3:-1]))
    return float(np.max(dev[triple]))


def switching_check(
    ocp: WaypointOcp, phases: list[cst.PhaseKkt], costates: np.ndarray, phase_of: np.ndarray
) -> list[dict[str, Any]]:
    """Return, per interval whose thrust is held at a bound, the minimum principle's sign check.

    The switching function S = dH/dFz (``costates.switching_function``, fitted costates)
    must be <= 0 where the thrust is held at its maximum and >= 0 at its minimum;
    ``max_violation`` is the largest amount by which it has the wrong sign (0: the held
    bound is what the minimum principle picks at every node), ``max_abs`` its size.
    """
    held = getattr(ocp, "thrust_n", None)
    if held is None:
        return []
    upper = ocp.limits.thrust_max_n
    out = []
    for k, (p, lam) in enumerate(zip(phases, costates)):
        if not np.isfinite(held[k]):
            continue
        sw = cst.switching_function(p, lam)
        at_upper = bool(held[k] >= upper)
        wrong = np.max(sw) if at_upper else -np.min(sw)
        out.append(
            {
                "interval": k,
                "phase": int(phase_of[k]),
                "thrust": "max" if at_upper else "min",
                "duration_s": float(p.duration_s),
                "max_abs": float(np.max(np.abs(sw))),
                "max_violation": float(max(wrong, 0.0)),
                "interior_max_abs_h": float(np.max(np.abs(cst.hamiltonian(p, lam)[1:-1]))),
                "on_tilt_bound": bool(p.bound_side is not None and np.any(p.bound_side)),
            }
        )
    return out


def knot_continuity(phase_of: np.ndarray) -> list[tuple[int, ...]]:
    """Return, per interior knot of a mesh, the states whose costate is continuous there.

    At a waypoint the position is pinned and its costate may jump; at a switch knot no
    state is pinned, so all twelve are continuous.
    """
    return [
        KNOT_CONTINUOUS_STATES if phase_of[k] != phase_of[k - 1] else tuple(range(NX))
        for k in range(1, phase_of.size)
    ]


def _last_intervals(phase_of: np.ndarray) -> np.ndarray:
    """Return the index of the last interval of every mission phase."""
    return np.array([int(np.nonzero(phase_of == k)[0][-1]) for k in range(int(phase_of[-1]) + 1)])


def _group(values: np.ndarray, phase_of: np.ndarray) -> list[np.ndarray]:
    """Return, per mission phase, the node values of its intervals concatenated (rows: intervals)."""
    return [np.concatenate(list(values[phase_of == k])) for k in range(int(phase_of[-1]) + 1)]


def _phase_max(values: np.ndarray, phase_of: np.ndarray) -> np.ndarray:
    """Return the largest of the per-interval values in each mission phase."""
    return np.array([np.max(values[phase_of == k]) for k in range(int(phase_of[-1]) + 1)])


def hamiltonian_comparison(
    phases: list[cst.PhaseKkt], fitted: np.ndarray, phase_of: np.ndarray | None = None
) -> dict[str, dict[str, list[float | None]]]:
    """Return, per costate estimator, H's spread over the interior nodes, over all nodes and max |H| inside.

    Estimators: ``raw`` (-nu/w), ``raw_smoothed`` (PSOPT's 1/4-1/2-1/4 average of it),
    ``fitted`` (the one reported), ``fitted_smoothed``, ``fitted_kkt_bounds`` (the fit with
    the KKT's tilt-bound multipliers kept, not re-estimated), and the fit with the end-node
    equations weighted 10 times less or more against the stationarity rows
    (``fitted_end_weight_0.1``, ``fitted_end_weight_10``). ``phase_of`` gives the mission
    phase of each interval (None: one interval per phase); the figures are per phase.
    """
    phase_of = np.arange(len(phases)) if phase_of is None else np.asarray(phase_of, int)
    knots = knot_continuity(phase_of)
    raw = [cst.raw_costates(p) for p in phases]
    families = {
        "raw": raw,
        "raw_smoothed": [cst.smoothed_costates(lam) for lam in raw],
        "fitted": list(fitted),
        "fitted_smoothed": [cst.smoothed_costates(lam) for lam in fitted],
        "fitted_kkt_bounds": cst.fitted_costates(phases, knot_continuous=knots, reestimate_bounds=False),
    }
    for factor in (0.1, 10.0):
        families[f"fitted_end_weight_{factor:g}"] = cst.fitted_costates(
            phases, knot_continuous=knots, end_weight=factor * cst.END_EQUATION_WEIGHT
        )
    out: dict[str, dict[str, list[float | None]]] = {}
    for name, lams in families.items():
        ham = np.stack([cst.hamiltonian(p, lam) for p, lam in zip(phases, lams)])
        inside = _group(ham[:, 1:-1], phase_of)  # the interior nodes of every interval
        out[name] = {
            "interior_rel_spread": _floats([relative_spread(h) for h in inside]),
            "all_nodes_rel_spread": _floats([relative_spread(h) for h in _group(ham, phase_of)]),
            "interior_max_abs": _floats([np.max(np.abs(h)) for h in inside]),
            "knot_jump_max": knot_jumps(lams, phase_of, knots),
        }
    return out


def knot_jumps(
    costates: Sequence[np.ndarray], phase_of: np.ndarray, knots: Sequence[Sequence[int]]
) -> list[float | None]:
    """Return, per mission phase, the largest jump of a costate that is continuous at a knot.

    The knots counted for a phase are those at the end of its intervals (its switch knots
    and the waypoint knot that ends it; the final phase ends at no knot). ``knots``: per
    interior knot, the states continuous there (``knot_continuity``). The fit imposes that
    continuity in the least-squares sense only, so this is a check of the fit. None for a
    phase with no knot.
    """
    out: list[float | None] = []
    for phase in range(int(phase_of[-1]) + 1):
        jumps = [
            float(np.max(np.abs(costates[k + 1][0, list(c)] - costates[k][-1, list(c)])))
            for k, c in enumerate(knots)
            if phase_of[k] == phase and len(c)
        ]
        out.append(max(jumps) if jumps else None)
    return out


def phase_kkt(
    ocp: WaypointOcp, sol: OcpSolution, gamma: float, tilt_arc_tol_rad: float = TILT_ARC_TOL_RAD
) -> list[cst.PhaseKkt]:
    """Return the per-phase primal values and multipliers of a solved ``WaypointOcp``.

    ``bound_side`` marks the nodes within ``tilt_arc_tol_rad`` of the tilt bound.

    The running cost is the one the NLP minimised: 1 + gamma sqrt(||u||^2 + eps^2)
    plus the torque regularisation R ||tau / tau_max||^2.
    """
    traj = sol.trajectory
    if traj is None or sol.lam_g is None or sol.lam_x is None:
        raise ValueError("the solution has no trajectory or multipliers")
    k_ph = ocp.settings.n_phases
    nodes = list(ocp.phase_nodes)
    if any(n != nodes[0] for n in nodes):
        raise ValueError("phase_kkt needs the same N in every phase")
    lam_x = np.asarray(sol.lam_x, float)
    n_x = NX * ocp.n_state_cols
    mu_states = lam_x[k_ph : k_ph + n_x].reshape(ocp.n_state_cols, NX)
    mu_inputs = lam_x[k_ph + n_x :].reshape(-1, NU)
    lim = ocp.limits
    tau_scale = np.array([lim.torque_xy_max_nm, lim.torque_xy_max_nm, lim.torque_z_max_nm])
    reg = ocp.settings.torque_regularization
    f = dynamics_casadi(ocp.vehicle)
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    jac = ca.Function("f_jacobians", [x, u], [ca.jacobian(f(x, u), x), ca.jacobian(f(x, u), u)])
    out: list[cst.PhaseKkt] = []
    row = x_col = u_col = 0
    held_thrust = getattr(
        ocp, "thrust_n", None
    )  # a _KnottedOcp: the thrust held on each interval (nan: free)
    for k, n in enumerate(nodes):
        xs, us = traj.states[k], traj.controls[k]
        jx = np.stack([np.asarray(jac(xs[i], us[i])[0]) for i in range(n + 1)])
        ju = np.stack([np.asarray(jac(xs[i], us[i])[1]) for i in range(n + 1)])
        norm = np.sqrt(np.sum(us**2, axis=1) + NORM_SMOOTHING**2)
        running = running_cost(us.T, gamma, reg, lim)
        grad_u = gamma * us / norm[:, None]
        grad_u[:, 1:4] += 2.0 * reg * us[:, 1:4] / tau_scale**2
        out.append(
            cst.PhaseKkt(
                duration_s=float(traj.durations_s[k]),
                states=xs,
                controls=us,
                collocation_mult=np.asarray(sol.lam_g[row : row + (n + 1) * NX]).reshape(n + 1, NX),
                state_bound_mult=mu_states[x_col : x_col + n + 1],
                input_bound_mult=mu_inputs[u_col : u_col + n + 1],
                rhs=dynamics_numpy(xs.T, us.T, ocp.vehicle).T,
                jac_x=jx,
                jac_u=ju,
                running=running,
                running_grad_u=grad_u,
                held_inputs=(0,) if held_thrust is not None and np.isfinite(held_thrust[k]) else (),
                bound_side=tilt_bound_side(xs, lim.tilt_max_rad, tilt_arc_tol_rad),
            )
        )
        row += (n + 1) * NX
        x_col += n
        u_col += n + 1
    return out


def tilt_bound_side(states: np.ndarray, tilt_max_rad: float, tol_rad: float = TILT_ARC_TOL_RAD) -> np.ndarray:
    """Return +1 / -1 where phi or theta lies within ``tol_rad`` of +/- ``tilt_max_rad``, else 0.

    Parameters
    ----------
    states : (N+1, 12) the states at the nodes of one interval.
    tilt_max_rad : the bound on |phi| and |theta| [rad].
    tol_rad : how close to the bound a node counts as on the constrained arc [rad].

    Returns
    -------
    (N+1, 12) int array
        ``PhaseKkt.bound_side``: where the costate fit re-estimates the bound multiplier.
    """
    side = np.zeros(states.shape, int)
    tilt = states[:, 6:8]
    upper, lower = tilt >= tilt_max_rad - tol_rad, tilt <= -tilt_max_rad + tol_rad
    side[:, 6:8] = np.where(upper, 1, np.where(lower, -1, 0))
    return side


class _IterationMonitor(IterationCallback):
    """CasADi iteration callback forwarding (iteration, objective, infeasibility)."""

    def __init__(self, n_phases: int, nodes: int) -> None:
        n_state_cols = n_phases * nodes + 1
        self._nx = n_phases + NX * n_state_cols + NU * n_phases * (nodes + 1)
        self._ng = n_phases * (nodes + 1) * NX
        self.count = 0
        self.listener: PlanProgress | None = None
        super().__init__("vhmpc_plan_progress", self._nx, self._ng, 1)

    def eval(self, arg: list[Any]) -> list[Any]:
        listener = self.listener
        if listener is not None:
            names = [ca.nlpsol_out(i) for i in range(ca.nlpsol_n_out())]
            values = dict(zip(names, arg))
            infeasibility = float(np.max(np.abs(np.asarray(values["g"])))) if self._ng else 0.0
            listener.step(self.count, objective=float(values["f"]), infeasibility=infeasibility)
        self.count += 1
        return [0]


def _stage(progress: PlanProgress | None, name: str) -> None:
    if progress is not None:
        progress.stage(name)


def _floats(values: np.ndarray) -> list[float | None]:
    return [finite_or_none(v) for v in np.asarray(values, float).ravel()]


def _point_text(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:g}" for v in p) + ")"
