"""Fault injection of the plant: lose, delay and corrupt odometry, lose setpoints (all off by default).

Pure logic, no ROS: the plant node asks :class:`OdometryFaults` what to publish
for each measurement and :class:`SetpointFaults` whether an incoming setpoint
gets through. Times are the plant's simulated time [s] (``Plant.time_s``), so a
window means the same instant of a mission in both clock modes.

Windows come as a flat list of pairs ``[start_s, end_s, start_s, end_s, ...]``
(a ROS parameter cannot hold a list of lists); a window covers
``start_s <= t < end_s`` and ``[0, 0]`` (the default) is none.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from vhmpc_ros.core.params import NX

NOISE_SLICES = (slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12))  # position, velocity, attitude, rates


def windows_from_flat(values: Sequence[float], name: str) -> tuple[tuple[float, float], ...]:
    """Return the windows ((start_s, end_s), ...) of a flat list of pairs; [0, 0] pairs are dropped.

    Raises
    ------
    ValueError
        An odd count, a non-finite value or a window that ends before it starts.
    """
    flat = [float(v) for v in values]
    if len(flat) % 2:
        raise ValueError(f"{name} must be pairs [start_s, end_s, ...], got {len(flat)} numbers")
    windows = []
    for start, end in zip(flat[0::2], flat[1::2]):
        if not (math.isfinite(start) and math.isfinite(end)) or end < start:
            raise ValueError(f"{name}: window [{start}, {end}] must be finite with end >= start")
        if end > start:
            windows.append((start, end))
    return tuple(windows)


def in_windows(t_s: float, windows: tuple[tuple[float, float], ...]) -> bool:
    """Return whether t_s [s] falls in one of the windows."""
    return any(start <= t_s < end for start, end in windows)


@dataclasses.dataclass(frozen=True)
class SetpointFaults:
    """Incoming setpoints lost in the given windows of simulated time."""

    drop_windows: tuple[tuple[float, float], ...] = ()

    def dropped(self, t_s: float) -> bool:
        """Return whether a setpoint arriving at plant time t_s [s] is lost."""
        return in_windows(t_s, self.drop_windows)

    @property
    def active(self) -> bool:
        """Return whether any setpoint fault is configured."""
        return bool(self.drop_windows)


class OdometryFaults:
    """Odometry lost in windows, delayed by a fixed time, and corrupted by seeded Gaussian noise.

    Parameters
    ----------
    drop_windows : windows of simulated time [s] in which measurements are lost.
    delay_s : every measurement is published this much later [s], with its own stamp.
    noise_std : (4,) standard deviations of the noise on position [m], velocity [m/s],
        Euler angles [rad] and body rates [rad/s].
    seed : seed of the noise generator.
    """

    def __init__(
        self,
        drop_windows: tuple[tuple[float, float], ...] = (),
        delay_s: float = 0.0,
        noise_std: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
        seed: int = 0,
    ) -> None:
        std = np.asarray(noise_std, dtype=float).reshape(-1)
        if std.shape != (4,) or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise ValueError(f"odometry noise_std must be 4 finite numbers >= 0, got {list(noise_std)!r}")
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ValueError(f"odometry delay_s must be finite and >= 0, got {delay_s!r}")
        self.drop_windows = drop_windows
        self.delay_s = float(delay_s)
        self._std = np.concatenate([np.full(3, s) for s in std])
        self._rng = np.random.default_rng(seed)
        self._queue: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self.dropped = 0  # measurements lost in windows

    @property
    def active(self) -> bool:
        """Return whether any odometry fault is configured."""
        return bool(self.drop_windows) or self.delay_s > 0 or bool(np.any(self._std > 0))

    def describe(self) -> str:
        """Return the configured faults in words (for the node's start-up line)."""
        std = [float(self._std[i]) for i in (0, 3, 6, 9)]
        return f"drop {list(self.drop_windows)}, delay {self.delay_s:g} s, noise std {std}"

    def dropping(self, t_s: float) -> bool:
        """Return whether a measurement taken at t_s [s] is lost."""
        return in_windows(t_s, self.drop_windows)

    def measure(self, t_s: float, x: np.ndarray) -> list[tuple[float, np.ndarray]]:
        """Measure state x (12,) at t_s [s]; return the (stamp_s, state) pairs due now, oldest first."""
        if self.dropping(t_s):
            self.dropped += 1
        else:
            noisy = np.asarray(x, dtype=float).copy()
            if np.any(self._std > 0):
                noisy += self._std * self._rng.standard_normal(NX)
            self._queue.append((float(t_s), noisy))
        due = []
        while self._queue and self._queue[0][0] + self.delay_s <= t_s + 1e-9:
            due.append(self._queue.popleft())
        return due
