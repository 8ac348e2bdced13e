"""The simulated quadrotor: the real system x' = f(x, u) + w(t) of thesis eq. 4.3.

``f`` is the shared model of eq. 2.6 (:func:`vhmpc_ros.core.model.dynamics_numpy`)
evaluated with the plant's own parameters, which may differ from the planner's
(mass and inertia scale, linear drag F_D and tau_D). The input is held as
commanded between calls (zero-order hold) and the state is integrated with
classical RK4 at a fixed fine step (at most 5 ms), the last step of a call
shortened so that every call ends exactly ``duration_s`` later.

Inside a step, w is evaluated at each RK4 stage (times t, t + h/2, t + h/2,
t + h, with the stage state for the state-dependent adversarial profile), so a
smooth w(t) keeps the fourth order of the scheme. The step increment uses a
convex combination of the stage values (weights 1/6, 1/3, 1/3, 1/6), so the
disturbance effectively applied over a step is also inside the ball of radius W.
``max_disturbance_norm`` is the largest norm over all stage evaluations.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import Any

import numpy as np

from sim_plant.disturbances import DisturbanceFn, NoDisturbance, disturbance_from_settings
from vhmpc_ros.core.model import Drag, dynamics_numpy, hover_input
from vhmpc_ros.core.params import NU, NX, Config, ConfigError, Limits, VehicleParams, check_settings

MAX_STEP_S = 0.005  # the plant integrates at 5 ms or finer


class InputStatus(enum.Enum):
    """What the plant did with a commanded input."""

    ACCEPTED = "accepted"
    SATURATED = "saturated"  # clipped to the Limits box, then held
    REJECTED = "rejected"  # wrong shape or non-finite; the previous input is kept


class NonFiniteInputError(ValueError):
    """A commanded input has the wrong shape or a non-finite entry; nothing was integrated."""


class NonFiniteStateError(RuntimeError):
    """The integration produced a non-finite state; the plant kept its previous state."""


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """Fine-step samples of one ``advance`` call, start point included."""

    times_s: np.ndarray  # (n+1,)
    states: np.ndarray  # (n+1, 12)


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """Differences between the plant and the planner's nominal model."""

    mass_scale: float = 1.0  # true mass = scale * nominal
    inertia_scale: float = 1.0  # true Ixx, Iyy, Izz = scale * nominal
    linear_drag_n_per_mps: float = 0.0  # F_D = -c v
    angular_drag_nm_per_radps: float = 0.0  # tau_D = -c omega

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"mismatch.{f.name} must be a finite number, got {value!r}")
        if self.mass_scale <= 0 or self.inertia_scale <= 0:
            raise ValueError("mismatch.mass_scale and mismatch.inertia_scale must be > 0")
        if self.linear_drag_n_per_mps < 0 or self.angular_drag_nm_per_radps < 0:
            raise ValueError("mismatch drag coefficients must be >= 0")

    def vehicle(self, nominal: VehicleParams) -> VehicleParams:
        """Return the plant's true vehicle parameters built from the nominal ones."""
        return dataclasses.replace(
            nominal,
            mass_kg=nominal.mass_kg * self.mass_scale,
            inertia_xx_kgm2=nominal.inertia_xx_kgm2 * self.inertia_scale,
            inertia_yy_kgm2=nominal.inertia_yy_kgm2 * self.inertia_scale,
            inertia_zz_kgm2=nominal.inertia_zz_kgm2 * self.inertia_scale,
        )

    def drag(self) -> Drag:
        """Return the plant's aerodynamic drag."""
        return Drag(self.linear_drag_n_per_mps, self.angular_drag_nm_per_radps)


