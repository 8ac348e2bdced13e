"""The plant's failsafe in-process: recovery from hard states with the plant's own RK4, and fault logic.

Every recovery is judged by the safety issue's limits, computed here from the
state at the engagement (v_z, v_h, a = F_max / m - g): no flip, tilt <= 30 deg
from 1.5 s on (later for tumbling states, stated per case), altitude loss <=
1 m + v_z^2 / (2 a) + 0.5 s |v_z| when descending (1 m otherwise), horizontal
distance <= 2 m + v_h^2 / (2 g) + 0.5 s v_h, at rest (speed < 0.3 m/s, rates
< 0.2 rad/s) within 5 s. A failsafe that only holds hover thrust fails all of
the moving and tilted cases.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_plant.failsafe import Failsafe, FailsafeGains, FailsafePhase, fly_failsafe, tilt_rad
from sim_plant.faults import OdometryFaults, SetpointFaults, in_windows, windows_from_flat
from sim_plant.plant import Plant
from vhmpc_ros.core.params import load_config

CFG = load_config()
VP, LIM = CFG.vehicle, CFG.limits
G = VP.gravity_mps2
A_UP = LIM.thrust_max_n / VP.mass_kg - G


def _state(z: float = 50.0, **kw: float) -> np.ndarray:
    x = np.zeros(12)
    x[2] = z
    names = ("vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
    for k, v in kw.items():
        x[3 + names.index(k)] = v
    return x


def _fly(
    x0: np.ndarray, duration_s: float = 7.0, action: str = "hold"
) -> tuple[np.ndarray, np.ndarray, Failsafe]:
    plant = Plant(VP, LIM, x0=x0)
    failsafe = Failsafe(plant.vehicle, LIM, action)
    path = fly_failsafe(plant, failsafe, duration_s)
    return path.times_s, path.states, failsafe


def _time_to_rest(t: np.ndarray, x: np.ndarray) -> float:
    moving = (np.linalg.norm(x[:, 3:6], axis=1) >= 0.3) | (np.linalg.norm(x[:, 9:12], axis=1) >= 0.2)
    assert not moving[-1], "not at rest at the end"
    idx = np.nonzero(moving)[0]
    return float(t[idx[-1] + 1]) if idx.size else 0.0


def _tilt_deg(x: np.ndarray) -> np.ndarray:
    # The test's own tilt: angle of the body z axis (third column of Rz Ry Rx) from the world z axis.
    return np.degrees(np.arccos(np.clip(np.cos(x[:, 6]) * np.cos(x[:, 7]), -1, 1)))


# (name, state, time after which the tilt is <= 30 deg [s], altitude-loss and horizontal bounds [m] where
# they differ from the kill limits). States a planner cut off mid-mission can reach (tilt below 90 deg,
# rates of a few rad/s, the kill sweep's) meet the kill limits. The others go beyond: inverted, or
# spinning at 25-33 rad/s, or tilted 57 deg at 18 m/s; their bounds are the measured figure + ~20 %
# (measured: 131 deg 2.99 m away; inverted at rest 1.03 m lost; 33 rad/s spin 2.53 m lost, 2.77 m away,
# 28.7 deg at 1.5 s; 18 m/s falling at 57 deg 9.94 m away, the 1 / cos thrust braking the fall first).
HARD = [
    ("tilted 131 deg at 13.9 rad/s, falling 10 m/s", _state(phi=math.radians(131), p=13.9, vz=-10.0), 1.5,
     None, 3.5),
    ("inverted at rest", _state(phi=math.pi - 0.01), 1.5, 1.3, None),
    ("inverted, rolling and pitching, moving", _state(phi=math.pi - 0.01, p=-10.0, q=5.0, vx=5.0), 1.5,
     None, None),
    ("spinning 33 rad/s about x", _state(p=33.0), 2.5, 3.0, 3.3),
    ("spinning 25 and 20 rad/s about x and y", _state(p=25.0, q=20.0), 1.5, None, None),
    ("falling 18 m/s", _state(vz=-18.0), 1.5, None, None),
    ("falling 18 m/s tilted 57 deg, rolling", _state(vz=-18.0, phi=1.0, p=5.0), 1.5, None, 11.5),
    ("pitched 63 deg, 8 m/s forward, falling 13 m/s", _state(vx=8.0, vz=-13.0, theta=-1.1, q=-7.0), 1.5,
     None, None),
    ("climbing 10 m/s at 9.4 m/s horizontal", _state(vx=8.0, vy=-5.0, vz=10.0), 1.5, None, None),
    ("yawing 10 rad/s", _state(r=10.0), 1.5, None, None),
    # A realtime kill caught the vehicle at 82 deg and 6.4 m/s sideways; here its thrust pushes along the
    # motion while it falls and rolls further: 6.92 m travelled against the 7.29 m limit (8.12 m before
    # the harder arrest braking).
    ("tilted 82 deg along 6.4 m/s sideways, falling 3 m/s", _state(vy=6.4, vz=-3.0, phi=-1.43, p=-3.0), 1.5,
     None, None),
]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "x0", "upright_after_s", "loss_m", "dist_m"), HARD, ids=[h[0] for h in HARD]
)
def test_failsafe_recovers_from_hard_states_within_the_limits(
    name, x0, upright_after_s, loss_m, dist_m
) -> None:
    t, x, failsafe = _fly(x0)
    tilt = _tilt_deg(x)
    vz, vh = x0[5], math.hypot(x0[3], x0[4])
    loss_max = 1.0 + (vz**2 / (2 * A_UP) + 0.5 * abs(vz) if vz < 0 else 0.0)
    dist_max = 2.0 + vh**2 / (2 * G) + 0.5 * vh
    loss_max, dist_max = loss_m or loss_max, dist_m or dist_max
    # No flip, unless the start is past it or its rates cannot be stopped before it at full torque.
    stop_angle_deg = math.degrees(
        np.hypot(x0[9], x0[10]) ** 2 / (2 * LIM.torque_xy_max_nm / VP.inertia_xx_kgm2)
    )
    if tilt[0] + stop_angle_deg < 90:
        assert np.max(tilt) < 90.0
    assert np.max(tilt[t >= upright_after_s]) <= 30.0
    assert x0[2] - np.min(x[:, 2]) <= loss_max
    assert np.max(np.linalg.norm(x[:, 0:2] - x0[0:2], axis=1)) <= dist_max
    rest_s = _time_to_rest(t, x)
    assert rest_s <= 5.0
    assert np.max(tilt[t >= rest_s]) <= 5.0  # level once at rest
    assert failsafe.phase is FailsafePhase.HOLD
    # Holds where it came to rest: the last 2 s stay within 5 cm.
    last = x[t >= t[-1] - 2.0, 0:3]
    assert np.max(np.linalg.norm(last - last[-1], axis=1)) < 0.05


def test_a_tumbling_start_flips_back_upright() -> None:
    t, x, _ = _fly(_state(phi=math.radians(131), p=13.9, vz=-10.0))
    tilt = _tilt_deg(x)
    assert tilt[0] > 90 and np.all(tilt[t >= 1.0] < 60.0)


def test_every_command_respects_the_input_limits_and_inverted_means_no_thrust() -> None:
    lower, upper = LIM.input_bounds()
    failsafe = Failsafe(VP, LIM)
    rng = np.random.default_rng(11)
    for _ in range(2000):
        x = np.concatenate([rng.uniform(-50, 50, 3), rng.uniform(-20, 20, 3), rng.uniform(-3, 3, 2),
                            rng.uniform(-math.pi, math.pi, 1), rng.uniform(-40, 40, 3)])  # fmt: skip
        failsafe.reset()
        u = failsafe.command(x, 0.0)
        assert np.all(np.isfinite(u)) and np.all(u >= lower) and np.all(u <= upper)
        if tilt_rad(x) >= math.pi / 2:
            assert u[0] == LIM.thrust_min_n  # never push an inverted vehicle down
    with pytest.raises(ValueError, match="finite state"):
        failsafe.command(np.full(12, np.nan), 0.0)


def test_large_body_rates_get_the_full_opposing_torque_at_once() -> None:
    failsafe = Failsafe(VP, LIM)
    u = failsafe.command(_state(p=33.0, q=-20.0), 0.0)
    assert u[1] == pytest.approx(-LIM.torque_xy_max_nm) and u[2] == pytest.approx(LIM.torque_xy_max_nm)


def test_a_descent_is_braked_with_full_thrust_and_tilt_compensated() -> None:
    failsafe = Failsafe(VP, LIM)
    assert failsafe.command(_state(vz=-15.0), 0.0)[0] == pytest.approx(LIM.thrust_max_n)
    # Level, at rest: hover thrust; tilted 40 deg at rest: 1 / cos(40 deg) of it.
    assert failsafe.command(_state(), 0.0)[0] == pytest.approx(VP.hover_thrust_n, rel=1e-6)
    failsafe.reset()
    thrust = failsafe.thrust_n(_state(phi=math.radians(40)), np.zeros(3))
    assert thrust == pytest.approx(VP.hover_thrust_n / math.cos(math.radians(40)), rel=1e-6)


def test_land_descends_to_the_ground_altitude_and_stays_at_rest() -> None:
    plant = Plant(VP, LIM, x0=_state(z=3.0, vx=3.0, phi=0.8))
    failsafe = Failsafe(plant.vehicle, LIM, "land", land_speed_mps=0.5, land_altitude_m=0.0)
    path = fly_failsafe(plant, failsafe, 12.0)
    x = path.states
    assert failsafe.phase is FailsafePhase.LANDED
    assert abs(x[-1, 2]) < 0.05 and np.linalg.norm(x[-1, 3:6]) < 0.05
    assert np.min(x[:, 2]) > -0.2  # no undershoot into the ground
    assert np.min(np.diff(x[:, 2])) / (path.times_s[1] - path.times_s[0]) > -0.6  # about 0.5 m/s at most


def test_a_hover_thrust_only_failsafe_would_fail_these_limits() -> None:
    # The limits above are not vacuous: holding hover thrust with no torque loses the vehicle.
    x0 = _state(vx=8.0, vz=-13.0, theta=-1.1, q=-7.0)
    plant = Plant(VP, LIM, x0=x0)
    path = plant.advance_dense(np.array([VP.hover_thrust_n, 0, 0, 0]), 3.0)
    assert np.max(_tilt_deg(path.states)) > 90.0


def test_failsafe_gains_are_validated() -> None:
    with pytest.raises(ValueError, match="tilt_max_rad"):
        FailsafeGains(tilt_max_rad=1.0, arrest_tilt_max_rad=0.8)
    with pytest.raises(ValueError, match="> 0"):
        FailsafeGains(rate_gain_per_s=float("nan"))
    with pytest.raises(ValueError, match="descending_tilt_max_rad"):
        FailsafeGains(descending_tilt_max_rad=1.2)
    with pytest.raises(ValueError, match="descending_tilt_max_rad"):
        FailsafeGains(descending_tilt_max_rad=0.4)
    with pytest.raises(ValueError, match="land_speed"):
        Failsafe(VP, LIM, land_speed_mps=0.0)
    with pytest.raises(ValueError):
        Failsafe(VP, LIM, "circle")


# ---- fault injection logic
def test_windows_parse_pairs_and_reject_bad_ones() -> None:
    assert windows_from_flat([0.0, 0.0], "w") == ()
    assert windows_from_flat([1.0, 2.0, 5.0, 5.5], "w") == ((1.0, 2.0), (5.0, 5.5))
    for bad in ([1.0], [2.0, 1.0], [float("nan"), 1.0]):
        with pytest.raises(ValueError, match="w"):
            windows_from_flat(bad, "w")
    w = ((1.0, 2.0),)
    assert not in_windows(0.999, w) and in_windows(1.0, w) and in_windows(1.999, w) and not in_windows(2.0, w)
    faults = SetpointFaults(w)
    assert faults.active and faults.dropped(1.5) and not faults.dropped(2.5)
    assert not SetpointFaults().active


def test_odometry_drop_delay_and_noise() -> None:
    x = np.arange(12.0)
    off = OdometryFaults()
    assert not off.active
    assert [(t, s.tolist()) for t, s in off.measure(0.3, x)] == [(0.3, x.tolist())]

    drop = OdometryFaults(drop_windows=((1.0, 1.5),))
    out = [drop.measure(0.01 * k, x) for k in range(200)]
    assert sum(len(o) == 0 for o in out) == 50 and drop.dropped == 50

    delay = OdometryFaults(delay_s=0.05)
    stamps = [[t for t, _ in delay.measure(0.01 * k, x)] for k in range(10)]
    assert stamps[:5] == [[]] * 5 and stamps[5] == [0.0] and stamps[9] == [pytest.approx(0.04)]

    std = (0.1, 0.2, 0.01, 0.05)
    a, b = OdometryFaults(noise_std=std, seed=3), OdometryFaults(noise_std=std, seed=3)
    samples = np.array([a.measure(0.01 * k, x)[0][1] - x for k in range(4000)])
    again = np.array([b.measure(0.01 * k, x)[0][1] - x for k in range(4000)])
    np.testing.assert_array_equal(samples, again)  # seeded
    np.testing.assert_allclose(samples.std(axis=0), np.repeat(std, 3), rtol=0.06)
    for bad in ({"noise_std": (0.1, -1.0, 0, 0)}, {"noise_std": (0.1,)}, {"delay_s": -0.1}):
        with pytest.raises(ValueError):
            OdometryFaults(**bad)


def test_a_steady_force_is_estimated_and_cancelled_in_the_hold() -> None:
    # A wind-like constant force (1.5, -1.0, 0.8) m/s^2 and a torque disturbance: the failsafe's estimate
    # of them (from its own state history, as an estimator would) keeps the hold point without drift.
    w = np.zeros(12)
    w[3:6] = (1.5, -1.0, 0.8)
    w[9:12] = (2.0, -1.0, 0.5)  # rad/s^2
    plant = Plant(VP, LIM, x0=_state(z=10.0), disturbance=lambda t, x, target: w)
    failsafe = Failsafe(plant.vehicle, LIM)
    path = fly_failsafe(plant, failsafe, 5.0)
    x = path.states
    np.testing.assert_allclose(failsafe.disturbance_estimate[3:6], w[3:6], atol=1e-3)
    np.testing.assert_allclose(failsafe.disturbance_estimate[9:12], w[9:12], atol=1e-2)
    assert np.linalg.norm(x[-1, 0:3] - failsafe.hold_position_m) < 0.02
    assert np.linalg.norm(x[-1, 3:6]) < 0.01 and np.linalg.norm(x[-1, 9:12]) < 0.01
    assert np.linalg.norm(x[-1, 0:3] - x[0, 0:3]) < 0.3  # latched close to where it engaged


def test_the_hold_keeps_its_point_over_the_ground_under_w_2_on_all_components() -> None:
    # The random profile at W = 2 on all 12 rows (seed 0): w_p moves the position directly (p' = v + w_p),
    # so the hold flies v = -w_p from its estimate, feeds -w_v forward, and its loops are fast enough to
    # follow a w that steps every 0.5 s. Measured over 3-20 s: 0.36 m from the point at most; 1 s mean
    # ground speed (path length over 1 s) 0.31 m/s on average, < 0.3 m/s 58 % of the time: each step of
    # w_p (up to 1.8 m/s) moves the vehicle before the velocity state follows, under the 0.5 rad tilt
    # bound and the torque limit. The hold before (velocity state held at zero) went 0.86 m away.
    from bench.kill_sweep import ground_speed_1s_mps
    from sim_plant.disturbances import make_disturbance

    disturbance = make_disturbance("random", 2.0, "all", 0, 0.5)
    plant = Plant(VP, LIM, x0=_state(z=10.0), disturbance=disturbance)
    failsafe = Failsafe(plant.vehicle, LIM)
    path = fly_failsafe(plant, failsafe, 20.0)
    t, x = path.times_s, path.states
    assert failsafe.phase is FailsafePhase.HOLD
    held = t >= 3.0
    assert np.max(np.linalg.norm(x[held, 0:3] - failsafe.hold_position_m, axis=1)) < 0.45
    ground = ground_speed_1s_mps(t, x[:, 0:3])[held]
    assert np.mean(ground) < 0.4 and np.mean(ground < 0.3) > 0.45  # measured 0.31 and 58 %
    assert np.max(_tilt_deg(x[t >= 1.5])) <= 30.0
    # The velocity state is not the ground velocity: holding still takes |v| = |w_p| (0.4 m/s at the median).
    assert np.median(np.linalg.norm(x[held, 3:6], axis=1)) > 0.3


@pytest.fixture(scope="module")
def thesis_flight():
    """The thesis mission flown in-process with no wall-time budget (deterministic), every fine step."""
    import dataclasses

    from vhmpc_ros.tools.simulation import run_closed_loop

    cfg = dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, solve_budget_s=0.0))
    return run_closed_loop(cfg, cfg.mission, max_time_s=9.0)  # the last kill is at 8.5 s


@pytest.mark.parametrize("t_kill_s", [1.0, 3.0, 4.0, 6.5, 8.5])
def test_killed_mid_mission_the_failsafe_meets_the_kill_limits(thesis_flight, t_kill_s: float) -> None:
    # The planner dies at t_kill_s: its last setpoint is held 0.05 s (setpoint_hold_s), then the failsafe.
    flight = thesis_flight
    k = int(np.searchsorted(flight.times_s, t_kill_s))
    j = int(np.searchsorted(flight.command_times_s, flight.times_s[k], side="right")) - 1
    x0 = flight.states[k]
    plant = Plant(VP, LIM, x0=x0, t0_s=float(flight.times_s[k]), u0=flight.commands[j])
    held = plant.advance_dense(None, 0.05)
    rest = fly_failsafe(plant, Failsafe(VP, LIM), 6.0)
    t = np.concatenate([held.times_s, rest.times_s[1:]]) - held.times_s[0]
    x = np.concatenate([held.states, rest.states[1:]])
    assert np.linalg.norm(x0[3:6]) > 1.0 or _tilt_deg(x0[None])[0] > 10.0  # moving or tilted at the kill
    vz, vh = x0[5], math.hypot(x0[3], x0[4])
    tilt = _tilt_deg(x)
    assert np.max(tilt) < 90.0 and np.max(tilt[t >= 1.5]) <= 30.0
    assert x0[2] - np.min(x[:, 2]) <= 1.0 + (vz**2 / (2 * A_UP) + 0.5 * abs(vz) if vz < 0 else 0.0)
    assert np.max(np.linalg.norm(x[:, 0:2] - x0[0:2], axis=1)) <= 2.0 + vh**2 / (2 * G) + 0.5 * vh
    assert _time_to_rest(t, x) <= 5.0


# ---- the kill sweep's judge of "at rest"
def _judged(states: np.ndarray, disturbed: bool) -> dict:
    from bench.kill_sweep import judge

    t = 0.01 * np.arange(states.shape[0])
    return judge(t, states, 0.0, LIM.thrust_max_n, VP.mass_kg, G, disturbed=disturbed)


def _still_over_the_ground(n: int = 601) -> np.ndarray:
    # Holding a point under w_p = (-0.8, 0.5, -0.3) m/s: the velocity state is v = -w_p, the position
    # does not move, and the body rates wobble at 0.3 rad/s as they answer the changes of w.
    x = np.tile(_state(z=10.0), (n, 1))
    x[:, 3:6] = (0.8, -0.5, -0.3)
    x[:, 9] = 0.3 * np.sin(np.arange(n) * 0.05)
    return x


def test_the_judge_at_w_gt_0_calls_a_vehicle_holding_still_over_the_ground_at_rest() -> None:
    from bench.kill_sweep import REST_GROUND, REST_STRICT

    x = _still_over_the_ground()
    held = _judged(x, disturbed=True)
    assert held["rest_judged_on"] == REST_GROUND and held["ok"]["rest"]
    assert held["time_to_ground_rest_s"] <= 0.02 and held["max_ground_speed_1s_last_2s_mps"] < 1e-9
    assert held["time_to_strict_rest_s"] is None  # |v| = 0.99 m/s: not at rest by the strict figures
    strict = _judged(x, disturbed=False)  # W = 0 stays judged on the velocity state and rates
    assert strict["rest_judged_on"] == REST_STRICT and not strict["ok"]["rest"]


def test_the_judge_at_w_gt_0_calls_a_vehicle_drifting_at_0_5_mps_not_at_rest() -> None:
    # v = 0 and the rates zero (strictly "at rest"), but w_p carries it over the ground at 0.5 m/s.
    n = 601
    x = np.tile(_state(z=10.0), (n, 1))
    x[:, 0] = 0.5 * 0.01 * np.arange(n)
    drifting = _judged(x, disturbed=True)
    assert drifting["time_to_strict_rest_s"] == 0.0
    assert not drifting["ok"]["rest"] and drifting["time_to_ground_rest_s"] is None
    assert drifting["max_ground_speed_1s_last_2s_mps"] == pytest.approx(0.5)
    # Drifting for the first 2 s, then held: at rest once the last 1 s holds < 0.3 m of it (0.4 s later).
    x[200:, 0] = x[200, 0]
    stopped = _judged(x, disturbed=True)
    assert stopped["ok"]["rest"] and stopped["time_to_ground_rest_s"] == pytest.approx(2.0 + 0.4, abs=0.02)


@pytest.mark.parametrize(
    "x0",
    [
        _state(phi=math.radians(131), p=13.9, vz=-10.0),  # tumbling
        _state(theta=math.radians(85), vx=5.0),
        _state(phi=1.2, theta=-0.9, vx=4.5, vy=4.5, vz=-3.0, p=1.0),  # a realtime kill's state
    ],
    ids=["tumbling", "pitched-85-deg", "kill-state"],
)
def test_a_failsafe_commanded_at_20_hz_still_comes_to_rest_and_holds(x0: np.ndarray) -> None:
    """The hold's fast loops are scaled to the command period: at 20 Hz they would diverge unscaled.

    Unscaled (hold rate gain 60 /s, 3 per 50 ms step) these starts end in a limit cycle: tilt
    13-25 deg and body rates 5-7 rad/s over the last 3 s of 8 s. Scaled, they are at rest.
    """
    plant = Plant(VP, LIM, x0=x0)
    failsafe = Failsafe(plant.vehicle, LIM)
    path = fly_failsafe(plant, failsafe, 8.0, period_s=0.05)
    t, x = path.times_s, path.states
    late = t >= t[-1] - 3.0
    assert failsafe.phase is FailsafePhase.HOLD
    assert failsafe.hold_gain_scale() == pytest.approx(0.8 / (60.0 * 0.05))
    assert np.max(_tilt_deg(x[late])) <= 2.0
    assert np.max(np.linalg.norm(x[late, 9:12], axis=1)) < 0.2
    assert np.max(np.linalg.norm(x[late, 3:6], axis=1)) < 0.3


def test_at_the_default_100_hz_the_hold_gains_are_not_scaled() -> None:
    _, _, failsafe = _fly(_state(vx=2.0), duration_s=3.0)
    assert failsafe.phase is FailsafePhase.HOLD and failsafe.hold_gain_scale() == 1.0


def test_the_judge_at_w_gt_0_calls_a_wobble_that_comes_back_within_1_s_not_at_rest() -> None:
    # +-0.3 m along x at 1 Hz: back where it was every second (no net displacement over 1 s), but
    # travelling 1.2 m every second: 1.2 m/s over the ground, not at rest.
    n = 601
    x = np.tile(_state(z=10.0), (n, 1))
    x[:, 0] = 0.3 * np.sin(2 * np.pi * 0.01 * np.arange(n))
    wobbling = _judged(x, disturbed=True)
    assert not wobbling["ok"]["rest"] and wobbling["time_to_ground_rest_s"] is None
    assert wobbling["max_ground_speed_1s_last_2s_mps"] == pytest.approx(1.2, rel=0.01)
