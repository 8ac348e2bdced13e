"""Variable-horizon MPC through waypoints (thesis Chapter 4), with no ROS in it.

Every cycle (``cycle``) the remaining mission is re-solved from the measured
state with the phase durations free, warm-started from the previous plan shifted
to the new time and re-interpolated on fresh LGL grids. Between cycles
``command`` applies the plan's polynomial u*(t), optionally plus an LQR
correction toward x*(t). ``observe`` watches the continuous path for waypoint
passage (closest approach of each path segment within rho) and for the capture
of the final rest state, after which a regulator holds it.

The same class drives the in-process simulation, the benchmark and the ROS node.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import time

import numpy as np

from vhmpc_ros.core.backends import (
    MUMPS_OPTIONS,  # noqa: F401 - re-exported (planning, theory)
    OcpProblem,
    SolverBackend,
    make_backend,
)
from vhmpc_ros.core.feedback import TrackingFeedback
from vhmpc_ros.core.model import hover_input
from vhmpc_ros.core.ocp import OcpSettings, OcpSolution, SolveStatus, running_cost
from vhmpc_ros.core.params import NU, NX, Config, Limits, Mission
from vhmpc_ros.core.trajectory import Trajectory

# With mpc.lookahead_phases = 0, a mission with more targets left than this is solved
# in a sliding window of this many phases, ending at the window's last target with
# WINDOW_TERMINAL (docs/performance.md: how both were chosen).
WINDOW_PHASES = 6
WINDOW_TERMINAL = "position"

# The tilt bound holds at the LGL nodes only. A plan whose polynomial leaves it by more
# than this between the nodes, within its first TILT_JUDGED_CYCLES cycle periods, is
# re-solved with the node bound tightened by the excess, at most TILT_RESOLVES times a
# cycle. Measured (docs/faults.md): a mission replaced at 7 m/s mid-manoeuvre planned a
# pitch of 1.38 rad 0.3 s ahead between nodes at the 1.2 rad bound; re-gridded, that plan
# was no warm start (five re-solves failed), the vehicle flew it to 1.47 rad, and the
# tracking feedback near the Euler singularity rolled it over. The thesis mission's plans
# leave the box by at most 0.046 rad within 0.3 s.
TILT_EXCESS_TOL_RAD = 0.05
TILT_RESOLVES = 2
TILT_JUDGED_CYCLES = 3  # the part of a plan judged: this many cycle periods from its start
TILT_NODE_BOUND_MIN = 0.5  # the node bound is never tightened below this fraction of the limit
DELAY_TILT_FREE_S = 0.03  # a one-way link delay up to this leaves the node tilt bound as it is
# With a budget, a second solve in a cycle (the cold NLP's retry after a passage, a tilt
# re-solve) runs only in what is left of the cycle's (``VhMpc._deadline``), and not when
# less than this is left: about two iterations of a warm solve (docs/performance.md).
RESOLVE_MIN_S = 0.005

# Braking with no plan to fly: the hover LQR sees at most this velocity error. From the full
# error (a reference at rest) it pitched a vehicle at 10 m/s to 2.59 rad and one at 8 m/s,
# pitched 1.1 rad, to 2.87 rad: over the top. With the error capped at 2 m/s the same starts
# stay within their initial tilt (0.60 and 1.10 rad) and stop within 8 s (test/test_braking.py).
BRAKE_SPEED_ERROR_MPS = 2.0

# What a solve takes beyond IPOPT's own wall-time limit: the iteration running when
# the limit passes, building the guess and unpacking the plan (docs/performance.md).
BUDGET_MARGIN_S = 0.004


@dataclasses.dataclass(frozen=True)
class SolverProfile:
    """How the per-cycle NLPs are built and solved, beyond what cfg.mpc fixes.

    ``FAST_PROFILE`` is the product's default (docs/performance.md: each choice
    and its measured effect); ``REFERENCE_PROFILE`` is the full-accuracy method the
    benchmark compares it with: every phase at N nodes, solved to 1e-8, no budget.
    """

    nodes_later_phases: int | None = None  # N of phases 2..K (None: cfg.mpc.nodes_per_phase)
    tol: float = 1e-6  # IPOPT tol of warm-started solves
    acceptable_tol: float = 1e-5
    acceptable_iter: int = 5  # 1: stop at the first acceptable iterate
    acceptable_constr_viol_tol: float = 1e-2
    cold_tol: float = 1e-8  # the first solve of a mission (no previous plan)
    max_iter: int = 200
    cold_max_iter: int = 3000
    use_budget: bool = True  # wall-time limits: cfg.mpc.solve_budget_s warm, cold_budget_fraction cold
    early_stop_violation: float = 0.0  # >0: an iteration/time-limited iterate this feasible is used
    warm_after_failure: bool = False  # keep warm-starting from the plan still flown after a failure
    cold_options: tuple = ()  # IPOPT options of the cold start only
    # Wall-time limit of a cold solve as a fraction of cfg.mpc.cycle_period_s (0: none).
    cold_budget_fraction: float = 0.0
    # >0: when the plan in use is too old to fly on, an iteration/time-limited iterate
    # this feasible becomes the plan instead of a hover fallback and a cold restart.
    rescue_violation: float = 0.0
    # A solve stopped by a limit becomes the next one's warm start (the plan in use
    # stays in use): iterations carry on across cycles.
    carry_iterates: bool = False
    # Only a mission's first solve uses the cold NLP; with no seed later, the
    # budgeted NLP starts from straight lines and carries its iterate on.
    cold_first_only: bool = False
    cold_restart_cycles: int = 10  # ... unless this many cycles in a row had no plan to fly
    # Warm starts carry the deviation of the measured state along the first phase,
    # decaying as under the hover LQR, rather than only at node 0.
    smooth_guess: bool = False
    extra_options: tuple = ()  # further IPOPT options


# Each setting with its measured effect is in docs/performance.md.
FAST_PROFILE = SolverProfile(
    nodes_later_phases=5,  # later phases are re-solved at N as they become the first
    tol=1e-4,
    acceptable_tol=1e-3,
    acceptable_iter=1,  # every cycle re-solves: stop at the first acceptable iterate
    acceptable_constr_viol_tol=1e-3,
    cold_tol=1e-4,
    # From straight lines, with N = 5 on the later phases: 58 iterations, 39 with this.
    cold_options=(("ipopt.mu_strategy", "adaptive"),),
    max_iter=30,
    cold_max_iter=100,
    early_stop_violation=1e-2,
    warm_after_failure=True,
    # A cold solve (first of a mission, restart after a hover) stops at 80 ms; flying
    # a rougher iterate rather than hovering avoids most restarts (0.6: longer flights).
    cold_budget_fraction=0.8,
    rescue_violation=1.0,
    carry_iterates=True,
    cold_first_only=True,
    smooth_guess=True,
)
REFERENCE_PROFILE = SolverProfile(tol=1e-8, acceptable_tol=1e-8, max_iter=3000, use_budget=False)


class Phase(enum.Enum):
    """Where the controller is in a mission."""

    IDLE = "idle"  # no mission: hold hover where we are
    FLYING = "flying"
    CAPTURED = "captured"  # final rest state reached: regulator holds it


class CommandSource(enum.Enum):
    """What produced the last plan in use."""

    NONE = "none"
    SOLVED = "solved"
    PREVIOUS_PLAN = "previous_plan"  # solver failed; the last plan is young enough
    HOVER = "hover"  # no usable plan: brake and hover in place
    REGULATOR = "regulator"  # holding the captured final state


@dataclasses.dataclass(frozen=True)
class CycleReport:
    """The outcome of one MPC cycle."""

    time_s: float
    status: SolveStatus | None
    source: CommandSource
    solve_time_s: float
    iterations: int
    cost: float  # J* = integral (1 + gamma ||u||) dt of the new plan
    horizon_s: float  # T* = sum of the phase durations
    active_waypoint: int  # index into mission.targets()
    n_phases: int
    fallback: bool
    message: str = ""
    # A solve from straight lines with the cold budget: a mission's first (it runs as
    # the mission starts, before the vehicle leaves; the node runs it while the
    # previous controller still flies), or a restart after a long hover.
    cold: bool = False


@dataclasses.dataclass
class WaypointRecord:
    """Passage bookkeeping of one target (interior waypoint or final point)."""

    position_m: np.ndarray
    passed: bool = False
    time_s: float | None = None
    min_distance_m: float = float("inf")


def segment_closest_approach(p0: np.ndarray, p1: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """Return (distance [m], fraction in [0, 1]) of the closest point of segment p0-p1 to target."""
    d = p1 - p0
    dd = float(d @ d)
    s = 0.0 if dd <= 0 else float(np.clip((target - p0) @ d / dd, 0.0, 1.0))
    return float(np.linalg.norm(p0 + s * d - target)), s


@dataclasses.dataclass(frozen=True)
class Seed:
    """A warm start: a trajectory from target ``first_target`` on, with the multipliers of its NLP."""

    trajectory: Trajectory
    first_target: int
    multipliers: tuple[np.ndarray, np.ndarray]
    ocp: OcpProblem


def _continuable(sol: OcpSolution) -> bool:
    """Return True when a limit stopped a solve at a finite iterate worth carrying on from."""
    return (
        sol.status in (SolveStatus.ITERATION_LIMIT, SolveStatus.TIME_LIMIT)
        and sol.trajectory is not None
        and all(v is not None and bool(np.all(np.isfinite(v))) for v in (sol.primal, sol.lam_g, sol.lam_x))
    )


def _time_left(deadline_s: float | None) -> bool:
    """Return True when a second solve may start: no deadline, or RESOLVE_MIN_S left before it."""
    return deadline_s is None or deadline_s - time.perf_counter() >= RESOLVE_MIN_S


class VhMpc:
    """The variable-horizon (or, for comparison, fixed-horizon) MPC."""

    def __init__(
        self,
        cfg: Config,
        mission: Mission | None = None,
        *,
        profile: SolverProfile = FAST_PROFILE,
        backend: SolverBackend | None = None,
    ) -> None:
        """Set up for cfg; ``backend`` None: the one named by ``cfg.mpc.solver_backend``."""
        self.cfg = cfg
        self.mpc = cfg.mpc
        self._profile = profile
        self.backend = backend if backend is not None else make_backend(cfg.mpc.solver_backend)
        self.feedback = TrackingFeedback(cfg.vehicle, cfg.limits) if cfg.mpc.tracking_feedback else None
        self._hover_feedback = TrackingFeedback(cfg.vehicle, cfg.limits)
        self._solvers: dict[tuple[int, str, bool], OcpProblem] = {}
        self.window_phases = WINDOW_PHASES
        self.window_terminal = WINDOW_TERMINAL
        self.mission: Mission | None = None
        self.phase = Phase.IDLE
        self.plan: Trajectory | None = None
        self.plan_time_s = -np.inf
        self.source = CommandSource.NONE
        self.hold_state: np.ndarray | None = None
        self.records: list[WaypointRecord] = []
        self.active = 0
        self._last_obs: tuple[float, np.ndarray] | None = None
        # The warm start of the next solve: the last plan, or a later iterate that a
        # limit stopped (the next solve carries on from it while the plan is flown).
        self._seed: Seed | None = None
        self._plan_seed: Seed | None = None  # the plan in use as a seed
        self._started = False  # a solve of this mission has run
        self._hover_cycles = 0  # cycles in a row with no plan to fly
        self.fallbacks = 0
        self.solver_failures = 0
        self.tilt_resolves = 0  # re-solves with a tighter node tilt bound (TILT_EXCESS_TOL_RAD)
        self.link_delay_s = 0.0  # the link's one-way delay the node tilt bound allows for (set_link_delay)
        self.capture_time_s: float | None = None
        if mission is not None:
            self.set_mission(mission)

    @property
    def profile(self) -> SolverProfile:
        """Return how this controller's NLPs are built and solved (fixed at construction)."""
        return self._profile

    @property
    def problems(self) -> tuple[OcpProblem, ...]:
        """Return the NLPs built so far."""
        return tuple(self._solvers.values())

    # ---- mission
    def set_mission(self, mission: Mission) -> None:
        """Replace the mission; the next cycle replans from the current state."""
        self.mission = mission
        self.records = [WaypointRecord(np.asarray(p, float)) for p in mission.targets()]
        self.active = 0
        self.phase = Phase.FLYING
        self.plan = None
        self._seed = None
        self._plan_seed = None
        self._started = False
        self._hover_cycles = 0
        self.capture_time_s = None
        self.hold_state = None

    @property
    def n_targets(self) -> int:
        """Return the number of interior waypoints plus the final point."""
        return len(self.records)

    @property
    def active_target(self) -> np.ndarray | None:
        """Return the position the vehicle is heading to, if any."""
        if self.phase is not Phase.FLYING or self.active >= self.n_targets:
            return None
        return self.records[self.active].position_m

    @property
    def done(self) -> bool:
        """Return True once the final rest state has been captured."""
        return self.phase is Phase.CAPTURED

    # ---- solvers
    def _window(self) -> tuple[int, str]:
        return self._window_for(self.n_targets - self.active)

    def _window_for(self, remaining: int) -> tuple[int, str]:
        """Return the (phase count, terminal) window solved with this many targets left."""
        if self.mpc.horizon_mode == "fixed":
            # The conventional scheme: reach the active target at rest, x(t + T_p) = x_f.
            return 1, "rest"
        limit = self.mpc.lookahead_phases if self.mpc.lookahead_phases > 0 else self.window_phases
        k = min(limit, remaining)
        return k, "rest" if k == remaining else self.window_terminal

    def solver(self, n_phases: int, terminal: str, warm: bool = True) -> OcpProblem:
        """Return (building once) the NLP for this window."""
        key = (n_phases, terminal, warm)
        ocp = self._solvers.get(key)
        if ocp is None:
            prof = self.profile
            fixed = self.mpc.fixed_horizon_s if self.mpc.horizon_mode == "fixed" else None
            budget = None
            # mpc.solve_budget_s = 0 turns every wall-time limit off, cold solves' too, so
            # that results do not depend on machine load (tests, experiments, --budget-s 0).
            budgets_on = prof.use_budget and self.mpc.solve_budget_s > 0
            if budgets_on and warm:
                # The budget covers the whole solve: IPOPT stops at the first iteration
                # after its limit, then the plan is unpacked.
                budget = max(self.mpc.solve_budget_s - BUDGET_MARGIN_S, 0.25 * self.mpc.solve_budget_s)
            elif budgets_on and prof.cold_budget_fraction > 0:
                budget = prof.cold_budget_fraction * self.mpc.cycle_period_s
            later = prof.nodes_later_phases
            if later is not None:
                later = min(later, self.mpc.nodes_per_phase)
            settings = OcpSettings.from_mpc(
                self.mpc,
                n_phases,
                nodes_later_phases=later,
                terminal=terminal,
                fixed_duration_s=fixed,
                warm_start=warm,
                tol=prof.tol if warm else prof.cold_tol,
                acceptable_tol=prof.acceptable_tol,
                acceptable_iter=prof.acceptable_iter if warm else 5,
                acceptable_constr_viol_tol=prof.acceptable_constr_viol_tol if warm else 1e-2,
                max_iter=prof.max_iter if warm else prof.cold_max_iter,
                max_wall_time_s=budget,
                deadline_stop=budgets_on and self.backend.takes_deadline,
                extra_options=(() if warm else prof.cold_options) + prof.extra_options,
                next_target_box_m=self.mpc.next_target_box_m,
            )
            ocp = self.backend.build(self.cfg, settings)
            self._solvers[key] = ocp
        return ocp

    def reuse_solvers(self, other: VhMpc) -> bool:
        """Share other's built NLPs when they fit; return True if they did.

        An NLP depends on the vehicle, the limits, cfg.mpc and the solver profile,
        not on the mission (waypoints enter as bounds, gamma as a parameter), so a
        new mission with the same settings needs no new build.
        """
        mine = (self.cfg.vehicle, self.cfg.limits, self.mpc, self.profile, self.window_phases)
        theirs = (other.cfg.vehicle, other.cfg.limits, other.mpc, other.profile, other.window_phases)
        if theirs != mine or type(other.backend) is not type(self.backend):
            return False
        self.backend = other.backend
        self._solvers = other._solvers
        return True

    def windows(self) -> list[tuple[int, str]]:
        """Return the distinct (phase count, terminal) windows the rest of this mission solves.

        At most ``window_phases`` + 1 of them, however long the mission: the sliding
        window while more targets remain, then one per phase count at the end.
        """
        if self.mission is None:
            return []
        saved, out = self.active, []
        try:
            for a in range(self.active, self.n_targets):
                self.active = a
                window = self._window()
                if window not in out:
                    out.append(window)
        finally:
            self.active = saved
        return out

    def any_windows(self) -> list[tuple[int, str]]:
        """Return every (phase count, terminal) window a mission of any length can solve."""
        limit = self.mpc.lookahead_phases if self.mpc.lookahead_phases > 0 else self.window_phases
        return list(dict.fromkeys(self._window_for(remaining) for remaining in range(1, limit + 2)))

    def prepare_any(self) -> int:
        """Build, warm and cold, every NLP a mission of any length can need; return how many were new.

        Missions then build nothing (``reuse_solvers``), nor does a cold restart in
        flight (after a hold or an odometry gap), whatever window it happens in.
        """
        before = len(self._solvers)
        for k, terminal in self.any_windows():
            for warm in (True, False):
                self.solver(k, terminal, warm=warm)
        return len(self._solvers) - before

    def prepare(self) -> None:
        """Build every NLP this mission can need, so no build happens in flight.

        Cheap when the NLPs exist (``reuse_solvers``); on a long mission it builds a
        bounded set (``windows``), not one NLP per target.
        """
        windows = self.windows()
        for i, (k, terminal) in enumerate(windows):
            self.solver(k, terminal, warm=True)
            if i == 0:
                self.solver(k, terminal, warm=False)

    def _targets(self, n_phases: int, terminal: str) -> tuple[np.ndarray, np.ndarray]:
        pos = [r.position_m for r in self.records[self.active : self.active + n_phases]]
        interior = np.array(pos[:-1]).reshape(-1, 3)
        if terminal == "rest" and self.active + n_phases == self.n_targets:
            final = self.mission.final_state()
        else:
            final = np.zeros(NX)
            final[0:3] = pos[-1]
            final[8] = self.mission.final_yaw_rad
        return interior, final

    def _guess(self, t_s: float, ocp: OcpProblem, x0: np.ndarray) -> Trajectory | None:
        """Return the previous plan from the active target on, shifted to t and re-gridded."""
        if self._seed is None:
            return None
        plan = self._seed.trajectory
        j = 0 if self.mpc.horizon_mode == "fixed" else self.active - self._seed.first_target
        k_new = ocp.settings.n_phases
        if j < 0 or j >= plan.n_phases or plan.nodes_per_phase != ocp.settings.trajectory_nodes:
            return None
        if plan.n_phases - j < k_new:
            plan = self._extended_plan(ocp, plan, j, k_new)
        knots = plan.knot_times_s
        rest = Trajectory(knots[j], plan.durations_s[j:], plan.states[j:], plan.controls[j:])
        # A waypoint not yet reached when its knot time has passed keeps a short phase.
        t_eff = min(max(t_s, knots[j]), knots[j + 1] - 0.5 * self.mpc.cycle_period_s)
        shifted = rest.shifted(max(t_eff, knots[j]))
        durations = shifted.durations_s[:k_new].copy()
        if self.mpc.horizon_mode == "fixed":
            durations[:] = self.mpc.fixed_horizon_s
        else:
            durations = np.maximum(durations, max(self.mpc.phase_duration_min_s, 0.05))
        states = shifted.states[:k_new].copy()
        controls = shifted.controls[:k_new].copy()
        if self.profile.smooth_guess:
            # Pinning node 0 to x0 alone makes a jump that the LGL derivative turns into
            # defects of N^2/4 times the deviation; let it die out as the feedback would.
            times = 0.5 * durations[0] * (shifted.tau + 1.0)
            dx, du = self._hover_feedback.decay(states[0, 0], x0, times)
            states[0] += dx
            controls[0] += du
        states[0, 0] = x0
        return Trajectory(t_s, durations, states, controls)

    def _extended_plan(self, ocp: OcpProblem, plan: Trajectory, j: int, k_new: int) -> Trajectory:
        """Return the plan with straight-line phases appended up to the new window's targets.

        With a limited look-ahead the window slides on at each passage, so the new
        last phase has no counterpart in the previous plan.
        """
        interior, final = self._targets(k_new, ocp.settings.terminal)
        have = plan.n_phases - j
        # Phase k of the straight-line guess runs from target k-1 to target k.
        extra = ocp.initial_guess(plan.states[j, 0], interior, final)
        states = extra.states[have:].copy()
        states[0, 0] = plan.states[-1, -1]
        return Trajectory(
            plan.t0_s,
            np.concatenate([plan.durations_s, extra.durations_s[have:]]),
            np.concatenate([plan.states, states]),
            np.concatenate([plan.controls, extra.controls[have:]]),
        )

    def _warm_multipliers(self, ocp: OcpProblem) -> tuple[np.ndarray, np.ndarray] | None:
        """Return the seed's multipliers mapped onto this window's NLP."""
        seed = self._seed
        if seed is None:
            return None
        if seed.ocp is ocp:
            return seed.multipliers
        j = 0 if self.mpc.horizon_mode == "fixed" else self.active - seed.first_target
        if j < 0:
            return None
        return ocp.carry_multipliers(seed.ocp, *seed.multipliers, first_phase=j)

    # ---- one MPC cycle
    def set_link_delay(self, one_way_s: float) -> None:
        """Fly the next cycles for feedback this late [s] (the link's one-way delay; 0: none)."""
        self.link_delay_s = max(float(one_way_s), 0.0) if math.isfinite(one_way_s) else 0.0

    def tilt_limit_rad(self) -> float:
        """Return the node tilt bound for the link delay: shrunk by 2 rate (delay - DELAY_TILT_FREE_S).

        A correction through the link acts a round trip late; an attitude turning at
        ``mpc.delay_tilt_rate_radps`` meanwhile tilts by that much more than planned.
        """
        tilt_max = self.cfg.limits.tilt_max_rad
        late_s = max(self.link_delay_s - DELAY_TILT_FREE_S, 0.0)
        return max(tilt_max - 2.0 * self.mpc.delay_tilt_rate_radps * late_s, TILT_NODE_BOUND_MIN * tilt_max)

    def cycle(self, t_s: float, x: np.ndarray) -> CycleReport:
        """Re-plan from the measured state x at time t; never raises on solver trouble."""
        if self.phase is not Phase.FLYING:
            source = CommandSource.REGULATOR if self.phase is Phase.CAPTURED else CommandSource.HOVER
            return CycleReport(t_s, None, source, 0.0, 0, 0.0, 0.0, self.active, 0, False, self.phase.value)
        if not np.all(np.isfinite(x)):
            return self._fallback(t_s, None, 0.0, 0, "non-finite state: no new plan")
        k, terminal = self._window()
        # Only a mission's first solve is cold; later ones carry on from a seed, or
        # from straight lines within the cycle's budget when there is none.
        if self.profile.cold_first_only:
            # A long hover means the carried iterates are going nowhere: start over cold.
            stuck = self._hover_cycles >= self.profile.cold_restart_cycles
            warm = self._started and not stuck
        else:
            warm = self._seed is not None
        ocp = self.solver(k, terminal, warm=warm)
        interior, final = self._targets(k, terminal)
        start = time.perf_counter()
        guess = self._guess(t_s, ocp, x) if warm and self.backend.uses_warm_start else None
        mult = self._warm_multipliers(ocp) if guess is not None else None
        # Only a tightened bound is passed: problems of a backend without the bound take no such argument.
        limit_rad = self.tilt_limit_rad()
        tightened = self.backend.takes_tilt_bound and limit_rad < self.cfg.limits.tilt_max_rad
        tilt = {"tilt_max_rad": limit_rad} if tightened else {}
        sol = ocp.solve(x, interior, final, self.mpc.gamma, guess=guess, multipliers=mult, t0_s=t_s, **tilt)
        cold = self._solvers.get((k, terminal, False))
        slid = self._seed is not None and self._seed.first_target != self.active
        deadline = self._deadline(start, warm)
        if slid and not self._usable(sol) and cold is not None and cold is not ocp and _time_left(deadline):
            # Just after a passage the warm start has a straight-line last phase, and its 30
            # iterations often cannot finish it (a 2 m survey: every third cycle, then braking
            # from a fast state, rolled over): carry on with the cold NLP's iteration limit
            # (built already; never built in flight), within the cycle's budget (with its own
            # 0.8-cycle limit it took cycles past 100 ms). If that fails too, the warm failure stands.
            limit = {} if deadline is None else {"deadline_s": deadline}
            retry = cold.solve(x, interior, final, self.mpc.gamma, guess=guess, t0_s=t_s, **tilt, **limit)
            sol = retry if self._usable(retry) else sol
        sol = self._within_tilt(t_s, x, ocp, interior, final, sol, deadline)
        elapsed = time.perf_counter() - start
        # With no plan left to fly, a rougher iterate beats a hover and a cold restart.
        usable = self._usable(sol) or (not self._plan_young(t_s) and self._rescuable(sol))
        if not usable:
            self.solver_failures += 1
            report = self._fallback(
                t_s, sol, elapsed, sol.iterations, f"solver: {sol.solver_status}", cold=not warm
            )
            if self.profile.carry_iterates and _continuable(sol):
                # The next solve carries on where this one was stopped.
                self._seed = Seed(sol.trajectory, self.active, (sol.lam_g, sol.lam_x), ocp)
            elif self.plan is not None and self.profile.warm_after_failure:
                self._seed = self._plan_seed  # the plan still flown, shifted further next cycle
            else:
                self._seed = None
            hovering = self.source is CommandSource.HOVER
            self._hover_cycles = self._hover_cycles + int(hovering) if warm else 0
            self._started = True
            return report
        self.plan = sol.trajectory
        self.plan_time_s = t_s
        self.source = CommandSource.SOLVED
        self._plan_seed = self._seed = Seed(sol.trajectory, self.active, (sol.lam_g, sol.lam_x), ocp)
        self._started = True
        self._hover_cycles = 0
        return CycleReport(
            t_s,
            sol.status,
            CommandSource.SOLVED,
            elapsed,
            sol.iterations,
            thesis_cost(sol, self.mpc.gamma),
            float(np.sum(sol.trajectory.durations_s)),
            self.active,
            k,
            False,
            cold=not warm,
        )

    def _deadline(self, start_s: float, warm: bool) -> float | None:
        """Return the ``time.perf_counter()`` time at which a cycle started at start_s must be done.

        None without budgets (or with a backend that takes no deadline): then nothing but
        the iteration limits stops a solve.
        """
        prof = self.profile
        if not (prof.use_budget and self.mpc.solve_budget_s > 0 and self.backend.takes_deadline):
            return None
        if warm:
            return start_s + self.mpc.solve_budget_s - BUDGET_MARGIN_S
        if prof.cold_budget_fraction > 0:
            return start_s + prof.cold_budget_fraction * self.mpc.cycle_period_s - BUDGET_MARGIN_S
        return None

    def _within_tilt(
        self,
        t_s: float,
        x: np.ndarray,
        ocp: OcpProblem,
        interior: np.ndarray,
        final: np.ndarray,
        sol: OcpSolution,
        deadline_s: float | None = None,
    ) -> OcpSolution:
        """Return sol, or a re-solve with a tighter node tilt bound if sol leaves the box between nodes.

        A usable re-solve that leaves the box by less replaces sol, converged or not. With a
        deadline (``_deadline``) it runs only in the time left before it, and not at all
        after a solve the wall-time limit stopped: then no time is left.
        """
        if not self.backend.takes_tilt_bound or not self._usable(sol) or sol.status is SolveStatus.TIME_LIMIT:
            return sol
        limit_rad, horizon_s = self.tilt_limit_rad(), TILT_JUDGED_CYCLES * self.mpc.cycle_period_s
        judge = functools.partial(
            plan_tilt_excess_rad, x0=x, tilt_max_rad=limit_rad, horizon_s=horizon_s,
            recover_s=self.mpc.cycle_period_s,
        )  # fmt: skip
        excess = judge(sol.trajectory)
        bound = limit_rad
        # From the plan just found, with the cold NLP's iteration limit when this window's is built
        # (a mission's first; none is built here, in flight): moving the node bound moves the
        # solution further than a warm start's 30 iterations reach (measured).
        cold = self._solvers.get((ocp.settings.n_phases, ocp.settings.terminal, False))
        limit = {} if deadline_s is None else {"deadline_s": deadline_s}
        for _ in range(TILT_RESOLVES):
            if excess <= TILT_EXCESS_TOL_RAD:
                break
            if not _time_left(deadline_s):
                break
            bound = max(bound - excess, TILT_NODE_BOUND_MIN * self.cfg.limits.tilt_max_rad)
            self.tilt_resolves += 1
            if cold is not None:
                retry = cold.solve(
                    x, interior, final, self.mpc.gamma, guess=sol.trajectory, t0_s=t_s, tilt_max_rad=bound,
                    **limit,
                )  # fmt: skip
            else:
                retry = ocp.solve(
                    x, interior, final, self.mpc.gamma, guess=sol.trajectory,
                    multipliers=(sol.lam_g, sol.lam_x), t0_s=t_s, tilt_max_rad=bound, **limit,
                )  # fmt: skip
            # A usable re-solve that is flatter is kept even when a limit stopped it and the plan
            # it replaces had converged: the budget-free flights (the fault sweeps, the Monte
            # Carlo campaign) were measured with this rule.
            if not self._usable(retry):
                break
            retry_excess = judge(retry.trajectory)
            if retry_excess >= excess:
                break
            sol, excess = retry, retry_excess
        return sol

    def _usable(self, sol: OcpSolution) -> bool:
        """Return True when a solution may become the plan.

        Converged (optimal or acceptable) solutions always; an iterate stopped by the
        iteration or time limit only when its collocation defect is below
        ``profile.early_stop_violation`` (docs/performance.md).
        """
        if sol.trajectory is None:
            return False
        if sol.status.usable:
            return True
        early = sol.status in (SolveStatus.ITERATION_LIMIT, SolveStatus.TIME_LIMIT)
        limit = self.profile.early_stop_violation
        return early and limit > 0 and np.isfinite(sol.cost) and sol.constraint_violation <= limit

    def _plan_young(self, t_s: float) -> bool:
        """Return True while the plan in use may still be flown after a failed solve."""
        if self.plan is None:
            return False
        return (t_s - self.plan_time_s) <= self.mpc.plan_max_age_s and t_s < self.plan.end_time_s

    def _rescuable(self, sol: OcpSolution) -> bool:
        """Return True when a limited iterate may be flown because the alternative is hovering."""
        limit = self.profile.rescue_violation
        return (
            limit > 0
            and sol.trajectory is not None
            and sol.status in (SolveStatus.ITERATION_LIMIT, SolveStatus.TIME_LIMIT)
            and np.isfinite(sol.cost)
            and bool(np.all(np.isfinite(sol.trajectory.states)))
            and sol.constraint_violation <= limit
        )

    def _fallback(
        self,
        t_s: float,
        sol: OcpSolution | None,
        elapsed: float,
        iterations: int,
        why: str,
        cold: bool = False,
    ) -> CycleReport:
        self.fallbacks += 1
        if self._plan_young(t_s):
            self.source = CommandSource.PREVIOUS_PLAN
        else:
            self.source = CommandSource.HOVER
            self.plan = None
        status = sol.status if sol is not None else None
        return CycleReport(
            t_s, status, self.source, elapsed, iterations, float("nan"), float("nan"),
            self.active, 0, True, f"{why}; using {self.source.value}", cold,
        )  # fmt: skip

    # ---- between cycles
    @property
    def solves_cold(self) -> bool:
        """True when the next cycle solves cold (no warm start: a mission's first, or after restart)."""
        return self._seed is None

    def abandon_plan(self) -> None:
        """Stop flying the plan in use (it no longer fits the vehicle): brake in place until a cycle plans.

        The next cycle solves cold (:meth:`restart`), and a failed solve cannot fall back to this plan.
        """
        self.plan = None
        self.source = CommandSource.HOVER
        self.restart()

    def restart(self) -> None:
        """Forget the warm start: the next cycle solves cold, from straight lines.

        For a plan that no longer fits the vehicle, e.g. after an odometry gap during
        which the autopilot held the vehicle; the plan in use is kept until then.
        """
        self._seed = None
        self._plan_seed = None
        self._started = False
        self._hover_cycles = 0

    def command_law(self) -> CommandLaw:
        """Return what ``command`` applies until the next cycle or observation changes it."""
        return CommandLaw(
            phase=self.phase,
            source=self.source,
            plan=self.plan,
            hold_state=None if self.hold_state is None else self.hold_state.copy(),
            feedback=self.feedback,
            hover_feedback=self._hover_feedback,
            limits=self.cfg.limits,
            hover_u=hover_input(self.cfg.vehicle),
        )

    def command(self, t_s: float, x: np.ndarray) -> np.ndarray:
        """Return the input to apply now (always finite and inside the input box); changes nothing.

        With no mission the hover LQR brakes where the vehicle is at each call; a
        caller that wants a fixed hold point passes it to the law (the planner
        runtime holds where it first saw the vehicle).
        """
        u = self.command_law().command(t_s, x)
        return u if np.all(np.isfinite(u)) else hover_input(self.cfg.vehicle)

    def observe(self, t_s: float, x: np.ndarray) -> None:
        """Feed one measured state; detects passages along the path since the last one."""
        if not np.all(np.isfinite(x)):
            return
        prev = self._last_obs
        self._last_obs = (t_s, x.copy())
        if self.phase is not Phase.FLYING:
            return
        p0 = prev[1][0:3] if prev is not None else x[0:3]
        t0 = prev[0] if prev is not None else t_s
        p1 = x[0:3]
        final_index = self.n_targets - 1
        # Several waypoints may be passed within one segment: check in order.
        while self.active < self.n_targets:
            rec = self.records[self.active]
            dist, frac = segment_closest_approach(p0, p1, rec.position_m)
            rec.min_distance_m = min(rec.min_distance_m, dist)
            if self.active < final_index:
                if dist <= self.mpc.waypoint_tolerance_m:
                    rec.passed, rec.time_s = True, t0 + frac * (t_s - t0)
                    self.active += 1
                    p0 = p0 + frac * (p1 - p0)
                    t0 = rec.time_s
                    continue
                break
            speed = float(np.linalg.norm(x[3:6]))
            if np.linalg.norm(p1 - rec.position_m) <= self.mpc.waypoint_tolerance_m and (
                speed <= self.mpc.capture_speed_mps
            ):
                rec.passed, rec.time_s = True, t_s
                self.phase = Phase.CAPTURED
                self.capture_time_s = t_s
                self.hold_state = self.mission.final_state()
                self.source = CommandSource.REGULATOR
            break

    def observe_path(self, times_s: np.ndarray, states: np.ndarray) -> None:
        """Feed a densely sampled stretch of path (e.g. the plant's fine steps)."""
        for t, x in zip(times_s, states, strict=True):
            self.observe(float(t), x)