def _finite_vector(value: Any, size: int, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return arr


class Plant:
    """The quadrotor of eq. 4.3 integrated with RK4 at a fixed fine step.

    Parameters
    ----------
    vehicle : VehicleParams
        The plant's *true* parameters (see :meth:`Mismatch.vehicle`).
    limits : Limits
        Actuator box; commanded inputs are saturated to it.
    step_s : float
        Integration step h [s], 0 < h <= 5 ms.
    disturbance : callable (t, x, target) -> (12,), optional
        w(t); none by default.
    drag : Drag, optional
        Aerodynamic drag of the plant; none by default.
    x0 : (12,) array, optional
        Initial state; at rest at the origin by default.
    t0_s : float
        Initial time [s].
    u0 : (4,) array, optional
        Input held until the first command; the plant's own hover input by default.
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        limits: Limits,
        step_s: float = MAX_STEP_S,
        disturbance: DisturbanceFn | None = None,
        drag: Drag | None = None,
        x0: np.ndarray | None = None,
        t0_s: float = 0.0,
        u0: np.ndarray | None = None,
    ) -> None:
        step_s = float(step_s)
        if not (math.isfinite(step_s) and 0.0 < step_s <= MAX_STEP_S * (1 + 1e-12)):
            raise ValueError(f"step_s must be in (0, {MAX_STEP_S}] s, got {step_s!r}")
        self.vehicle = vehicle
        self.limits = limits
        self.step_s = step_s
        self.drag = Drag() if drag is None else drag
        self.disturbance: DisturbanceFn = disturbance if disturbance is not None else NoDisturbance(0.0)
        self._lower, self._upper = limits.input_bounds()
        self._u = hover_input(vehicle) if u0 is None else limits.clip_input(_finite_vector(u0, NU, "u0"))
        self.saturation_count = 0  # commands that had to be clipped
        self.rejected_input_count = 0  # commands refused (wrong shape or non-finite)
        self.last_input_status = InputStatus.ACCEPTED
        self.reset(np.zeros(NX) if x0 is None else x0, t0_s)

    def reset(self, x0: np.ndarray, t0_s: float = 0.0) -> None:
        """Set the state and time and clear the disturbance record."""
        self._x = _finite_vector(x0, NX, "x0")
        t0_s = float(t0_s)
        if not math.isfinite(t0_s):
            raise ValueError(f"t0_s must be finite, got {t0_s!r}")
        self._t = t0_s
        self.max_disturbance_norm = 0.0  # largest ||w|| applied at any RK4 stage
        self.last_disturbance = np.zeros(NX)  # w at the latest stage evaluation
        self.steps_taken = 0

    @property
    def state(self) -> np.ndarray:
        """Return a copy of the current state x (12,)."""
        return self._x.copy()

    @property
    def time_s(self) -> float:
        """Return the plant's time [s]."""
        return self._t

    @property
    def input(self) -> np.ndarray:
        """Return a copy of the held input u (4,) [N, N m]."""
        return self._u.copy()

    def set_input(self, u: np.ndarray) -> InputStatus:
        """Hold u from now on, saturated to the limits; keep the previous input if u is not finite."""
        try:
            arr = np.asarray(u, dtype=float)
        except (TypeError, ValueError):
            arr = np.full(NU, np.nan)
        if arr.shape != (NU,) or not np.all(np.isfinite(arr)):
            self.rejected_input_count += 1
            self.last_input_status = InputStatus.REJECTED
            return self.last_input_status
        clipped = np.clip(arr, self._lower, self._upper)
        if np.array_equal(clipped, arr):
            self.last_input_status = InputStatus.ACCEPTED
        else:
            self.saturation_count += 1
            self.last_input_status = InputStatus.SATURATED
        self._u = clipped
        return self.last_input_status

    def derivative(self, t: float, x: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
        """Return f(x, u) + w(t, x, target) for the held input, recording the w applied.

        Parameters
        ----------
        t : float
            Time [s].
        x : (12,) array
            State.
        target : (3,) array, optional
            Active target position [m] (for the adversarial profile).

        Returns
        -------
        (12,) array
            State derivative of eq. 4.3.
        """
        w = np.asarray(self.disturbance(t, x, target), dtype=float)
        if w.shape != (NX,):
            raise ValueError(f"the disturbance must return shape ({NX},), got {w.shape}")
        norm = float(np.linalg.norm(w))
        self.max_disturbance_norm = max(self.max_disturbance_norm, norm)
        self.last_disturbance = w
        return dynamics_numpy(x, self._u, self.vehicle, self.drag) + w

    def _rk4(self, t: float, x: np.ndarray, h: float, target: np.ndarray | None) -> np.ndarray:
        k1 = self.derivative(t, x, target)
        k2 = self.derivative(t + 0.5 * h, x + 0.5 * h * k1, target)
        k3 = self.derivative(t + 0.5 * h, x + 0.5 * h * k2, target)
        k4 = self.derivative(t + h, x + h * k3, target)
        return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _step_lengths(self, duration_s: float) -> list[float]:
        """Split duration_s into whole steps, the last one shortened (none shorter than 1e-9 h)."""
        h = self.step_s
        n_full = math.floor(duration_s / h + 1e-9)
        rest = duration_s - n_full * h
        steps = [h] * n_full
        if rest > 1e-9 * h:
            steps.append(rest)
        return steps

    def _integrate(
        self, u: np.ndarray | None, duration_s: float, target: np.ndarray | None, dense: bool
    ) -> Trajectory | None:
        duration_s = float(duration_s)
        if not math.isfinite(duration_s) or duration_s < 0:
            raise ValueError(f"duration_s must be finite and >= 0, got {duration_s!r}")
        if u is not None and self.set_input(u) is InputStatus.REJECTED:
            raise NonFiniteInputError(f"input must be {NU} finite numbers, got {u!r}; previous input kept")
        tgt = None if target is None else _finite_vector(target, 3, "target")
        t0, x = self._t, self._x
        max_norm_before = self.max_disturbance_norm
        steps = self._step_lengths(duration_s)
        times, states = [t0], [x]
        elapsed_s = 0.0
        for h in steps:
            x = self._rk4(t0 + elapsed_s, x, h, tgt)
            elapsed_s += h
            if dense:
                times.append(t0 + elapsed_s)
                states.append(x)
        if not np.all(np.isfinite(x)):
            self.max_disturbance_norm = max_norm_before
            raise NonFiniteStateError(f"state became non-finite between t = {t0} s and {t0 + duration_s} s")
        self.steps_taken += len(steps)
        self._x = x
        self._t = t0 + duration_s
        if not dense:
            return None
        times[-1] = self._t
        return Trajectory(np.array(times), np.array(states).reshape(-1, NX))

    def advance(
        self, u: np.ndarray | None, duration_s: float, target: np.ndarray | None = None
    ) -> np.ndarray:
        """Hold u (None: the current input) for duration_s [s] and return the new state (12,).

        Raises
        ------
        NonFiniteInputError
            u has the wrong shape or a non-finite entry (state, time and input unchanged).
        NonFiniteStateError
            The integration diverged (state and time unchanged).
        """
        self._integrate(u, duration_s, target, dense=False)
        return self.state

    def advance_dense(
        self, u: np.ndarray | None, duration_s: float, target: np.ndarray | None = None
    ) -> Trajectory:
        """Like :meth:`advance`, and return every fine step (times [s], states (n+1, 12))."""
        trajectory = self._integrate(u, duration_s, target, dense=True)
        assert trajectory is not None
        return trajectory


def plant_from_config(
    cfg: Config, x0: np.ndarray | None = None, disturbance: DisturbanceFn | None = None
) -> Plant:
    """Build the plant from the ``plant`` section of a loaded config.

    Parameters
    ----------
    cfg : Config
        Loaded configuration; ``cfg.plant`` holds ``integration_step_s``, the
        ``disturbance`` block and the ``mismatch`` block.
    x0 : (12,) array, optional
        Initial state; at rest at the origin by default.
    disturbance : callable, optional
        Replaces the configured disturbance (e.g. from a command-line option).

    Returns
    -------
    Plant

    Raises
    ------
    ConfigError
        On an out-of-range value.
    """
    section = cfg.plant
    check_settings(section, "plant: ")
    try:
        mismatch = Mismatch(**dataclasses.asdict(section.mismatch))
    except ValueError as exc:
        raise ConfigError(f"plant.{exc}") from exc
    if disturbance is None:
        disturbance = disturbance_from_settings(section.disturbance)
    try:
        return Plant(
            mismatch.vehicle(cfg.vehicle),
            cfg.limits,
            step_s=section.integration_step_s,
            disturbance=disturbance,
            drag=mismatch.drag(),
            x0=x0,
        )
    except ValueError as exc:
        raise ConfigError(f"plant: {exc}") from exc
