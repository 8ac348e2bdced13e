"""The planner's own brake (no plan to fly) from fast and tilted states: upright, and at rest.

The brake is the hover LQR of ``CommandLaw`` with ``braking_reference``; the plant is the
simulated vehicle with no disturbance, so what is judged is the law alone.
"""

from __future__ import annotations

import numpy as np
import pytest

from oracle import max_tilt_rad
from sim_plant.plant import plant_from_config
from vhmpc_ros.core.controller import BRAKE_SPEED_ERROR_MPS, VhMpc, brake_state, braking_reference
from vhmpc_ros.core.params import NX, load_config

CFG = load_config()
PERIOD_S = 0.01
DURATION_S = 8.0


def state(pos, vel, att=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.array([*pos, *vel, *att, *rates], float)


# name: (start, largest tilt allowed [rad], largest altitude lost [m])
STARTS = {
    "level at 10 m/s": (state((0, 0, 20), (10, 0, 0)), 0.7, 1.5),
    "8 m/s, pitched 1.1 rad": (state((0, 0, 20), (8, 0, 0), (0.0, 1.1, 0.0)), 1.15, 1.5),
    "diagonal 7 m/s, rolling": (state((0, 0, 20), (7, 7, 0), (0.5, -0.5, 0.0), (1, 1, 0)), 0.6, 1.5),
    "thesis-like, at the tilt bound": (state((0, 0, 20), (6, 6, 6), (-1.2, 1.2, 0.0), (2, 2, 0)), 1.25, 0.5),
    "diving at 8 m/s": (state((0, 0, 20), (3, 0, -8), (0.0, 0.8, 0.0)), 0.85, 4.0),
    "spinning at 4.9": (state((5, 5, 8), (3, 3, -2), (-0.48, 0.54, 0.1), (0.16, -4.87, 0.35)), 0.6, 1.0),
}


def brake_flight(x0: np.ndarray) -> np.ndarray:
    """Fly the planner's brake from x0 for DURATION_S; return the states (n, 12)."""
    law = VhMpc(CFG).command_law()
    assert not law.tracking and law.hold_state is None  # no mission: the law brakes
    plant = plant_from_config(CFG, x0=x0)
    states = [plant.state]
    for i in range(round(DURATION_S / PERIOD_S)):
        u = law.command(i * PERIOD_S, plant.state)
        assert np.all(np.isfinite(u))
        states.append(plant.advance(u, PERIOD_S))
    return np.array(states)


@pytest.mark.parametrize("name", list(STARTS))
def test_the_brake_stays_upright_and_comes_to_rest(name: str) -> None:
    x0, tilt_max_rad, drop_max_m = STARTS[name]
    flown = brake_flight(x0)
    assert max_tilt_rad(flown) <= tilt_max_rad, name
    assert x0[2] - np.min(flown[:, 2]) <= drop_max_m, name
    final = flown[-1]
    assert np.linalg.norm(final[3:6]) < 0.05 and np.max(np.abs(final[6:8])) < 0.01, final
    assert np.max(np.abs(final[9:12])) < 0.05, final


def test_the_full_velocity_error_turns_a_fast_vehicle_over() -> None:
    """Why the error is capped: braking toward rest at once pitches a 10 m/s vehicle past 90 deg."""
    x0 = STARTS["level at 10 m/s"][0]
    law = VhMpc(CFG).command_law()
    plant = plant_from_config(CFG, x0=x0)
    tilts = []
    for _ in range(300):
        u = law.hover_feedback.command(law.hover_u, brake_state(plant.state), plant.state)
        tilts.append(max_tilt_rad(plant.advance(u, PERIOD_S)))
    assert max(tilts) > np.pi / 2  # measured 2.59 rad


def test_the_braking_reference_caps_the_velocity_error_only() -> None:
    x = state((1, 2, 3), (6, 8, 0), (0.3, -0.2, 0.7), (1, 2, 3))
    ref = braking_reference(x)
    np.testing.assert_array_equal(ref[[0, 1, 2, 8]], [1, 2, 3, 0.7])
    np.testing.assert_array_equal(ref[[6, 7, 9, 10, 11]], np.zeros(5))
    np.testing.assert_allclose(np.linalg.norm(x[3:6] - ref[3:6]), BRAKE_SPEED_ERROR_MPS)
    np.testing.assert_allclose(ref[3:6], [4.8, 6.4, 0.0])  # along the velocity
    slow = state((1, 2, 3), (1.0, 0.5, -0.5))
    np.testing.assert_array_equal(braking_reference(slow), brake_state(slow))
    assert braking_reference(slow).shape == (NX,)
