"""A multi-phase LGL polynomial trajectory: states and controls as functions of time."""

from __future__ import annotations

import dataclasses

import numpy as np

from vhmpc_ros.core.lgl import barycentric_weights, interpolate, lgl_nodes


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """States and controls at the LGL nodes of consecutive phases, from time t0.

    Phase k spans [t0 + cumsum(durations)[k-1], t0 + cumsum(durations)[k]]; its
    N+1 nodes are the LGL points mapped there (eq. 3.8). Adjacent phases share the
    knot state (double Lobatto point), while their controls may differ there.
    """

    t0_s: float
    durations_s: np.ndarray  # (K,)
    states: np.ndarray  # (K, N+1, 12)
    controls: np.ndarray  # (K, N+1, 4)

    @property
    def n_phases(self) -> int:
        """Return the number of phases K."""
        return int(self.durations_s.shape[0])

    @property
    def nodes_per_phase(self) -> int:
        """Return N, the polynomial degree of each phase."""
        return int(self.states.shape[1] - 1)

    @property
    def tau(self) -> np.ndarray:
        """Return the LGL nodes on [-1, 1]."""
        return lgl_nodes(self.nodes_per_phase)

    @property
    def knot_times_s(self) -> np.ndarray:
        """Return the K+1 absolute phase boundary times."""
        return self.t0_s + np.concatenate([[0.0], np.cumsum(self.durations_s)])

    @property
    def end_time_s(self) -> float:
        """Return the absolute time at which the last phase ends."""
        return float(self.t0_s + np.sum(self.durations_s))

    def node_times_s(self) -> np.ndarray:
        """Return the absolute times of every node, shape (K, N+1)."""
        knots = self.knot_times_s
        half = 0.5 * self.durations_s[:, None]
        return knots[:-1, None] + half * (self.tau[None, :] + 1.0)

    def phase_index(self, t_s: float) -> int:
        """Return the phase containing time t (clamped to the first/last phase)."""
        knots = self.knot_times_s
        k = int(np.searchsorted(knots, t_s, side="right") - 1)
        return min(max(k, 0), self.n_phases - 1)

    def _eval(self, table: np.ndarray, t_s: float) -> np.ndarray:
        k = self.phase_index(t_s)
        knots = self.knot_times_s
        # Clamp inside the phase: never evaluate a polynomial outside its interval.
        t = min(max(t_s, knots[k]), knots[k + 1])
        dur = self.durations_s[k]
        tau_q = 2.0 * (t - knots[k]) / dur - 1.0 if dur > 0 else -1.0
        nodes = self.tau
        return interpolate(nodes, table[k], float(tau_q), weights=_bary(self.nodes_per_phase))

    def state_at(self, t_s: float) -> np.ndarray:
        """Return the planned state x*(t), shape (12,)."""
        return self._eval(self.states, t_s)

    def control_at(self, t_s: float) -> np.ndarray:
        """Return the planned control u*(t), shape (4,)."""
        return self._eval(self.controls, t_s)

    def sample(self, n_per_phase: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (times (M,), states (M, 12), controls (M, 4)) sampled densely per phase."""
        times, xs, us = [], [], []
        knots = self.knot_times_s
        for k in range(self.n_phases):
            ts = np.linspace(knots[k], knots[k + 1], n_per_phase, endpoint=(k == self.n_phases - 1))
            tau_q = np.clip(2.0 * (ts - knots[k]) / max(self.durations_s[k], 1e-12) - 1.0, -1.0, 1.0)
            w = _bary(self.nodes_per_phase)
            times.append(ts)
            xs.append(interpolate(self.tau, self.states[k], tau_q, weights=w))
            us.append(interpolate(self.tau, self.controls[k], tau_q, weights=w))
        return np.concatenate(times), np.vstack(xs), np.vstack(us)

    def shifted(self, t_new_s: float) -> Trajectory:
        """Return the part of this plan after t_new, re-interpolated on fresh LGL grids.

        Phases that end before t_new are dropped; the active phase is cut at t_new and
        its remainder re-sampled at the LGL nodes of its shorter interval.
        """
        knots = self.knot_times_s
        k = self.phase_index(t_new_s)
        t_new = min(max(t_new_s, knots[k]), knots[k + 1])
        remaining = knots[k + 1] - t_new
        durations = self.durations_s[k:].copy()
        durations[0] = max(remaining, 0.0)
        states = self.states[k:].copy()
        controls = self.controls[k:].copy()
        tau = self.tau
        if durations[0] > 0:
            t_nodes = t_new + 0.5 * durations[0] * (tau + 1.0)
            tau_old = 2.0 * (t_nodes - knots[k]) / self.durations_s[k] - 1.0
            w = _bary(self.nodes_per_phase)
            states[0] = interpolate(tau, self.states[k], np.clip(tau_old, -1, 1), weights=w)
            controls[0] = interpolate(tau, self.controls[k], np.clip(tau_old, -1, 1), weights=w)
        return Trajectory(t_new, durations, states, controls)


_BARY_CACHE: dict[int, np.ndarray] = {}


def _bary(n: int) -> np.ndarray:
    w = _BARY_CACHE.get(n)
    if w is None:
        w = barycentric_weights(lgl_nodes(n))
        _BARY_CACHE[n] = w
    return w
