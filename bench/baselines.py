"""The baselines of the benchmark: the same OCP written the plain ways.

- ``naive``: the thesis' multi-phase LGL problem (same N, cost, bounds, pinned
  waypoints) through ``casadi.Opti`` (an MX graph) and IPOPT with its default
  options, rebuilt and cold-started from a straight-line guess every cycle.
- ``rockit``: rockit-meco, the mission as free-time stages, each in rockit's
  recommended ``MultipleShooting(N=15, M=1, intg="rk")``, IPOPT with rockit's
  defaults (``expand=True``), warm-started from its own previous solution
  (``set_initial`` of every state, control and stage duration, rockit's documented
  way) while the stage count stays the same; a new stage count starts cold.

Both are solver backends (``vhmpc_ros.core.backends``) of ``VhMpc``, so the mission bookkeeping, passage
detection, commands (with the same tracking feedback) and fallbacks are the
product's; only the optimisation differs.
"""

from __future__ import annotations

import dataclasses
import time

import casadi as ca
import numpy as np

from vhmpc_ros.core.backends import SolverBackend, make_backend, register_backend
from vhmpc_ros.core.controller import VhMpc
from vhmpc_ros.core.lgl import lgl_diff_matrix, lgl_nodes, lgl_weights
from vhmpc_ros.core.model import dynamics_casadi
from vhmpc_ros.core.ocp import (
    OcpSettings,
    OcpSolution,
    SolveStatus,
    running_cost,
    status_from_ipopt,
    straight_line_guess,
)
from vhmpc_ros.core.params import NU, NX, Config, Limits, VehicleParams
from vhmpc_ros.core.trajectory import Trajectory

ROCKIT_INTERVALS = 15  # control intervals per stage


def _status(stats: dict) -> tuple[SolveStatus, str]:
    name = str(stats.get("return_status", "unknown"))
    return status_from_ipopt(name), name


class NaiveOcp:
    """The product's OCP in casadi.Opti, built from scratch and cold-started at every solve."""

    def __init__(self, vehicle: VehicleParams, limits: Limits, settings: OcpSettings) -> None:
        self.vehicle, self.limits, self.settings = vehicle, limits, settings

    def solve(
        self,
        x0: np.ndarray,
        interior_targets: np.ndarray,
        final_state: np.ndarray,
        gamma: float,
        guess: Trajectory | None = None,
        multipliers: tuple | None = None,
        t0_s: float = 0.0,
    ) -> OcpSolution:
        """Build the Opti problem, solve it cold; the guess and multipliers are ignored."""
        start = time.perf_counter()
        s, lim = self.settings, self.limits
        n, k_ph = s.nodes_per_phase, s.n_phases
        d, w = lgl_diff_matrix(n), lgl_weights(n)
        f = dynamics_casadi(self.vehicle)
        u_lo, u_hi = lim.input_bounds()
        opti = ca.Opti()
        durations = opti.variable(k_ph)
        xs = [opti.variable(NX, n + 1) for _ in range(k_ph)]
        us = [opti.variable(NU, n + 1) for _ in range(k_ph)]
        cost = 0
        for k in range(k_ph):
            for i in range(n + 1):
                dx = sum(d[i, j] * xs[k][:, j] for j in range(n + 1))
                opti.subject_to(dx == 0.5 * durations[k] * f(xs[k][:, i], us[k][:, i]))
                running = running_cost(us[k][:, i], gamma, s.torque_regularization, lim)
                cost += 0.5 * durations[k] * w[i] * running
                opti.subject_to(opti.bounded(u_lo, us[k][:, i], u_hi))
                if k > 0 or i > 0:  # the measured initial state is pinned, as in the product
                    opti.subject_to(opti.bounded(-lim.tilt_max_rad, xs[k][6:8, i], lim.tilt_max_rad))
            opti.subject_to(opti.bounded(s.duration_min_s, durations[k], s.duration_max_s))
            if k > 0:
                opti.subject_to(xs[k][:, 0] == xs[k - 1][:, -1])
                opti.subject_to(xs[k - 1][0:3, -1] == interior_targets[k - 1])
        opti.subject_to(xs[0][:, 0] == x0)
        if s.terminal == "rest":
            opti.subject_to(xs[-1][:, -1] == final_state)
        else:
            opti.subject_to(xs[-1][0:3, -1] == final_state[0:3])
        opti.minimize(cost)
        sigma = 0.5 * (lgl_nodes(n) + 1.0)
        t_guess, x_guess, u_guess = straight_line_guess(
            x0, interior_targets, final_state, self.vehicle, [sigma] * k_ph, s.duration_max_s
        )
        opti.set_initial(durations, t_guess)
        for k in range(k_ph):
            opti.set_initial(xs[k], x_guess[k].T)
            opti.set_initial(us[k], u_guess[k].T)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        try:
            sol = opti.solve()
            value = sol.value
        except RuntimeError:
            value = opti.debug.value
        stats = opti.stats()
        status, name = _status(stats)
        traj = Trajectory(
            t0_s,
            np.atleast_1d(value(durations)).astype(float),
            np.stack([np.asarray(value(xk)).reshape(NX, n + 1).T for xk in xs]),
            np.stack([np.asarray(value(uk)).reshape(NU, n + 1).T for uk in us]),
        )
        if not np.all(np.isfinite(traj.states)) or not np.all(np.isfinite(traj.controls)):
            status = SolveStatus.FAILED
        return OcpSolution(
            status,
            name,
            traj,
            float(value(cost)),
            int(stats.get("iter_count", 0)),
            time.perf_counter() - start,
        )


