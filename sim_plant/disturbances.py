"""Bounded additive disturbances w(t) of the real system x' = f(x, u) + w(t) (thesis eq. 4.3).

Every generator guarantees ``||w(t)||_2 <= W`` at every instant: the value is
built inside the ball and, as a last guard against rounding, scaled back onto it.
``w`` lives in R^12 but acts only on the *active* components:

- ``all``: the 12 state derivatives, as in the thesis;
- ``translational``: the velocity derivatives (indices 3..5) only, i.e. an
  acceleration disturbance [m/s^2]; the norm counts only those components.

Every generator is a pure function of ``(t, x, target)`` once built: seeded
values come from ``numpy.random`` generators seeded with ``seed`` (per
resampling interval, or drawn in a fixed order and cached), so querying times
out of order or repeatedly (RK4 sub-stages, lockstep replay) gives the same answer.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import Any, Protocol

import numpy as np

from vhmpc_ros.core.params import NX, ConfigError, DisturbanceSettings

VELOCITY_SLICE = slice(3, 6)  # [vx, vy, vz] in the 12-state
COMPONENTS: dict[str, np.ndarray] = {
    "all": np.arange(NX),
    "translational": np.arange(3, 6),
}
PROFILES = ("none", "constant", "random", "sinusoid", "gust", "adversarial")


class DisturbanceFn(Protocol):
    """Anything the plant can call for w(t); returns a (12,) array."""

    def __call__(self, t: float, x: np.ndarray | None = None, target: np.ndarray | None = None) -> np.ndarray:
        """Return w at time t [s] for state x (12,) and active target position (3,)."""
        ...


def _check_bound(bound: float) -> float:
    try:
        value = float(bound)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"disturbance bound must be a number, got {bound!r}") from exc
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"disturbance bound W must be finite and >= 0, got {bound!r}")
    return value


def _check_components(components: str) -> np.ndarray:
    if components not in COMPONENTS:
        raise ValueError(
            f"unknown disturbance components {components!r}; expected one of {sorted(COMPONENTS)}"
        )
    return COMPONENTS[components]


def _check_positive(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


def random_unit_vectors(rng: np.random.Generator, count: int, dim: int) -> np.ndarray:
    """Draw unit vectors uniform on the sphere S^(dim-1).

    Parameters
    ----------
    rng : numpy.random.Generator
    count : int
        Number of vectors.
    dim : int
        Dimension of the space.

    Returns
    -------
    (count, dim) array
        Rows of unit norm (a normalised isotropic Gaussian).
    """
    v = rng.standard_normal((count, dim))
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    # A zero Gaussian draw has probability 0; redraw-free fallback keeps the norm 1.
    v[norms[:, 0] == 0.0, 0] = 1.0
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _unit_direction(direction: Any, dim: int, rng: np.random.Generator) -> np.ndarray:
    """Return the given direction normalised, or a seeded random one; shape (dim,)."""
    if direction is None:
        return random_unit_vectors(rng, 1, dim)[0]
    d = np.asarray(direction, dtype=float).reshape(-1)
    if d.shape != (dim,) or not np.all(np.isfinite(d)):
        raise ValueError(
            f"direction must be {dim} finite numbers (one per active component), got {direction!r}"
        )
    norm = float(np.linalg.norm(d))
    if norm == 0.0:
        raise ValueError("direction must be non-zero")
    return d / norm


class Disturbance(abc.ABC):
    """A bounded disturbance w(t, x, target) in R^12 acting on a set of components.

    Parameters
    ----------
    bound : float
        W, the bound on ``||w(t)||_2`` [state-derivative units].
    components : {"all", "translational"}
        Which state derivatives w acts on.
    """

    profile = ""

    def __init__(self, bound: float, components: str = "all") -> None:
        self.bound = _check_bound(bound)
        self.components = components
        self.indices = _check_components(components)

    @property
    def dim(self) -> int:
        """Return the number of active components."""
        return int(self.indices.size)

    def __call__(self, t: float, x: np.ndarray | None = None, target: np.ndarray | None = None) -> np.ndarray:
        """Return w(t) (12,) with ``||w|| <= W``, zero outside the active components."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"time must be finite, got {t!r}")
        w = np.zeros(NX)
        if self.bound == 0.0:
            return w
        self._fill(t, x, target, w)
        norm = float(np.linalg.norm(w))
        if norm > self.bound:
            w *= self.bound / norm
        return w

    @abc.abstractmethod
    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        """Write the disturbance into the zeroed (12,) array w."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(bound={self.bound}, components={self.components!r})"


class NoDisturbance(Disturbance):
    """w = 0."""

    profile = "none"

    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        pass


class ConstantDisturbance(Disturbance):
    """w = W d for a fixed unit direction d (given, or seeded random) on the active components."""

    profile = "constant"

    def __init__(self, bound: float, components: str = "all", seed: int = 0, direction: Any = None) -> None:
        super().__init__(bound, components)
        self.direction = _unit_direction(direction, self.dim, np.random.default_rng(seed))

    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        w[self.indices] = self.bound * self.direction


class _SeededSequence:
    """Rows drawn in order from one seeded generator, extended on demand and cached.

    Row k depends only on the seed and k, whatever the order of the queries.
    """

    def __init__(self, seed: int, draw: Any, block: int = 128) -> None:
        self._rng = np.random.default_rng(seed)
        self._draw = draw  # draw(rng, count) -> (count, ...) array
        self._rows = draw(self._rng, block)

    def __getitem__(self, k: int) -> np.ndarray:
        return self.upto(k)[k]

    def upto(self, k: int) -> np.ndarray:
        """Return rows 0..k inclusive, drawing more (doubling the cache) as needed."""
        while k >= self._rows.shape[0]:
            self._rows = np.concatenate([self._rows, self._draw(self._rng, self._rows.shape[0])])
        return self._rows[: k + 1]


class RandomDisturbance(Disturbance):
    """Piecewise constant w: on [k T, (k+1) T) a direction uniform on the sphere and |w| ~ U[0, W].

    The value on interval k comes from its own generator,
    ``default_rng(SeedSequence(seed, spawn_key=(k,)))``, so it depends only on
    ``seed`` and ``k = floor(t / T)``: any time can be queried in any order in
    constant time and memory. Times before 0 use interval 0.
    """

    profile = "random"

    def __init__(
        self, bound: float, components: str = "all", seed: int = 0, resample_period_s: float = 0.5
    ) -> None:
        super().__init__(bound, components)
        self.resample_period_s = _check_positive("resample_period_s", resample_period_s)
        self.seed = int(seed)
        self._cached_index = -1
        self._cached_value = np.zeros(self.dim)

    def interval_index(self, t: float) -> int:
        """Return the index k of the resampling interval containing t [s]."""
        return max(0, math.floor(t / self.resample_period_s))

    def interval_value(self, k: int) -> np.ndarray:
        """Return the active-component value on interval k (magnitude fraction times unit direction)."""
        if k != self._cached_index:
            rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(k,)))
            direction = random_unit_vectors(rng, 1, self.dim)[0]
            self._cached_value = rng.uniform(0.0, 1.0) * direction
            self._cached_index = k
        return self._cached_value

    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        w[self.indices] = self.bound * self.interval_value(self.interval_index(t))


class SinusoidDisturbance(Disturbance):
    """w = W sin(2 pi f t + phase) d, or a direction rotating at f in a seeded plane (|w| = W).

    Parameters
    ----------
    frequency_hz : float
        f [Hz].
    phase_rad : float
        Phase of the sine [rad] (also the initial angle of a rotating direction).
    direction : array of the active dimension, optional
        d; seeded random unit vector if omitted. With ``rotating`` it is the
        direction at angle 0, and the plane is completed by a seeded orthogonal vector.
    rotating : bool
        Rotate a constant-magnitude vector instead of oscillating along d.
    """

    profile = "sinusoid"

    def __init__(
        self,
        bound: float,
        components: str = "all",
        seed: int = 0,
        frequency_hz: float = 0.5,
        phase_rad: float = 0.0,
        direction: Any = None,
        rotating: bool = False,
    ) -> None:
        super().__init__(bound, components)
        self.frequency_hz = _check_positive("frequency_hz", frequency_hz)
        self.phase_rad = float(phase_rad)
        if not math.isfinite(self.phase_rad):
            raise ValueError("phase_rad must be finite")
        rng = np.random.default_rng(seed)
        self.direction = _unit_direction(direction, self.dim, rng)
        self.rotating = bool(rotating)
        # Gram-Schmidt a seeded vector against d to span the rotation plane.
        e2 = np.zeros(self.dim)
        while np.linalg.norm(e2) < 1e-6:
            e2 = random_unit_vectors(rng, 1, self.dim)[0]
            e2 -= (e2 @ self.direction) * self.direction
        self.orthogonal = e2 / np.linalg.norm(e2)

    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        angle = 2.0 * math.pi * self.frequency_hz * t + self.phase_rad
        if self.rotating:
            w[self.indices] = self.bound * (
                math.cos(angle) * self.direction + math.sin(angle) * self.orthogonal
            )
        else:
            w[self.indices] = self.bound * math.sin(angle) * self.direction


class GustDisturbance(Disturbance):
    """Non-overlapping 1-cosine gusts of peak W at seeded times, zero between them.

    Gust i starts at s_i, lasts D and has value ``W (1 - cos(2 pi (t - s_i) / D)) / 2 * d_i``.
    The gaps before each gust are exponential with mean ``mean_gap_s``, so
    ``s_0 ~ Exp(mean_gap_s)`` and ``s_(i+1) = s_i + D + Exp(mean_gap_s)``.
    d_i is the given direction or a seeded random unit vector per gust.
    """

    profile = "gust"

    def __init__(
        self,
        bound: float,
        components: str = "all",
        seed: int = 0,
        gust_duration_s: float = 1.0,
        mean_gap_s: float = 2.0,
        direction: Any = None,
    ) -> None:
        super().__init__(bound, components)
        self.gust_duration_s = _check_positive("gust_duration_s", gust_duration_s)
        self.mean_gap_s = _check_positive("mean_gap_s", mean_gap_s)
        dim = self.dim
        fixed = None if direction is None else _unit_direction(direction, dim, np.random.default_rng(seed))

        def draw(rng: np.random.Generator, count: int) -> np.ndarray:
            # Columns: gap before the gust [s], unit direction (dim).
            gaps = rng.exponential(self.mean_gap_s, (count, 1))
            dirs = random_unit_vectors(rng, count, dim)
            if fixed is not None:
                dirs[:] = fixed
            return np.hstack([gaps, dirs])

        self._gusts = _SeededSequence(seed, draw)
        self._starts = np.empty(0)

    def gust_starts(self, until_s: float) -> np.ndarray:
        """Return the start times [s] of all gusts beginning at or before until_s (and at least one more)."""
        while self._starts.size == 0 or self._starts[-1] <= until_s:
            k = 2 * max(self._starts.size, 64) - 1
            rows = self._gusts.upto(k)
            self._starts = np.cumsum(rows[:, 0]) + self.gust_duration_s * np.arange(k + 1)
        return self._starts

    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        starts = self.gust_starts(t)
        i = int(np.searchsorted(starts, t, side="right")) - 1
        if i < 0:
            return
        tau = t - starts[i]
        if tau >= self.gust_duration_s:
            return
        shape = 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / self.gust_duration_s))
        w[self.indices] = self.bound * shape * self._gusts[i][1:]


class AdversarialDisturbance(Disturbance):
    """|w| = W on the velocity derivatives, opposing the motion toward the active target.

    ``w[3:6] = -W (target - p) / ||target - p||``. With ``all`` components the whole
    budget still goes on the velocity derivatives (the most harmful use of it).
    Zero when no target is given or the vehicle is on the target (within 1e-9 m).
    """

    profile = "adversarial"

    def _fill(self, t: float, x: np.ndarray | None, target: np.ndarray | None, w: np.ndarray) -> None:
        if target is None:
            return
        if x is None:
            raise ValueError("the adversarial disturbance needs the state x")
        to_target = np.asarray(target, dtype=float).reshape(3) - np.asarray(x, dtype=float)[0:3]
        distance_m = float(np.linalg.norm(to_target))
        if not math.isfinite(distance_m) or distance_m < 1e-9:
            return
        w[VELOCITY_SLICE] = -self.bound * to_target / distance_m


_PROFILE_KWARGS: dict[str, tuple[type[Disturbance], tuple[str, ...]]] = {
    "none": (NoDisturbance, ()),
    "constant": (ConstantDisturbance, ("seed", "direction")),
    "random": (RandomDisturbance, ("seed", "resample_period_s")),
    "sinusoid": (SinusoidDisturbance, ("seed", "frequency_hz", "phase_rad", "direction", "rotating")),
    "gust": (GustDisturbance, ("seed", "gust_duration_s", "mean_gap_s", "direction")),
    "adversarial": (AdversarialDisturbance, ()),
}
_ALL_KWARGS = frozenset(name for _, names in _PROFILE_KWARGS.values() for name in names)


def make_disturbance(
    profile: str,
    bound: float,
    components: str = "all",
    seed: int = 0,
    resample_period_s: float = 0.5,
    **kw: Any,
) -> Disturbance:
    """Build a disturbance generator by profile name.

    Parameters
    ----------
    profile : {"none", "constant", "random", "sinusoid", "gust", "adversarial"}
    bound : float
        W >= 0, the bound on ``||w(t)||_2``.
    components : {"all", "translational"}
    seed : int
        Seed of ``numpy.random.default_rng`` (profiles that draw anything).
    resample_period_s : float
        Period of the ``random`` profile [s].
    **kw
        Profile options: ``direction``, ``frequency_hz``, ``phase_rad``,
        ``rotating``, ``gust_duration_s``, ``mean_gap_s``. Options of other
        profiles are accepted and ignored, so one config block serves every profile.

    Returns
    -------
    Disturbance

    Raises
    ------
    ValueError
        On an unknown profile, components or option, or a negative or non-finite bound.
    """
    if profile not in _PROFILE_KWARGS:
        raise ValueError(f"unknown disturbance profile {profile!r}; expected one of {list(PROFILES)}")
    unknown = set(kw) - _ALL_KWARGS
    if unknown:
        raise ValueError(f"unknown disturbance options {sorted(unknown)}; known: {sorted(_ALL_KWARGS)}")
    _check_bound(bound)
    _check_components(components)
    _check_positive("resample_period_s", resample_period_s)
    cls, names = _PROFILE_KWARGS[profile]
    given = {"seed": int(seed), "resample_period_s": resample_period_s, **kw}
    return cls(bound, components, **{name: given[name] for name in names if name in given})


def disturbance_from_settings(settings: DisturbanceSettings) -> Disturbance:
    """Build the disturbance a ``disturbance`` parameter block describes (the one parser of that block).

    The plant node, ``plant_from_config`` and the in-process tools all build
    their disturbance here, so one config gives one disturbance everywhere.

    Raises
    ------
    ConfigError
        On a value make_disturbance refuses.
    """
    values = dataclasses.asdict(settings)
    head = [values.pop(k) for k in ("profile", "bound", "components", "seed", "resample_period_s")]
    try:
        return make_disturbance(*head, **values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"plant disturbance: {exc}") from exc
