"""Transport delay between planner and vehicle, accounted for with the messages' stamps (no ROS).

Odometry says when it was measured and a setpoint says when it applies. The planner
measures how old odometry is when it arrives (:class:`LinkDelayEstimate`), assumes the
way back is as slow (a symmetric link), and computes each setpoint for the time it
will reach the vehicle: ``t_apply = now + lead``, from the state predicted from the
measurement to ``t_apply`` under the commands flown meanwhile (:func:`predict_state`).
The vehicle holds stamped setpoints until their time and applies the newest whose
stamp is due (:class:`SetpointSchedule`), so a setpoint sent ahead is applied neither
early nor late, and one that arrives late is applied at once unless a newer one is due.

Both ends read the stamps against their own clock: on two machines the clocks must be
synchronised (PTP or chrony) to well below the cycle period.
"""

from __future__ import annotations

import bisect
import collections
import math
from collections.abc import Callable

import numpy as np

from vhmpc_ros.core.model import rk4_step
from vhmpc_ros.core.params import NU, VehicleParams

PREDICTION_STEP_S = 0.01  # each command is held this long in the prediction (the plant's 100 Hz)


def predict_state(
    command: Callable[[float, np.ndarray], np.ndarray],
    vehicle: VehicleParams,
    x: np.ndarray,
    t_from_s: float,
    t_to_s: float,
    max_step_s: float = PREDICTION_STEP_S,
) -> np.ndarray:
    """Integrate the nominal model from x over [t_from, t_to] under the commands of a law.

    Parameters
    ----------
    command : callable (t [s], x (12,)) -> u (4,)
        The input law flown meanwhile (it must not change anything when called).
    vehicle : VehicleParams
        Nominal vehicle.
    x : (12,) array
        Measured state at ``t_from_s``.
    t_from_s, t_to_s : float
        Measurement time and the time to predict to [s].
    max_step_s : float
        Longest time one command is held (one RK4 step each).

    Returns
    -------
    (12,) array
        The predicted state; ``x`` itself if the interval is empty or not finite, or the
        prediction is not finite.
    """
    x = np.asarray(x, dtype=float)
    span = t_to_s - t_from_s
    if not (math.isfinite(span) and span > 0 and np.all(np.isfinite(x))):
        return x.copy()
    n = max(1, math.ceil(span / max_step_s - 1e-9))
    h = span / n
    xp, t = x.copy(), t_from_s
    for _ in range(n):
        u = np.asarray(command(t, xp), dtype=float)
        if u.shape != (NU,) or not np.all(np.isfinite(u)):
            return x.copy()
        xp = rk4_step(xp, u, h, vehicle)
        t += h
    return xp if np.all(np.isfinite(xp)) else x.copy()


class SentSetpoints:
    """The setpoints sent, by the time they apply: what the vehicle flies until a new one is due.

    The prediction from a measurement to the apply time of the next setpoint uses these
    (held like the vehicle holds them) where they exist, and the law after the newest,
    so a new plan or a feedback correction is not assumed to have acted before it
    can reach the vehicle.

    Parameters
    ----------
    horizon_s : float
        Setpoints older than this behind the newest are forgotten [s].
    """

    def __init__(self, horizon_s: float = 2.0) -> None:
        self.horizon_s = horizon_s
        self._stamps: list[float] = []
        self._inputs: list[np.ndarray] = []

    def record(self, stamp_s: float, u: np.ndarray) -> None:
        """Remember that u applies from ``stamp_s`` [s] (a stamp not after the newest replaces from there)."""
        k = bisect.bisect_left(self._stamps, stamp_s)
        del self._stamps[k:], self._inputs[k:]
        self._stamps.append(float(stamp_s))
        self._inputs.append(np.array(u, dtype=float))
        old = bisect.bisect_left(self._stamps, stamp_s - self.horizon_s)
        if old > 0:
            del self._stamps[:old], self._inputs[:old]

    def forget(self) -> None:
        """Forget every setpoint sent (the vehicle did not fly them): predictions use the law alone."""
        self._stamps.clear()
        self._inputs.clear()

    @property
    def newest_stamp_s(self) -> float:
        """Return the apply time of the newest setpoint sent (-inf before any) [s]."""
        return self._stamps[-1] if self._stamps else -math.inf

    def held_at(self, t_s: float) -> np.ndarray | None:
        """Return the setpoint the vehicle holds at t (the newest stamped <= t), or None."""
        k = bisect.bisect_right(self._stamps, t_s + 1e-9)
        return self._inputs[k - 1] if k > 0 else None

    def then(
        self, law: Callable[[float, np.ndarray], np.ndarray], period_s: float
    ) -> Callable[[float, np.ndarray], np.ndarray]:
        """Return the command of the prediction: the setpoints sent while they last, the law after.

        ``period_s`` is how long the newest one is held before the law takes over.
        """
        newest = self.newest_stamp_s

        def command(t_s: float, x: np.ndarray) -> np.ndarray:
            if t_s < newest + period_s - 1e-9:
                u = self.held_at(t_s)
                if u is not None:
                    return u
            return law(t_s, x)

        return command


