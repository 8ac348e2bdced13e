"""The failsafe's cascade stage by stage against hand-computed values (found by `make mutate`).

test_failsafe.py judges recoveries by their outcome (upright, at rest, within the kill
limits); those flights tolerate a changed gain or bound. Here each stage of the cascade
documented in sim_plant/failsafe.py is checked against numbers worked out from its
documented law, on the thesis vehicle (m = 0.468 kg, F_max = 11.477 N, I_xx = I_yy).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim_plant.failsafe import Failsafe, FailsafeGains, FailsafePhase, fly_failsafe, tilt_rad
from sim_plant.plant import Plant
from vhmpc_ros.core.params import load_config

CFG = load_config()
VP, LIM = CFG.vehicle, CFG.limits
G = VP.gravity_mps2
M = VP.mass_kg
A_MAX = LIM.thrust_max_n / M  # 24.52 m/s^2
INERTIA = np.array([VP.inertia_xx_kgm2, VP.inertia_yy_kgm2, VP.inertia_zz_kgm2])
ALPHA = 0.5 * LIM.torque_xy_max_nm / VP.inertia_xx_kgm2  # braking_fraction 0.5: 30.9 rad/s^2


def state(z: float = 5.0, **kw: float) -> np.ndarray:
    x = np.zeros(12)
    x[2] = z
    names = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
    for k, v in kw.items():
        x[names.index(k)] = v
    return x


def latched(action: str = "hold", x0: np.ndarray | None = None, **kw) -> Failsafe:
    """A failsafe engaged at t = 0 that latched its hold point at x0 (at rest)."""
    f = Failsafe(VP, LIM, action, **kw)
    f.reset(0.0)
    f.command(state() if x0 is None else x0, 0.0)
    return f


def test_the_tilt_bound_is_wide_for_a_second_then_ramps_down_over_0_3_s() -> None:
    f = Failsafe(VP, LIM)
    f.reset(10.0)
    assert f.engaged_s == 10.0 and f.phase is FailsafePhase.ARREST and f.hold_position_m is None
    for t_s, bound in [(10.0, 1.0), (11.0, 1.0), (11.15, 0.75), (11.3, 0.5), (20.0, 0.5), (9.0, 1.0)]:
        assert f.tilt_bound_rad(t_s) == pytest.approx(bound, abs=1e-12), t_s
    f.phase = FailsafePhase.HOLD
    assert f.tilt_bound_rad(10.0) == 0.5


def test_tilt_is_the_body_z_axis_angle_for_one_state_and_many() -> None:
    assert tilt_rad(state(phi=0.3)) == pytest.approx(0.3)
    assert tilt_rad(state(theta=-0.4)) == pytest.approx(0.4)
    assert tilt_rad(state(phi=math.pi)) == pytest.approx(math.pi)
    both = tilt_rad(np.stack([state(phi=0.3, theta=0.4), state(psi=2.0)]))
    np.testing.assert_allclose(both, [math.acos(math.cos(0.3) * math.cos(0.4)), 0.0], atol=1e-7)


@pytest.mark.parametrize(
    "x0, phase",
    [
        (state(vx=0.49), FailsafePhase.HOLD),
        (state(vx=0.5), FailsafePhase.ARREST),  # the latch speed is a strict bound
        (state(vx=0.3, vz=0.39), FailsafePhase.HOLD),  # the speed is the norm: 0.49 m/s
        (state(vx=0.3, vz=-0.45), FailsafePhase.ARREST),  # 0.54 m/s
        (state(phi=0.49), FailsafePhase.HOLD),
        (state(phi=0.51), FailsafePhase.ARREST),
        (state(phi=0.35, theta=0.4), FailsafePhase.ARREST),  # each below 0.5, the tilt 0.53
    ],
)
def test_the_hold_point_is_latched_only_at_rest(x0: np.ndarray, phase: FailsafePhase) -> None:
    x0 = x0.copy()  # the parameter is shared by every run of this test
    f = Failsafe(VP, LIM)
    f.command(x0, 0.0)
    assert f.phase is phase
    if phase is FailsafePhase.HOLD:
        np.testing.assert_array_equal(f.hold_position_m, x0[0:3])
        x0[0] = 99.0  # the latched point is a copy
        assert f.hold_position_m[0] == 0.0
    else:
        assert f.hold_position_m is None


@pytest.mark.parametrize(
    "z_m, altitude_m, phase, hold_z_m",
    [
        (3.0, 0.0, FailsafePhase.LANDING, 3.0),
        (0.06, 0.0, FailsafePhase.LANDING, 0.06),
        (0.05, 0.0, FailsafePhase.LANDED, 0.0),  # within 5 cm: landed, held at the landing altitude
        (0.02, 0.0, FailsafePhase.LANDED, 0.0),
        (2.04, 2.0, FailsafePhase.LANDED, 2.0),
        (2.1, 2.0, FailsafePhase.LANDING, 2.1),
    ],
)
def test_land_latches_then_lands_within_5_cm_of_its_altitude(
    z_m: float, altitude_m: float, phase: FailsafePhase, hold_z_m: float
) -> None:
    f = latched("land", state(z=z_m), land_altitude_m=altitude_m)
    assert f.phase is phase
    assert f.hold_position_m[2] == pytest.approx(hold_z_m)


def test_while_arresting_the_velocity_loop_alone_acts_on_the_velocity() -> None:
    f = Failsafe(VP, LIM)
    f.reset(0.0)
    np.testing.assert_allclose(f.desired_acceleration(state(vx=1.0), 0.0), [-4.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(x=7.0, vy=-1.0), 0.0), [0, 4.0, 0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(vz=-3.0), 0.0), [0, 0, 12.0], atol=1e-12)
    # a fall asks for all the thrust there is; a climb is slowed by at most 5 m/s^2
    np.testing.assert_allclose(f.desired_acceleration(state(vz=-10.0), 0.0), [0, 0, A_MAX - G], atol=1e-9)
    np.testing.assert_allclose(f.desired_acceleration(state(vz=3.0), 0.0), [0, 0, -5.0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(vz=0.5), 0.0), [0, 0, -2.0], atol=1e-12)


def test_the_horizontal_demand_is_held_to_the_tilt_bound_of_the_moment() -> None:
    f = Failsafe(VP, LIM)
    f.reset(0.0)
    fast = state(vx=10.0)
    np.testing.assert_allclose(f.desired_acceleration(fast, 0.0), [-G * math.tan(1.0), 0, 0], atol=1e-9)
    np.testing.assert_allclose(f.desired_acceleration(fast, 2.0), [-G * math.tan(0.5), 0, 0], atol=1e-9)
    diagonal = f.desired_acceleration(state(vx=10.0, vy=10.0), 2.0)
    np.testing.assert_allclose(diagonal, [-G * math.tan(0.5) / math.sqrt(2)] * 2 + [0], atol=1e-9)


def test_at_full_thrust_the_braking_keeps_its_share_and_the_lift_gives_way() -> None:
    f = Failsafe(VP, LIM)
    f.reset(0.0)
    # falling 10 m/s at 3 m/s: the vertical takes all the thrust, the side demand of 12 m/s^2 is kept
    a = f.desired_acceleration(state(vx=3.0, vz=-10.0), 0.0)
    np.testing.assert_allclose(a, [-12.0, 0, math.sqrt(A_MAX**2 - 12.0**2) - G], atol=1e-9)
    # at 20 m/s the side demand (80) is cut to the 1.5 g share
    a = f.desired_acceleration(state(vx=20.0, vz=-10.0), 0.0)
    np.testing.assert_allclose(a, [-1.5 * G, 0, math.sqrt(A_MAX**2 - 2.25 * G**2) - G], atol=1e-9)
    # a half share keeps half a g
    g_half = Failsafe(VP, LIM, gains=FailsafeGains(horizontal_share=0.5))
    a = g_half.desired_acceleration(state(vx=20.0, vz=-10.0), 0.0)
    np.testing.assert_allclose(a, [-0.5 * G, 0, math.sqrt(A_MAX**2 - 0.25 * G**2) - G], atol=1e-9)


def test_slowing_a_climb_leaves_the_lift_the_braking_needs() -> None:
    f = Failsafe(VP, LIM)
    f.reset(0.0)
    # climbing 5 m/s at 2 m/s: -20 m/s^2 asked vertically, clipped to -5; the side braking (-8 asked)
    # needs a lift of 8 / tan(1.0) = 5.1 m/s^2 > g - 5 so the vertical gives way to a lift of 5.1
    a = f.desired_acceleration(state(vx=2.0, vz=5.0), 0.0)
    lift = 8.0 / math.tan(1.0)
    np.testing.assert_allclose(a, [-8.0, 0, lift - G], atol=1e-9)


def test_holding_flies_back_to_the_latched_point_at_the_shaped_speed() -> None:
    f = latched()
    assert f.phase is FailsafePhase.HOLD
    # 0.5 m off: v_des = min(k e, sqrt(2 a e), cap) = 0.5 m/s back, a = 8 (v_des - v) while holding
    np.testing.assert_allclose(f.desired_acceleration(state(x=0.5), 5.0), [-4.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(y=-0.2), 5.0), [0, 1.6, 0], atol=1e-12)
    # 10 m off: capped at 2 m/s, and toward the point along the diagonal
    a = f.desired_acceleration(state(x=6.0, y=8.0, vx=-1.2, vy=-1.6), 5.0)
    np.testing.assert_allclose(a, [0, 0, 0], atol=1e-12)
    # 1 m off: 8 m/s^2 asked, held to the tilt bound g tan(0.5)
    np.testing.assert_allclose(
        f.desired_acceleration(state(x=1.0), 5.0), [-G * math.tan(0.5), 0, 0], atol=1e-9
    )
    # vertically: 0.5 m low -> 0.5 m/s up, a = 10 (v_des - v_z); 3 m high -> 1.5 m/s down (cap), -15
    # asked, held to the descent bound of the hold, 8 m/s^2
    np.testing.assert_allclose(f.desired_acceleration(state(z=4.5), 5.0), [0, 0, 5.0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(z=8.0), 5.0), [0, 0, -8.0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(z=5.1, vz=-0.1), 5.0), [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(), 5.0), [0, 0, 0], atol=1e-12)


def test_the_shaped_speed_is_what_the_braking_can_stop() -> None:
    # 0.9 m low with k = 3: k e = 2.7, sqrt(2 * 4 * 0.9) = 2.68, cap 5 -> 2.683 m/s up
    gains = FailsafeGains(
        position_gain_per_s=3.0,
        vertical_speed_max_mps=5.0,
        descent_accel_max_mps2=4.0,
        hold_horizontal_velocity_gain_per_s=2.5,
        hold_vertical_velocity_gain_per_s=4.0,
    )
    f = latched(gains=gains)
    a = f.desired_acceleration(state(z=4.1), 5.0)
    np.testing.assert_allclose(a, [0, 0, 4.0 * math.sqrt(2 * 4.0 * 0.9)], atol=1e-9)
    a = f.desired_acceleration(state(x=1.0), 5.0)  # sqrt(2 * 0.5 g tan 0.5 * 1) = 2.315 < 3 and < cap 2
    np.testing.assert_allclose(a, [-2.5 * 2.0, 0, 0], atol=1e-9)
    f = latched(
        gains=FailsafeGains(
            position_gain_per_s=3.0, horizontal_speed_max_mps=10.0, hold_horizontal_velocity_gain_per_s=2.5
        )
    )
    a = f.desired_acceleration(state(x=0.8), 5.0)  # k e = 2.4 > sqrt(2 * 0.5 g tan 0.5 * 0.8) = 2.07
    np.testing.assert_allclose(a, [-2.5 * math.sqrt(G * math.tan(0.5) * 0.8), 0, 0], atol=1e-9)
    a = f.desired_acceleration(state(x=1.0), 5.0)  # 2.5 * 2.3 m/s^2 is past the tilt bound: g tan 0.5
    np.testing.assert_allclose(a, [-G * math.tan(0.5), 0, 0], atol=1e-9)


def test_landing_descends_at_the_land_speed() -> None:
    f = latched("land", land_speed_mps=0.5)
    assert f.phase is FailsafePhase.LANDING
    np.testing.assert_allclose(f.desired_acceleration(state(), 5.0), [0, 0, -5.0], atol=1e-12)
    np.testing.assert_allclose(f.desired_acceleration(state(vz=-0.5), 5.0), [0, 0, 0], atol=1e-12)
    # close to the ground the shaped speed is smaller than the land speed: 0.2 m -> 0.2 m/s
    np.testing.assert_allclose(f.desired_acceleration(state(z=0.2), 5.0), [0, 0, -2.0], atol=1e-12)
    f = latched("land", land_speed_mps=0.7)
    np.testing.assert_allclose(f.desired_acceleration(state(), 5.0), [0, 0, -7.0], atol=1e-12)
    f = latched("land", land_speed_mps=1.0)  # -10 asked, held to the descent bound of the hold
    np.testing.assert_allclose(f.desired_acceleration(state(), 5.0), [0, 0, -8.0], atol=1e-12)


def test_an_estimated_force_is_cancelled_in_the_demand() -> None:
    f = Failsafe(VP, LIM)
    f.reset(0.0)
    f.disturbance_estimate[3:6] = [1.0, -0.5, 2.0]
    np.testing.assert_allclose(f.desired_acceleration(state(), 0.0), [-1.0, 0.5, -2.0], atol=1e-12)


@pytest.mark.parametrize(
    "cos_tilt, a_z, thrust_n",
    [
        (1.0, 0.0, M * G),
        (0.8, 0.0, M * G / 0.8),  # 1 / cos compensation
        (0.5, 0.0, M * G / 0.5),  # the fade starts here, continuously
        (0.4, 0.0, M * G * 0.4 / 0.25),
        (0.0, 0.0, 0.0),
        (-0.5, 0.0, 0.0),  # inverted: no thrust
        (1.0, 2.0, M * (G + 2.0)),
        (1.0, 100.0, LIM.thrust_max_n),
    ],
)
def test_the_thrust_compensates_the_tilt_and_fades_when_inverted(
    cos_tilt: float, a_z: float, thrust_n: float
) -> None:
    f = Failsafe(VP, LIM)
    x = state(phi=math.acos(cos_tilt))
    assert f.thrust_n(x, np.array([0.0, 0.0, a_z])) == pytest.approx(thrust_n, abs=1e-9)
    x = state(theta=-math.acos(cos_tilt) if cos_tilt >= 0 else 0.0, phi=0.0 if cos_tilt >= 0 else math.pi / 2)
    if cos_tilt >= 0:
        assert f.thrust_n(x, np.array([0.0, 0.0, a_z])) == pytest.approx(thrust_n, abs=1e-9)


@pytest.mark.parametrize(
    "angle_rad, rate_radps",
    [
        (0.1, 7.0 * 0.1),  # the gain
        (1.5, math.sqrt(2 * ALPHA * 1.5)),  # what the torque limit can stop
        (3.0, 12.0),  # the cap
    ],
)
def test_the_attitude_loop_turns_the_body_axis_at_the_rate_it_can_stop(
    angle_rad: float, rate_radps: float
) -> None:
    f = Failsafe(VP, LIM)
    b3_des = np.array([math.sin(angle_rad), 0.0, math.cos(angle_rad)])  # toward world +x: about +y
    np.testing.assert_allclose(f.body_rate_demand(state(), b3_des), [0, rate_radps, 0], atol=1e-9)
    # yawed by 1 rad the same world rotation is about body (sin 1, cos 1, 0)
    out = f.body_rate_demand(state(psi=1.0), b3_des)
    np.testing.assert_allclose(out, rate_radps * np.array([math.sin(1.0), math.cos(1.0), 0.0]), atol=1e-9)


def test_upright_asks_no_rate_and_inverted_turns_about_body_x() -> None:
    f = Failsafe(VP, LIM)
    up = np.array([0.0, 0.0, 1.0])
    np.testing.assert_array_equal(f.body_rate_demand(state(psi=0.7), up), np.zeros(3))
    np.testing.assert_allclose(f.body_rate_demand(state(phi=math.pi), up), [12.0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(f.body_rate_demand(state(theta=math.pi), up), [12.0, 0, 0], atol=1e-9)
    # a tilt about x asks a roll back, the sign set by the direction
    out = f.body_rate_demand(state(phi=0.2), up)
    np.testing.assert_allclose(out, [-1.4, 0, 0], atol=1e-9)


def test_the_attitude_dead_band_and_the_inverted_case_end_below_1e_9() -> None:
    """Both thresholds of body_rate_demand exactly at 1e-9 (|b3 x b3_des| = 1e-9 and the angle too).

    Level vehicle, b3 = (0, 0, 1): toward (1e-9, 0, 1) the angle is 1e-9 rad and the cross
    product's norm 1e-9, both exactly in floating point.
    """
    f = Failsafe(VP, LIM)
    tiny = f.body_rate_demand(state(), np.array([1e-9, 0.0, 1.0]))
    # A tilt of exactly 1e-9 rad is still turned back (the dead band is below it): gain * angle.
    assert float(np.linalg.norm(tiny)) == pytest.approx(7.0 * 1e-9, rel=1e-12)
    # Within |b3 x b3_des| = 1e-9 of inverted the axis counts as undefined: body x at the cap,
    # whichever way the cross product points (here body +y, then body -x).
    for b3_des in ([1e-9, 0.0, -1.0], [0.0, 1e-9, -1.0]):
        np.testing.assert_array_equal(f.body_rate_demand(state(), np.array(b3_des)), [12.0, 0.0, 0.0])


def test_the_rate_loop_torque_cancels_the_gyroscopic_term_and_saturates_per_axis() -> None:
    f = Failsafe(VP, LIM)
    np.testing.assert_allclose(
        f.torque_nm(state(), np.array([0, 0.7, 0])), [0, INERTIA[1] * 22 * 0.7, 0], atol=1e-12
    )
    spin = state(q=1.0, r=1.0)
    np.testing.assert_allclose(
        f.torque_nm(spin, np.array([0, 1.0, 1.0])), [INERTIA[2] - INERTIA[1], 0, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        f.torque_nm(state(), np.array([100.0, -100.0, 100.0])), [0.3, -0.3, 0.1], atol=1e-12
    )
    f.disturbance_estimate[9:12] = [1.0, 0.0, -2.0]
    np.testing.assert_allclose(
        f.torque_nm(state(), np.zeros(3)), [-INERTIA[0], 0, 2 * INERTIA[2]], atol=1e-12
    )


@pytest.mark.parametrize(
    "dt_s, estimated", [(0.01, True), (0.1, True), (0.1001, False), (0.0, False), (1e-6, False), (2e-6, True)]
)
def test_the_disturbance_is_estimated_from_one_recent_step_only(dt_s: float, estimated: bool) -> None:
    f = Failsafe(VP, LIM)
    x0 = state(vx=2.0)  # arresting: level, thrust m g, so the model's acceleration is 0
    f.command(x0, 0.0)
    x1 = x0.copy()
    x1[0] += 2.0 * dt_s
    x1[5] = 0.3 * dt_s  # 0.3 m/s^2 upward not explained by the model
    x1[9] = -5.0 * dt_s
    f.command(x1, dt_s)
    w = f.disturbance_estimate
    if estimated:
        np.testing.assert_allclose(w[3:6], [0, 0, 0.3], atol=1e-6)
        assert w[9] == pytest.approx(-5.0, abs=1e-6)
    else:
        np.testing.assert_array_equal(w, np.zeros(12))


def test_the_disturbance_estimate_is_bounded_by_g_and_the_torque_authority() -> None:
    f = Failsafe(VP, LIM)
    x0 = state(vx=2.0)
    f.command(x0, 0.0)
    x1 = x0.copy()
    x1[0] += 0.02
    x1[3] += 1.0  # 100 m/s^2 in 0.01 s
    x1[5] -= 1.0
    x1[10] = 10.0  # 1000 rad/s^2
    x1[11] = -10.0
    f.command(x1, 0.01)
    w = f.disturbance_estimate
    assert w[3] == pytest.approx(G) and w[5] == pytest.approx(-G)
    assert w[10] == pytest.approx(LIM.torque_xy_max_nm / INERTIA[1])
    assert w[11] == pytest.approx(-LIM.torque_z_max_nm / INERTIA[2])
    f.reset(3.0)
    np.testing.assert_array_equal(f.disturbance_estimate, np.zeros(12))
    assert f.engaged_s == 3.0


def test_one_command_is_the_whole_cascade() -> None:
    f = Failsafe(VP, LIM)
    x = state(vx=1.0, phi=0.2)
    u = f.command(x, 0.0)
    # a = (-4, 0, 0) -> thrust m g / cos 0.2; b3_des tilted toward -x, body tilted about x
    assert u[0] == pytest.approx(M * G / math.cos(0.2))
    a = np.array([-4.0, 0.0, G])
    b3_des = a / np.linalg.norm(a)
    f2 = Failsafe(VP, LIM)
    lower, upper = LIM.input_bounds()
    expected = np.clip(f2.torque_nm(x, f2.body_rate_demand(x, b3_des)), lower[1:], upper[1:])
    np.testing.assert_allclose(u[1:], expected, atol=1e-12)
    assert u[1] < 0 and u[2] < 0  # roll back and pitch toward -x


@pytest.mark.parametrize("bad", [np.full(12, np.nan), np.zeros(11), np.zeros((12, 1))])
def test_a_state_that_is_not_12_finite_numbers_is_refused(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="failsafe needs a finite state of 12 numbers"):
        Failsafe(VP, LIM).command(bad, 0.0)


@pytest.mark.parametrize(
    "gains, reason",
    [
        ({"latch_speed_mps": 0.0}, "failsafe gain latch_speed_mps must be a finite number > 0, got 0.0"),
        ({"horizontal_share": -1.0}, "horizontal_share"),
        ({"attitude_gain_per_s": math.inf}, "attitude_gain_per_s"),
        ({"tilt_max_rad": "0.5"}, "tilt_max_rad must be a finite number > 0, got '0.5'"),
        ({"arrest_tilt_max_rad": math.pi / 2}, "arrest_tilt_max_rad < pi/2"),
        ({"tilt_max_rad": 0.81}, "tilt_max_rad <= arrest_tilt_max_rad"),
        ({"braking_fraction": 1.01}, "braking_fraction and thrust_cos_min must be <= 1"),
        ({"thrust_cos_min": 1.01}, "braking_fraction and thrust_cos_min must be <= 1"),
    ],
)
def test_bad_gains_are_refused_with_the_reason(gains: dict, reason: str) -> None:
    with pytest.raises(ValueError, match=reason.replace("(", r"\(").replace(")", r"\)")):
        FailsafeGains(**gains)


def test_the_edges_of_the_gains_and_the_landing_settings_are_accepted() -> None:
    FailsafeGains(tilt_max_rad=0.8, arrest_tilt_max_rad=0.8, braking_fraction=1.0, thrust_cos_min=1.0)
    f = Failsafe(VP, LIM, "land", land_speed_mps=1e-3, land_altitude_m=-5.0)
    assert (f.land_speed_mps, f.land_altitude_m) == (1e-3, -5.0)
    for kw, reason in [
        ({"land_speed_mps": math.inf}, "land_speed_mps must be finite and > 0, got inf"),
        ({"land_speed_mps": -1.0}, "land_speed_mps must be finite and > 0"),
        ({"land_altitude_m": math.nan}, "land_altitude_m must be finite, got nan"),
    ]:
        with pytest.raises(ValueError, match=reason):
            Failsafe(VP, LIM, **kw)


def test_fly_failsafe_returns_every_fine_step_from_the_start() -> None:
    plant = Plant(VP, LIM, x0=state(vx=1.0))
    plant_start_s = plant.time_s
    f = Failsafe(VP, LIM)
    f.engaged_s = -50.0
    path = fly_failsafe(plant, f, 0.05, period_s=0.01)
    assert f.engaged_s == plant_start_s
    assert path.times_s[0] == plant_start_s and path.times_s[-1] == pytest.approx(plant_start_s + 0.05)
    assert np.all(np.diff(path.times_s) > 0)
    np.testing.assert_array_equal(path.states[0], state(vx=1.0))
    assert path.states[-1, 3] < 1.0  # braking
    assert len(path.times_s) == len(path.states)
    short = fly_failsafe(Plant(VP, LIM, x0=state()), Failsafe(VP, LIM), 0.02, period_s=0.01)
    assert short.times_s[-1] == pytest.approx(0.02)


# ---- survivors of `make mutate` (failsafe group, all mutants), each killed by its outcome


def test_a_vehicle_tilted_exactly_at_the_bound_is_not_at_rest() -> None:
    x = state(phi=0.3)
    at_bound = float(tilt_rad(x))
    f = Failsafe(VP, LIM, gains=FailsafeGains(tilt_max_rad=at_bound))
    f.command(x, 0.0)
    assert f.phase is FailsafePhase.ARREST


def test_holding_near_the_ground_is_not_landing() -> None:
    f = latched("hold", state(z=0.02))
    assert f.phase is FailsafePhase.HOLD and f.hold_position_m[2] == 0.02
    f.command(state(z=0.01), 0.01)
    assert f.phase is FailsafePhase.HOLD and f.hold_position_m[2] == 0.02


def test_within_a_nanometre_of_the_hold_point_no_horizontal_demand_is_made() -> None:
    f = latched()
    assert f.desired_acceleration(state(x=1e-9), 5.0)[0] == 0.0
    assert f.desired_acceleration(state(x=2e-9), 5.0)[0] < 0.0


def test_gain_guards_at_their_edges_and_the_defaults() -> None:
    assert FailsafeGains(arrest_tilt_max_rad=1.1).arrest_tilt_max_rad == 1.1  # below pi/2 is allowed
    with pytest.raises(ValueError, match=r"^failsafe gains need tilt_max_rad <= arrest_tilt_max_rad < pi/2$"):
        FailsafeGains(tilt_max_rad=1.05)
    with pytest.raises(ValueError, match=r"^failsafe braking_fraction and thrust_cos_min must be <= 1$"):
        FailsafeGains(braking_fraction=2.0)
    f = Failsafe(VP, LIM)
    assert f.land_speed_mps == 0.5 and f.land_altitude_m == 0.0
    f.reset()
    assert f.engaged_s == 0.0


def test_a_steep_climb_is_braked_by_at_most_0_9_g() -> None:
    f = Failsafe(VP, LIM, gains=FailsafeGains(descent_accel_max_mps2=12.0))
    np.testing.assert_allclose(f.desired_acceleration(state(vz=5.0), 0.0), [0, 0, -0.9 * G], atol=1e-12)


def test_the_thrust_fade_below_cos_min_and_the_thrust_floor() -> None:
    f = Failsafe(VP, LIM, gains=FailsafeGains(thrust_cos_min=0.4))
    x = state(phi=math.acos(0.3))
    assert f.thrust_n(x, np.zeros(3)) == pytest.approx(M * G * 0.3 / 0.16)
    floor = dataclasses.replace(LIM, thrust_min_n=1.0)
    inverted = Failsafe(VP, floor)
    assert inverted.thrust_n(state(phi=math.pi), np.zeros(3)) == 1.0


def test_the_attitude_guard_trips_past_the_limit_holds_and_releases_only_upright_and_still() -> None:
    from sim_plant.failsafe import UPRIGHT_RATE_RADPS, AttitudeGuard, GuardStep

    guard = AttitudeGuard()
    assert guard.holding is False and guard.trips == 0
    level = state()
    tilted = state(phi=1.0, theta=0.6)
    limit = tilt_rad(tilted)  # the tilt exactly at the limit is not past it
    assert guard.update(level, limit) is GuardStep.CLEAR and guard.trips == 0
    assert guard.update(tilted, limit) is GuardStep.CLEAR and guard.holding is False
    past = state(phi=1.0, theta=0.7)
    assert guard.update(past, limit) is GuardStep.PAST and guard.holding is True and guard.trips == 1
    assert guard.update(past, limit) is GuardStep.PAST and guard.trips == 1  # one trip per engagement
    assert guard.update(tilted, limit) is GuardStep.HOLDING  # back within the limit, not upright
    nearly = state(phi=0.49)  # upright (<= 0.5 rad) but turning: still held
    for rates in ([0.6, 0, 0], [0, 0.6, 0], [0, 0, 0.6], [0.3, 0.3, 0.3]):  # |rate| > 0.5 rad/s
        nearly[9:12] = rates
        assert guard.update(nearly, limit) is GuardStep.HOLDING, rates
    nearly[9:12] = [UPRIGHT_RATE_RADPS, 0.0, 0.0]  # exactly the still limit: released
    assert guard.update(nearly, limit) is GuardStep.RELEASED and guard.holding is False
    assert guard.update(nearly, limit) is GuardStep.CLEAR  # released once, then clear
    assert guard.update(state(phi=0.51), limit) is GuardStep.CLEAR  # tilted but never past: clear
    assert guard.update(past, limit) is GuardStep.PAST and guard.trips == 2
    assert guard.update(state(phi=0.51), limit) is GuardStep.HOLDING  # still, but not upright enough


def test_the_roll_and_pitch_feed_forward_cancels_the_euler_rows_of_w() -> None:
    # ZYX Euler kinematics, written here: phi' = p + sin(phi) tan(theta) q + cos(phi) tan(theta) r,
    # theta' = cos(phi) q - sin(phi) r. The feed-forward body rates must make them -w_phi, -w_theta.
    f = latched()
    f.disturbance_estimate = np.zeros(12)
    f.disturbance_estimate[6:9] = [0.3, -0.7, 0.2]
    x = state(phi=0.4, theta=-0.25)
    p, q, r = f.euler_rate_feedforward_radps(x)
    phi, theta = 0.4, -0.25
    phi_rate = p + math.sin(phi) * math.tan(theta) * q + math.cos(phi) * math.tan(theta) * r
    assert phi_rate == pytest.approx(-0.3)
    assert math.cos(phi) * q - math.sin(phi) * r == pytest.approx(0.7)
    arresting = Failsafe(VP, LIM)
    arresting.disturbance_estimate = f.disturbance_estimate.copy()
    assert np.all(arresting.euler_rate_feedforward_radps(x) == 0.0)  # only while holding


def test_the_disturbance_estimate_is_bounded_on_both_sides() -> None:
    from sim_plant.failsafe import EULER_ROW_MAX_RADPS, POSITION_ROW_MAX_MPS

    for sign in (1.0, -1.0):
        f = Failsafe(VP, LIM)
        f.reset(0.0)
        f.command(state(), 0.0)
        jumped = state(x=sign * 1.0, phi=sign * 0.1)  # 1 m, 0.1 rad in one 10 ms step: w far past the bounds
        f.command(jumped, 0.01)
        assert f.disturbance_estimate[0] == sign * POSITION_ROW_MAX_MPS
        assert f.disturbance_estimate[6] == sign * EULER_ROW_MAX_RADPS


def test_the_command_period_is_taken_only_from_commands_more_than_a_microsecond_apart() -> None:
    f = latched()  # one command at t = 0
    assert f.period_s is None
    f.command(state(), 1e-6)  # exactly 1 us later: not a period
    f.command(state(), 1e-6)  # the same time again: not a period (and no division by zero)
    assert f.period_s is None and f.hold_gain_scale() == 1.0
    f.command(state(), 0.05)
    assert f.period_s == pytest.approx(0.05 - 1e-6)


def test_the_descending_tilt_bound_must_lie_between_the_hold_and_arrest_bounds() -> None:
    message = r"^failsafe gains need tilt_max_rad <= descending_tilt_max_rad <= arrest_tilt_max_rad$"
    with pytest.raises(ValueError, match=message):
        FailsafeGains(descending_tilt_max_rad=0.3)


def test_a_descent_narrows_the_arrest_tilt_bound_from_57_to_46_deg_over_0_3_mps() -> None:
    # Arresting at 10 m/s sideways: the side demand rides the tilt bound, atan(a_x / lift).
    for vz, bound in [(-0.15, 0.9), (-0.6, 0.8), (0.0, 1.0)]:  # halfway, past the 0.3 m/s, level
        f = Failsafe(VP, LIM)
        f.reset(0.0)
        a = f.desired_acceleration(state(vx=10.0, vz=vz), 0.0)
        assert math.atan(-a[0] / (a[2] + G)) == pytest.approx(bound, abs=1e-12), vz


def test_the_climb_demand_is_capped_at_what_full_thrust_gives() -> None:
    f = latched()  # held at z = 5
    a = f.desired_acceleration(state(vz=-3.0), 5.0)  # falling at 3 m/s at the hold point: climb hard
    assert a[2] == pytest.approx(LIM.thrust_max_n / M - G, abs=1e-12)


def test_falling_and_sliding_in_the_hold_full_thrust_is_tilted_to_the_hold_bound() -> None:
    # The climb demand (30 m/s^2) is capped at full thrust first, and the side acceleration then
    # gets what full thrust gives at the 0.5 rad bound: a_max tan(0.5), the rest of it lifting.
    f = latched()
    a = f.desired_acceleration(state(vx=10.0, vz=-3.0), 5.0)
    a_max = LIM.thrust_max_n / M
    assert a[0] == pytest.approx(-a_max * math.tan(0.5), abs=1e-9) and a[1] == 0.0
    assert np.linalg.norm(a + [0.0, 0.0, G]) == pytest.approx(a_max, abs=1e-9)


def arresting(gains: FailsafeGains) -> Failsafe:
    f = Failsafe(VP, LIM, gains=gains)
    f.reset(0.0)
    return f


def test_falling_at_full_thrust_the_side_demand_gets_only_the_horizontal_share() -> None:
    # Falling at 10 m/s: the vertical asks 40 m/s^2, held to full thrust, so no thrust is left for
    # the side; 0.8 m/s^2 asked there (0.2 m/s at 4 /s) gets the share, 0.05 g = 0.49 m/s^2, no more.
    f = arresting(FailsafeGains(horizontal_share=0.05))
    a = f.desired_acceleration(state(vx=0.2, vz=-10.0), 0.0)
    side = 0.05 * G
    np.testing.assert_allclose(a, [-side, 0.0, math.sqrt(A_MAX**2 - side**2) - G], atol=1e-9)


def test_a_side_demand_past_the_whole_thrust_leaves_no_lift() -> None:
    # A share of 3 g (more than the 2.5 g of full thrust) and a 1.5 rad tilt bound let the side
    # demand reach 3 g: the thrust is a vector, so nothing is left to lift with (a_z = -g).
    f = arresting(FailsafeGains(horizontal_share=3.0, arrest_tilt_max_rad=1.5))
    a = f.desired_acceleration(state(vx=10.0), 0.0)
    np.testing.assert_allclose(a, [-3.0 * G, 0.0, -G], atol=1e-9)
