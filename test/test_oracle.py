"""The tests' flight judge (``oracle.py``) on paths whose answers are known in closed form."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from oracle import (
    assert_commands_within_bounds,
    assert_flown_within_tilt,
    assert_plan_within_bounds,
    closest_approach,
    judge,
)
from vhmpc_ros.core.params import Limits, Mission

LIMITS = Limits()


def _line(t_s: np.ndarray, p0: np.ndarray, v: np.ndarray) -> np.ndarray:
    x = np.zeros((len(t_s), 12))
    x[:, 0:3] = p0 + t_s[:, None] * v
    x[:, 3:6] = v
    return x


def _circle(t_s: np.ndarray, radius_m: float, omega_radps: float) -> np.ndarray:
    x = np.zeros((len(t_s), 12))
    a = omega_radps * t_s
    x[:, 0], x[:, 1] = radius_m * np.cos(a), radius_m * np.sin(a)
    x[:, 3], x[:, 4] = -radius_m * omega_radps * np.sin(a), radius_m * omega_radps * np.cos(a)
    return x


def test_oracle_shares_no_code_with_the_controller() -> None:
    tree = ast.parse((Path(__file__).parent / "oracle.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any("controller" in m or "simulation" in m or "planning" in m for m in imported), imported


def test_closest_approach_of_a_straight_flight_is_the_perpendicular_distance() -> None:
    t = np.arange(0.0, 10.0, 0.7)  # coarse samples: the answer lies between two of them
    x = _line(t, np.array([0.0, 0.3, 1.0]), np.array([1.0, 0.0, 0.0]))
    d, when = closest_approach(t, x, np.array([5.0, 0.0, 1.0]))
    assert d == pytest.approx(0.3, abs=1e-9)
    assert when == pytest.approx(5.0, abs=1e-9)


def test_entry_time_is_where_the_path_enters_the_ball() -> None:
    t = np.arange(0.0, 10.0, 0.7)
    x = _line(t, np.array([0.0, 0.3, 1.0]), np.array([1.0, 0.0, 0.0]))
    mission = Mission(np.array([[5.0, 0.0, 1.0]]), np.array([20.0, 0.0, 1.0]))
    verdict = judge(t, x, mission, rho_m=0.5, capture_speed_mps=0.5)
    assert verdict.passed == [True]
    # sqrt((x - 5)^2 + 0.3^2) = 0.5 at x = 4.6, reached at t = 4.6 s.
    assert verdict.passages[0].entry_time_s == pytest.approx(4.6, abs=1e-9)
    assert verdict.closest_m == [pytest.approx(0.3, abs=1e-9)]
    assert verdict.capture_time_s is None and not verdict.success


def test_a_curved_path_passes_where_its_chords_miss() -> None:
    """A circle sampled every 0.5 rad: the waypoint sits on the arc, 0.16 m from the chord."""
    radius, omega = 5.0, 1.0
    t = np.arange(0.0, 3.0, 0.5)
    x = _circle(t, radius, omega)
    w = radius * np.array([math.cos(0.25), math.sin(0.25), 0.0])  # between the samples at 0 and 0.5
    chord_mid = 0.5 * (x[0, 0:3] + x[1, 0:3])
    assert np.linalg.norm(chord_mid - w) > 0.1  # a straight segment misses by 0.16 m ...
    d, when = closest_approach(t, x, w)
    assert d < 5e-3  # ... the continuous path goes through it (cubic vs. circle: < 5 mm)
    assert when == pytest.approx(0.25, abs=0.01)


def test_waypoints_count_only_in_order() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    x = _line(t, np.zeros(3), np.array([1.0, 0.0, 0.0]))
    backwards = Mission(np.array([[8.0, 0.0, 0.0], [2.0, 0.0, 0.0]]), np.array([9.0, 0.0, 0.0]))
    verdict = judge(t, x, backwards, rho_m=0.5, capture_speed_mps=0.5)
    assert verdict.passed == [True, False]
    assert verdict.closest_m[1] > 5.0  # after passing (8, 0, 0) the path never returns to x = 2


def test_capture_needs_the_rest_point_near_and_slow() -> None:
    t = np.arange(0.0, 6.0, 0.01)
    x = np.zeros((len(t), 12))
    # Decelerate to rest at x = 4.5 m over 3 s (v = 3 - t), then stay.
    x[:, 0] = np.where(t < 3.0, 3.0 * t - 0.5 * t**2, 4.5)
    x[:, 3] = np.where(t < 3.0, 3.0 - t, 0.0)
    mission = Mission(np.zeros((0, 3)), np.array([4.5, 0.0, 0.0]))
    verdict = judge(t, x, mission, rho_m=0.5, capture_speed_mps=0.5)
    # Near from x >= 4.0 (t = 2.0 s), slow from v <= 0.5 (t = 2.5 s).
    assert verdict.capture_time_s == pytest.approx(2.5, abs=0.011)
    assert verdict.success
    fast = judge(t, x, mission, rho_m=0.5, capture_speed_mps=0.0)
    assert fast.capture_time_s == pytest.approx(3.0, abs=0.011)
    far = judge(t, x, Mission(np.zeros((0, 3)), np.array([5.5, 0.0, 0.0])), 0.5, 0.5)
    assert far.capture_time_s is None


def test_bad_samples_are_refused() -> None:
    t = np.array([0.0, 0.1, 0.1])
    with pytest.raises(ValueError, match="increase"):
        judge(t, np.zeros((3, 12)), Mission(np.zeros((0, 3)), np.zeros(3)), 0.5, 0.5)
    x = np.zeros((2, 12))
    x[1, 4] = np.nan
    with pytest.raises(ValueError, match="finite"):
        judge(np.array([0.0, 0.1]), x, Mission(np.zeros((0, 3)), np.zeros(3)), 0.5, 0.5)


def _plan(tilt_rad: float = 0.0, thrust_n: float = 4.6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    states = np.zeros((2, 6, 12))
    states[..., 7] = tilt_rad
    controls = np.zeros((2, 6, 4))
    controls[..., 0] = thrust_n
    return np.array([1.0, 2.0]), states, controls


def test_plan_bounds_are_checked_at_every_node() -> None:
    assert_plan_within_bounds(*_plan(LIMITS.tilt_max_rad), LIMITS, (0.02, 30.0))
    with pytest.raises(AssertionError, match="tilt"):
        assert_plan_within_bounds(*_plan(LIMITS.tilt_max_rad + 1e-3), LIMITS)
    d, x, u = _plan()
    u[1, 3, 2] = LIMITS.torque_xy_max_nm + 1e-3  # one node of the second phase
    with pytest.raises(AssertionError, match="input box"):
        assert_plan_within_bounds(d, x, u, LIMITS)
    with pytest.raises(AssertionError, match="durations"):
        assert_plan_within_bounds(*_plan(), LIMITS, (0.02, 1.5))
    d, x, u = _plan()
    x[0, 0:2, 6] = LIMITS.tilt_max_rad + 0.1  # measured x0 tilted: node 1 may stay as tilted
    assert_plan_within_bounds(d, x, u, LIMITS)
    x[0, 1, 6] = LIMITS.tilt_max_rad + 0.2
    with pytest.raises(AssertionError, match="node 1"):
        assert_plan_within_bounds(d, x, u, LIMITS)
    x[0, 1, 6] = 0.0
    x[0, 2, 6] = LIMITS.tilt_max_rad + 0.1  # node 2 is held to the bound
    with pytest.raises(AssertionError, match="tilt"):
        assert_plan_within_bounds(d, x, u, LIMITS)


def test_command_and_flown_tilt_bounds() -> None:
    lower, upper = LIMITS.input_bounds()
    assert_commands_within_bounds(np.vstack([lower, upper]), LIMITS)
    with pytest.raises(AssertionError, match="input box"):
        assert_commands_within_bounds(np.vstack([lower, upper + [0, 0, 0, 1e-9]]), LIMITS)
    with pytest.raises(AssertionError, match="non-finite"):
        assert_commands_within_bounds(np.array([[np.nan, 0, 0, 0]]), LIMITS)
    x = np.zeros((3, 12))
    x[1, 6] = -(LIMITS.tilt_max_rad + 0.05)
    assert_flown_within_tilt(x, LIMITS, margin_rad=0.05 + 1e-12)
    with pytest.raises(AssertionError, match="tilted"):
        assert_flown_within_tilt(x, LIMITS, margin_rad=0.04)