class LinkDelayEstimate:
    """How old odometry is on arrival (median over a window), and the setpoints' lead from it.

    Parameters
    ----------
    window : int
        Arrivals the median is taken over.
    margin_s : float
        Added to the one-way estimate: the jitter the lead absorbs [s].
    max_lead_s : float
        The lead never exceeds this [s] (a link slower than that is beyond compensation).
    """

    def __init__(self, window: int = 50, margin_s: float = 0.01, max_lead_s: float = 0.3) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not (math.isfinite(margin_s) and margin_s >= 0 and math.isfinite(max_lead_s) and max_lead_s >= 0):
            raise ValueError(f"margin_s and max_lead_s must be finite and >= 0, got {margin_s}, {max_lead_s}")
        self.margin_s = margin_s
        self.max_lead_s = max_lead_s
        self._ages: collections.deque[float] = collections.deque(maxlen=window)

    def observe(self, stamp_s: float, arrival_s: float) -> None:
        """Record one message measured at ``stamp_s`` and received at ``arrival_s`` [s]."""
        age = arrival_s - stamp_s
        if math.isfinite(age):
            self._ages.append(max(age, 0.0))  # a clock a little ahead reads as no delay

    @property
    def samples(self) -> int:
        """Return how many arrivals the estimate holds."""
        return len(self._ages)

    def one_way_s(self) -> float:
        """Return the median age of odometry on arrival [s] (0 before any)."""
        return float(np.median(self._ages)) if self._ages else 0.0

    def lead_s(self) -> float:
        """Return how far ahead of now a setpoint is stamped: the one-way delay plus the margin, capped."""
        if not self._ages:
            return 0.0
        return min(self.one_way_s() + self.margin_s, self.max_lead_s)


class SetpointSchedule:
    """Stamped setpoints held until their time; the newest one that is due is applied.

    A planner may send a schedule at once (the setpoints of the next few steps, stamped
    at their times); a setpoint replaces every waiting one stamped at or after it, as the
    planner's own record of what was sent does (:meth:`SentSetpoints.record`): the
    newer message was computed from newer odometry.

    Parameters
    ----------
    max_ahead_s : float
        A setpoint stamped further ahead than this is refused (a clock gone wrong) [s].
    capacity : int
        At most this many setpoints wait; the latest-stamped ones are kept.
    """

    def __init__(self, max_ahead_s: float = 1.0, capacity: int = 256) -> None:
        self.max_ahead_s = max_ahead_s
        self.capacity = capacity
        self._stamps: list[float] = []
        self._inputs: list[np.ndarray] = []
        self.received = 0
        self.late = 0  # arrived after their stamp (applied at once unless a newer one was due)
        self.superseded = 0  # never applied: a newer one became due first
        self.refused = 0  # non-finite, or stamped too far ahead
        self.newest_stamp_s = -math.inf
        self.current: tuple[float, np.ndarray] | None = None  # the setpoint being applied

    def push(self, stamp_s: float, u: np.ndarray, now_s: float) -> bool:
        """Add a setpoint for time ``stamp_s``; return False when it is refused."""
        u = np.asarray(u, dtype=float)
        if not (math.isfinite(stamp_s) and u.shape == (NU,) and np.all(np.isfinite(u))):
            self.refused += 1
            return False
        if stamp_s > now_s + self.max_ahead_s:
            self.refused += 1
            return False
        self.received += 1
        if stamp_s <= now_s:
            self.late += 1
        if self.current is not None and stamp_s <= self.current[0]:
            self.superseded += 1  # older than the one applied already: out of order, useless
            return True
        k = bisect.bisect_left(self._stamps, stamp_s)
        self.superseded += len(self._stamps) - k  # from an older schedule: the newer message wins
        del self._stamps[k:], self._inputs[k:]
        self._stamps.append(stamp_s)
        self._inputs.append(u.copy())
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._inputs[0]
            self.superseded += 1
        self.newest_stamp_s = max(self.newest_stamp_s, stamp_s)
        return True

    def due(self, now_s: float) -> tuple[float, np.ndarray] | None:
        """Return (stamp, u) of the setpoint to apply now: the newest with stamp <= now.

        It stays the current one until a newer one is due; None before any is due.
        """
        k = bisect.bisect_right(self._stamps, now_s)
        if k > 0:
            self.superseded += k - 1
            self.current = (self._stamps[k - 1], self._inputs[k - 1])
            del self._stamps[:k], self._inputs[:k]
        return self.current

    @property
    def waiting(self) -> int:
        """Return how many setpoints wait for their time."""
        return len(self._stamps)