@dataclasses.dataclass(frozen=True)
class GridPlan(Trajectory):
    """A plan on a multiple-shooting grid: states linear between grid points, controls held.

    The Trajectory fields hold the same plan sampled at LGL nodes (for its cost and
    bookkeeping); ``state_at`` and ``control_at`` use the grid itself.
    """

    grid_times_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    grid_states: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, NX)))
    grid_controls: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, NU)))

    def state_at(self, t_s: float) -> np.ndarray:
        """Return the state interpolated linearly on the grid."""
        t = self.grid_times_s
        return np.array([np.interp(t_s, t, self.grid_states[:, i]) for i in range(NX)])

    def control_at(self, t_s: float) -> np.ndarray:
        """Return the control held on the grid interval containing t."""
        i = int(np.searchsorted(self.grid_times_s, t_s, side="right") - 1)
        return self.grid_controls[min(max(i, 0), self.grid_controls.shape[0] - 1)].copy()


class RockitOcp:
    """One rockit multi-stage free-time problem, built once and re-solved warm."""

    def __init__(
        self, vehicle: VehicleParams, limits: Limits, settings: OcpSettings, gamma: float, n_lgl: int
    ) -> None:
        import rockit

        self.vehicle, self.limits, self.settings, self.n_lgl = vehicle, limits, settings, n_lgl
        s = settings
        f = dynamics_casadi(vehicle)
        u_lo, u_hi = limits.input_bounds()
        ocp = rockit.Ocp()
        self.p_x0 = ocp.parameter(NX)
        self.p_targets = [ocp.parameter(3) for _ in range(s.n_phases - 1)]
        self.p_final = ocp.parameter(NX)
        self.stages, self.x, self.u = [], [], []
        t0_guess = 0.0
        for k in range(s.n_phases):
            t0 = 0 if k == 0 else rockit.FreeTime(t0_guess)
            stage = ocp.stage(t0=t0, T=rockit.FreeTime(2.0))
            t0_guess += 2.0
            x = stage.state(NX)
            u = stage.control(NU)
            stage.set_der(x, f(x, u))
            stage.subject_to(u_lo <= (u <= u_hi))
            tilt = -limits.tilt_max_rad <= (x[6:8] <= limits.tilt_max_rad)
            stage.subject_to(tilt, include_first=k > 0)  # the measured initial state is pinned
            stage.add_objective(stage.integral(running_cost(u, gamma, s.torque_regularization, limits)))
            stage.method(rockit.MultipleShooting(N=ROCKIT_INTERVALS, M=1, intg="rk"))
            ocp.subject_to(stage.T >= s.duration_min_s)
            ocp.subject_to(stage.T <= s.duration_max_s)
            if k == 0:
                ocp.subject_to(stage.at_t0(x) == self.p_x0)
            else:
                prev = self.stages[-1]
                ocp.subject_to(stage.t0 == prev.tf)
                ocp.subject_to(stage.at_t0(x) == prev.at_tf(self.x[-1]))
                ocp.subject_to(prev.at_tf(self.x[-1][0:3]) == self.p_targets[k - 1])
            self.stages.append(stage)
            self.x.append(x)
            self.u.append(u)
        if s.terminal == "rest":
            ocp.subject_to(self.stages[-1].at_tf(self.x[-1]) == self.p_final)
        else:
            ocp.subject_to(self.stages[-1].at_tf(self.x[-1][0:3]) == self.p_final[0:3])
        ocp.solver("ipopt", {"expand": True, "print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})
        self.ocp = ocp
        self._previous = None  # the last usable solution's samples (the warm start)
        self._set_cold_initial(np.zeros(NX), np.zeros((s.n_phases - 1, 3)), np.zeros(NX))
        self.ocp.set_value(self.p_x0, np.zeros(NX))
        for p in self.p_targets:
            self.ocp.set_value(p, np.zeros(3))
        self.ocp.set_value(self.p_final, np.zeros(NX))
        self.ocp._transcribe()  # once, outside the timed solves

    def _set_cold_initial(self, x0: np.ndarray, interior: np.ndarray, final: np.ndarray) -> None:
        grid = np.linspace(0.0, 1.0, ROCKIT_INTERVALS + 1)
        durations, xs, us = straight_line_guess(x0, interior, final, self.vehicle, [grid] * len(self.stages))
        for k, stage in enumerate(self.stages):
            stage.set_initial(self.x[k], xs[k].T)
            stage.set_initial(self.u[k], us[k][:-1].T)
            stage.set_initial(stage.T, durations[k])

    def solve(
        self,
        x0: np.ndarray,
        interior_targets: np.ndarray,
        final_state: np.ndarray,
        gamma: float,
        guess: Trajectory | None = None,
        multipliers: tuple | None = None,
        t0_s: float = 0.0,
    ) -> OcpSolution:
        """Set the parameters and initial guess, solve; never raises on a solver failure."""
        start = time.perf_counter()
        ocp = self.ocp
        interior_targets = np.asarray(interior_targets, float).reshape(-1, 3)
        ocp.set_value(self.p_x0, x0)
        for p, target in zip(self.p_targets, interior_targets):
            ocp.set_value(p, target)
        ocp.set_value(self.p_final, final_state)
        if self._previous is None:
            self._set_cold_initial(x0, interior_targets, final_state)
        else:
            for k, stage in enumerate(self.stages):
                xs, us, dur = self._previous[k]
                stage.set_initial(self.x[k], xs)
                stage.set_initial(self.u[k], us)
                stage.set_initial(stage.T, dur)
        try:
            sol = ocp.solve()
        except RuntimeError:
            sol = ocp.non_converged_solution
        stats = sol.stats
        status, name = _status(stats)
        try:
            plan, samples = self._plan(sol, t0_s)
        except (RuntimeError, ValueError):
            plan, samples, status = None, None, SolveStatus.FAILED
        self._previous = samples if status.usable else None
        return OcpSolution(
            status, name, plan, float("nan"), int(stats.get("iter_count", 0)), time.perf_counter() - start
        )

    def _plan(self, sol: object, t0_s: float) -> tuple[GridPlan, list]:
        """Return the solution as a GridPlan and the per-stage samples used to warm-start."""
        tau = 0.5 * (lgl_nodes(self.n_lgl) + 1.0)
        grid_t, grid_x, grid_u, samples = [], [], [], []
        durations, states, controls = [], [], []
        t_off = 0.0
        for k, stage in enumerate(self.stages):
            ssol = sol(stage)
            ts, xs = ssol.sample(self.x[k], grid="control")
            _, us = ssol.sample(self.u[k], grid="control")
            ts, xs, us = np.asarray(ts, float).ravel(), np.asarray(xs, float), np.asarray(us, float)
            dur = float(ssol.value(stage.T))
            if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us)) and np.isfinite(dur)):
                raise ValueError("non-finite solution")
            samples.append((xs.T, us[:-1].T, dur))
            rel = ts - ts[0]
            grid_t.append(t0_s + t_off + rel[:-1] if k < len(self.stages) - 1 else t0_s + t_off + rel)
            grid_x.append(xs[:-1] if k < len(self.stages) - 1 else xs)
            grid_u.append(us[:-1] if k < len(self.stages) - 1 else us)
            t_node = tau * dur
            states.append(np.array([np.interp(t_node, rel, xs[:, i]) for i in range(NX)]).T)
            idx = np.clip(np.searchsorted(rel, t_node, side="right") - 1, 0, len(rel) - 2)
            controls.append(us[idx])
            durations.append(dur)
            t_off += dur
        plan = GridPlan(
            t0_s,
            np.array(durations),
            np.stack(states),
            np.stack(controls),
            grid_times_s=np.concatenate(grid_t),
            grid_states=np.vstack(grid_x),
            grid_controls=np.vstack(grid_u),
        )
        return plan, samples