@dataclasses.dataclass(frozen=True, eq=False)
class CommandLaw:
    """The input law between two cycles: an immutable snapshot of what ``VhMpc.command`` reads.

    While a plan is flown: the plan's u*(t) plus the tracking feedback toward x*(t).
    Captured: the hover LQR toward the final rest state. Otherwise (no mission, or
    no usable plan) the hover LQR toward ``hold_state`` when one is given and the
    controller is not flying, else braking where the vehicle is (``braking_reference``:
    level at its position and heading, the velocity error capped). Reading it never changes anything, so
    one thread may apply it while another runs the next cycle.
    """

    phase: Phase
    source: CommandSource
    plan: Trajectory | None
    hold_state: np.ndarray | None
    feedback: TrackingFeedback | None
    hover_feedback: TrackingFeedback
    limits: Limits
    hover_u: np.ndarray

    @property
    def tracking(self) -> bool:
        """Return True while the law follows a plan."""
        return self.phase is Phase.FLYING and self.plan is not None and self.source is not CommandSource.HOVER

    def reference(self, x: np.ndarray) -> np.ndarray:
        """Return the hover LQR's reference state when no plan is followed."""
        if self.hold_state is not None and self.phase is not Phase.FLYING:
            return self.hold_state
        return braking_reference(x)

    def command(self, t_s: float, x: np.ndarray) -> np.ndarray:
        """Return the input at time t [s] for the measured state x (12,): shape (4,), inside the box.

        A non-finite result (a broken plan, a non-finite x) is returned as it is: the
        caller decides the fallback.
        """
        if self.tracking:
            u_ff = self.plan.control_at(t_s)
            if self.feedback is not None:
                return self.feedback.command(u_ff, self.plan.state_at(t_s), x)
            return self.limits.clip_input(u_ff)
        return self.hover_feedback.command(self.hover_u, self.reference(x), x)


