"""Solver backends: what builds and solves the NLP of one planning window.

``VhMpc`` owns the mission, the windows, the warm starts and the fallbacks; a
backend owns only the optimisation. The controller asks its backend for one
problem per window shape (``OcpSettings``: phase count, terminal, cold or warm,
tolerances) and calls ``solve`` on it every cycle. A backend is chosen by the
setting ``mpc.solver_backend`` (a name in ``BACKENDS``) or passed to
``VhMpc(cfg, backend=...)`` as an instance (the benchmark's baselines do so).

A new solver implements ``SolverBackend.build`` returning an object with the
``OcpProblem`` methods, and registers a factory with ``register_backend``.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np

from vhmpc_ros.core.ocp import OcpSettings, OcpSolution, WaypointOcp
from vhmpc_ros.core.params import Config
from vhmpc_ros.core.trajectory import Trajectory

MUMPS_OPTIONS = (
    # MUMPS' defaults allocate ten times the estimated workspace and rescale the
    # matrix on every factorisation; both cost more than the factorisation itself
    # at this size (measured: 4.5 -> 2.2 ms per IPOPT iteration). 5 % extra workspace
    # made every solve's first factorisation fail and restart with 10 %: start at 10
    # (measured: -0.7 ms per solve; docs/performance.md).
    ("ipopt.mumps_mem_percent", 10),
    ("ipopt.mumps_permuting_scaling", 0),
    ("ipopt.mumps_scaling", 0),
)


class OcpProblem(Protocol):
    """One built NLP of a window: re-solved from any measured state and targets."""

    settings: OcpSettings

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
        """Solve from x0 through the targets (tilt bound at the nodes: the limit's, or tilt_max_rad).

        ``deadline_s``: a ``time.perf_counter()`` time to stop at (status TIME_LIMIT); only
        passed to problems of a backend with ``takes_deadline``, built with ``deadline_stop``.
        """

    def initial_guess(
        self, x0: np.ndarray, interior_targets: np.ndarray, final_state: np.ndarray
    ) -> Trajectory:
        """Return a straight-line guess with this problem's shape."""

    def carry_multipliers(
        self, source: OcpProblem, lam_g: np.ndarray, lam_x: np.ndarray, first_phase: int
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Return the multipliers of a solve of ``source`` mapped onto this problem (None: cannot)."""


class SolverBackend(abc.ABC):
    """Builds the NLP of a window; ``VhMpc`` caches what it builds per settings."""

    name: str = ""
    # False: the problems ignore guesses and multipliers, so the controller builds none.
    uses_warm_start: bool = True
    # True: the problems' solve takes ``tilt_max_rad`` (the controller tightens the node bound
    # when a plan leaves the tilt box between its nodes).
    takes_tilt_bound: bool = False
    # True: problems built with ``OcpSettings.deadline_stop`` take a per-solve ``deadline_s``
    # (the controller's tilt re-solves share what is left of the cycle's budget).
    takes_deadline: bool = False

    @abc.abstractmethod
    def build(self, cfg: Config, settings: OcpSettings) -> OcpProblem:
        """Return the problem of these settings for this vehicle, its limits and cfg.mpc."""


class IpoptBackend(SolverBackend):
    """The LGL multi-phase NLP (``WaypointOcp``) in CasADi SX, solved by IPOPT with MUMPS."""

    name = "ipopt"
    takes_tilt_bound = True
    takes_deadline = True

    def build(self, cfg: Config, settings: OcpSettings) -> WaypointOcp:
        """Return the WaypointOcp of these settings with the tuned MUMPS options first."""
        tuned = dataclasses.replace(settings, extra_options=MUMPS_OPTIONS + tuple(settings.extra_options))
        return WaypointOcp(cfg.vehicle, cfg.limits, tuned)


class FatropBackend(SolverBackend):
    """The same NLP in FATROP's stage-wise layout (``backends_fatrop.FatropOcp``)."""

    name = "fatrop"
    takes_tilt_bound = True

    def build(self, cfg: Config, settings: OcpSettings) -> WaypointOcp:
        """Return the FatropOcp of these settings."""
        from vhmpc_ros.core.backends_fatrop import FatropOcp

        return FatropOcp(cfg.vehicle, cfg.limits, settings)


BACKENDS: dict[str, Callable[[], SolverBackend]] = {"ipopt": IpoptBackend, "fatrop": FatropBackend}


def register_backend(name: str, factory: Callable[[], SolverBackend]) -> None:
    """Make ``factory`` selectable as ``mpc.solver_backend: name``."""
    BACKENDS[name] = factory


def make_backend(name: str) -> SolverBackend:
    """Return a new backend by its name; raise ValueError naming the known ones."""
    factory = BACKENDS.get(name)
    if factory is None:
        raise ValueError(f"unknown solver backend {name!r}; known: {', '.join(sorted(BACKENDS))}")
    return factory()