class NaiveBackend(SolverBackend):
    """Every solve is the naive Opti problem, built at solve time and cold-started."""

    name = "naive"
    uses_warm_start = False

    def build(self, cfg: Config, settings: OcpSettings) -> NaiveOcp:
        """Return the naive problem of this window with IPOPT's default options."""
        return NaiveOcp(cfg.vehicle, cfg.limits, _default_settings(settings))


class RockitBackend(SolverBackend):
    """rockit's problems, one per stage count and terminal, each warm-started from its own solves."""

    name = "rockit"
    uses_warm_start = False  # rockit warm-starts itself (set_initial)

    def __init__(self) -> None:
        self._built: dict[tuple[int, str], RockitOcp] = {}

    def build(self, cfg: Config, settings: OcpSettings) -> RockitOcp:
        """Return (transcribing once) the rockit problem of this window, cold and warm solves alike."""
        key = (settings.n_phases, settings.terminal)
        if key not in self._built:
            self._built[key] = RockitOcp(
                cfg.vehicle, cfg.limits, _default_settings(settings), cfg.mpc.gamma, cfg.mpc.nodes_per_phase
            )
        return self._built[key]


def _default_settings(settings: OcpSettings) -> OcpSettings:
    """Return the window's structure with the solver settings at their defaults (no tuning)."""
    return OcpSettings(
        n_phases=settings.n_phases,
        nodes_per_phase=settings.nodes_per_phase,
        terminal=settings.terminal,
        duration_min_s=settings.duration_min_s,
        duration_max_s=settings.duration_max_s,
        torque_regularization=settings.torque_regularization,
    )


register_backend("naive", NaiveBackend)
register_backend("rockit", RockitBackend)


def make_controller(method: str, cfg: Config) -> VhMpc:
    """Return the controller of a baseline method ('naive' or 'rockit')."""
    return VhMpc(cfg, backend=make_backend(method))