def plan_tilt_excess_rad(
    plan: Trajectory,
    x0: np.ndarray,
    tilt_max_rad: float,
    horizon_s: float,
    recover_s: float = 0.0,
    step_s: float = 0.01,
) -> float:
    """Return how far a plan's |phi|, |theta| leave the tilt box within horizon_s of its start [rad].

    Parameters
    ----------
    plan : the plan, evaluated between its nodes every ``step_s`` [s] and at the horizon's end.
    x0 : (12,) the state it starts from. A start tilted past the bound widens the box to its
        tilt for the first ``recover_s`` [s]; after that the plan must be back inside.
    tilt_max_rad : the tilt bound [rad].
    horizon_s : how much of the plan is judged [s].

    Returns
    -------
    float
        max over the judged part of |phi|, |theta| minus the box (<= 0: inside).
    """
    t_end = plan.t0_s + min(horizon_s, plan.end_time_s - plan.t0_s)
    times = np.append(np.arange(plan.t0_s, t_end, step_s), t_end)
    start_box = max(tilt_max_rad, float(np.max(np.abs(x0[6:8]))))
    return max(
        float(np.max(np.abs(plan.state_at(float(t))[6:8])))
        - (start_box if t < plan.t0_s + recover_s else tilt_max_rad)
        for t in times
    )


def brake_state(x: np.ndarray) -> np.ndarray:
    """Return the level, motionless state at the current position and heading."""
    ref = np.zeros(NX)
    ref[0:3] = x[0:3]
    ref[8] = x[8]
    return ref


def braking_reference(x: np.ndarray, speed_error_max_mps: float = BRAKE_SPEED_ERROR_MPS) -> np.ndarray:
    """Return the hover LQR's reference for braking from x.

    Parameters
    ----------
    x : (12,) the measured state.
    speed_error_max_mps : the largest velocity error the reference presents [m/s].

    Returns
    -------
    (12,) ``brake_state(x)`` (level, at x's position and heading) with the velocity
    v·(1 - min(1, cap/|v|)): the LQR decelerates at most as hard as from ``speed_error_max_mps``.
    """
    ref = brake_state(x)
    v = np.asarray(x[3:6], float)
    speed_mps = float(np.linalg.norm(v))
    if speed_mps > speed_error_max_mps:
        ref[3:6] = v * (1.0 - speed_error_max_mps / speed_mps)
    return ref


def thesis_cost(sol: OcpSolution, gamma: float) -> float:
    """Return J = integral (1 + gamma ||u||) dt of a solution by its LGL quadrature."""
    from vhmpc_ros.core.lgl import lgl_weights

    traj = sol.trajectory
    w = lgl_weights(traj.nodes_per_phase)
    k_ph, n1 = traj.controls.shape[0:2]
    running = running_cost(traj.controls.reshape(-1, NU).T, gamma).reshape(k_ph, n1)
    return float(np.sum(0.5 * traj.durations_s[:, None] * w[None, :] * running))
