"""Faults over DDS: the planner killed or frozen mid-manoeuvre, lost setpoints and odometry, bad odometry.

Outcomes are judged from the plant's odometry with the safety issue's limits
(v_z, v_h the vertical and horizontal speed at the kill, a = F_max / m - g):
no flip (tilt < 90 deg), tilt <= 30 deg from 1.5 s after the kill on, altitude
loss <= 1 m + v_z^2 / (2 a) + 0.5 s |v_z| when descending (1 m otherwise),
horizontal distance <= 2 m + v_h^2 / (2 g) + 0.5 s v_h, at rest (speed < 0.3
m/s, rates < 0.2 rad/s) within 5 s. Each kill is mid-manoeuvre (the test
checks that the vehicle is moving and tilted at the kill), so a failsafe that
only holds hover thrust fails them. Lockstep where the outcome does not depend
on wall time: a frozen planner stops simulated time, so the state the failsafe
takes over in is the state of the last answered step.
"""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest

from nodes_support import (
    CFG,
    LOCKSTEP,
    REALTIME,
    SHORT,
    THESIS,
    Recorder,
    judge_flight,
    planner_gone,
    set_plant_parameters,
    start_nodes,
    start_plant_with_commander,
)
from ros_harness import ProbeNode, ProcessGroup

pytestmark = pytest.mark.ros

OBSERVE_S = 6.0  # simulated time recorded after a kill
G = CFG.vehicle.gravity_mps2
A_UP = CFG.limits.thrust_max_n / CFG.vehicle.mass_kg - G


def _failsafe_statuses(rec: Recorder) -> list[tuple[float, dict[str, str]]]:
    return [(t, v) for t, (_, _, v) in zip(rec.plant_stamps, rec.plant) if v["failsafe_active"] == "true"]


def _tilt_deg(x: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.cos(x[:, 6]) * np.cos(x[:, 7]), -1, 1)))


def _judge_recovery(t: np.ndarray, x: np.ndarray) -> dict[str, float]:
    """Check the kill limits on the path from the kill on (t[0], x[0] at the kill); return the figures."""
    x0 = x[0]
    t = t - t[0]
    vz, vh = float(x0[5]), float(np.hypot(x0[3], x0[4]))
    loss_max = 1.0 + (vz**2 / (2 * A_UP) + 0.5 * abs(vz) if vz < 0 else 0.0)
    dist_max = 2.0 + vh**2 / (2 * G) + 0.5 * vh
    tilt = _tilt_deg(x)
    moving = (np.linalg.norm(x[:, 3:6], axis=1) >= 0.3) | (np.linalg.norm(x[:, 9:12], axis=1) >= 0.2)
    assert t[-1] >= 5.5, f"only {t[-1]:.2f} s observed after the kill"
    assert not moving[-1], f"not at rest at the end: {x[-1]}"
    rest_s = float(t[np.nonzero(moving)[0][-1] + 1]) if moving.any() else 0.0
    figures = {
        "max_tilt_deg": float(np.max(tilt)),
        "late_tilt_deg": float(np.max(tilt[t >= 1.5])),
        "altitude_loss_m": float(x0[2] - np.min(x[:, 2])),
        "horizontal_m": float(np.max(np.linalg.norm(x[:, 0:2] - x0[0:2], axis=1))),
        "rest_s": rest_s,
    }
    assert figures["max_tilt_deg"] < 90.0, figures
    assert figures["late_tilt_deg"] <= 30.0, figures
    assert figures["altitude_loss_m"] <= loss_max, (figures, loss_max)
    assert figures["horizontal_m"] <= dist_max, (figures, dist_max)
    assert rest_s <= 5.0, figures
    return figures


def _kill_mid_flight(procs, ros_node, sig: int, at_s: float, clock=LOCKSTEP, plant_args=()) -> tuple:
    start_nodes(procs, clock=clock, plant_args=plant_args)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(THESIS)
    procs.wait_for(lambda: rec.status(1) is not None, 60.0, "the mission's first plan", spin=ros_node)
    start = rec.mission_start_s(1)
    procs.wait_for(lambda: rec.odom[-1][0] >= start + at_s, 120.0, f"{at_s} s of the mission", spin=ros_node)
    procs["planner"].signal_group(sig)
    planner_gone(ros_node, procs)
    procs.wait_for(lambda: _failsafe_statuses(rec), 30.0, "the plant's failsafe", ["plant"], ros_node)
    engaged_s = _failsafe_statuses(rec)[0][0]
    procs.wait_for(
        lambda: rec.odom[-1][0] >= engaged_s + OBSERVE_S, 60.0, "the recovery", ["plant"], ros_node
    )
    return rec, engaged_s


def _kill_state_index(rec: Recorder, engaged_s: float) -> int:
    """Index of the odometry at the kill: the last sample the planner could have answered."""
    times = np.array([t for t, _ in rec.odom])
    commands = [t for t, _ in rec.commands if t < engaged_s]
    last_answer_s = commands[-1] if commands else engaged_s
    return int(np.searchsorted(times, last_answer_s - 1e-9))


def test_lockstep_planner_frozen_mid_manoeuvre_the_failsafe_recovers(procs: ProcessGroup, ros_node) -> None:
    rec, engaged_s = _kill_mid_flight(procs, ros_node, signal.SIGSTOP, 2.5)
    times = np.array([t for t, _ in rec.odom])
    states = np.array([x for _, x in rec.odom])
    k = _kill_state_index(rec, engaged_s)
    x_kill = states[k]
    # Mid-manoeuvre: moving fast and tilted (a hover-thrust failsafe fails from here).
    assert np.linalg.norm(x_kill[3:6]) > 3.0 and _tilt_deg(x_kill[None])[0] > 15.0, x_kill
    _judge_recovery(times[k:], states[k:])
    procs.wait_for_output("plant", r"failsafe engaged: no answer for step", 5.0, fail_on_exit=["plant"])
    procs["planner"].signal_group(signal.SIGCONT)
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def _fly_with_window(procs, ros_node, mission, name: str, after_s: float, length_s: float) -> tuple:
    """Start a lockstep flight and set the plant's drop window ``name`` relative to the mission start."""
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(mission)
    procs.wait_for(lambda: rec.status(1) is not None, 60.0, "the mission's first plan", spin=ros_node)
    start = rec.mission_start_s(1)
    window = [start + after_s, start + after_s + length_s]
    set_plant_parameters(ros_node, procs, {name: window})
    assert rec.odom[-1][0] < window[0], "the window must be set before it begins"
    return rec, start, window


def test_lost_setpoints_engage_the_failsafe_which_releases_on_a_steady_stream(procs, ros_node) -> None:
    rec, start, window = _fly_with_window(procs, ros_node, THESIS, "faults.setpoint_drop_windows_s", 3.0, 0.3)
    rec.wait_captured(procs, 1)

    assert judge_flight(*rec.samples_since(start), THESIS).success
    values = rec.plant[-1][2]
    assert int(values["dropped_setpoints"]) >= 1  # the answers to the steps inside the window
    assert int(values["failsafe_releases"]) >= 1 and values["failsafe_active"] == "false"
    procs.wait_for_output("plant", r"failsafe engaged: setpoint older than 0\.05 s \(simulated time\)", 5.0)
    procs.wait_for_output("plant", r"failsafe released at .*: 2\d steps answered in a row", 5.0)
    engaged = [t for t, _ in _failsafe_statuses(rec)]
    assert engaged and window[0] + 0.05 - 0.02 <= engaged[0] <= window[1] + 0.02
    t, x = rec.samples_since(start)
    assert np.max(_tilt_deg(x)) < 90.0
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def test_lost_odometry_hands_over_to_the_failsafe_and_is_counted(procs, ros_node) -> None:
    rec, start, window = _fly_with_window(procs, ros_node, SHORT, "faults.odom_drop_windows_s", 1.0, 0.5)
    procs.wait_for(lambda: rec.odom[-1][0] > window[1] + 3.0, 60.0, "the flight after the gap", spin=ros_node)

    times = np.array([t for t, _ in rec.odom])
    inside = (times >= window[0]) & (times < window[1])
    assert not inside.any(), times[inside]  # nothing published in the window
    procs.wait_for(
        lambda: int(rec.plant[-1][2]["dropped_odometry"]) == 50, 10.0, "the plant's count", spin=ros_node
    )
    engaged = [t for t, _ in _failsafe_statuses(rec)]
    assert engaged and window[0] <= engaged[0] <= window[0] + 0.1  # held 0.05 s, then the failsafe
    _, x = rec.samples_since(start)
    assert np.max(_tilt_deg(x)) < 90.0
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def test_odometry_noise_and_delay_are_applied(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    std_m, delay_s = 0.05, 0.2
    args = ["-p", f"faults.odom_noise_std:=[{std_m}, 0.0, 0.0, 0.0]", "-p", f"faults.odom_delay_s:={delay_s}"]
    procs.start("plant", [*_plant_command(), "--ros-args", *REALTIME, *args])
    rec = Recorder(ros_node)
    lags = []

    def lag() -> None:
        if rec.odom:
            lags.append(ros_node.node.get_clock().now().nanoseconds * 1e-9 - rec.odom[-1][0])

    procs.wait_for(lambda: (lag(), len(rec.odom) >= 300)[1], 60.0, "300 odometry samples", spin=ros_node)
    positions = np.array([x[0:3] for _, x in rec.odom[-300:]])
    # The failsafe holds the origin (no planner); the spread is the injected noise (n = 300: +-12 %).
    np.testing.assert_allclose(positions.std(axis=0), std_m, rtol=0.25)
    assert np.min(lags) >= delay_s - 0.01  # a measurement is never published early
    procs.wait_for_output("plant", r"odometry faults drop \[\], delay 0\.2 s, noise std \[0\.05", 5.0)
    assert procs.stop_all() == {"plant": 0}, procs.report()


def test_bad_fault_parameters_are_refused(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    procs.start("plant", [*_plant_command(), "--ros-args", *LOCKSTEP, "-p", "faults.odom_delay_s:=0.1"])
    assert procs["plant"].wait(60.0) != 0
    assert "faults.odom_delay_s needs clock_mode realtime" in procs["plant"].output()
    procs.start(
        "plant2", [*_plant_command(), "--ros-args", *REALTIME, "-p", "faults.odom_drop_windows_s:=[2.0]"]
    )
    assert procs["plant2"].wait(60.0) != 0
    assert "must be pairs" in procs["plant2"].output()


def test_land_action_lands_after_the_planner_is_lost(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    start_nodes(procs, plant_args=["-p", "failsafe_action:=land"])
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    rec.wait_captured(procs, 1, hold_s=0.2)
    procs["planner"].signal_group(signal.SIGKILL)
    planner_gone(ros_node, procs)
    procs.wait_for(lambda: _failsafe_statuses(rec), 30.0, "the plant's failsafe", ["plant"], ros_node)
    engaged_s = _failsafe_statuses(rec)[0][0]
    fall_s = SHORT.final_position_m[2] / 0.5  # failsafe_land_speed_mps
    procs.wait_for(
        lambda: rec.odom[-1][0] >= engaged_s + fall_s + 3.0, 60.0, "the landing", ["plant"], ros_node
    )
    t, x = rec.samples_since(engaged_s)
    assert abs(x[-1, 2]) < 0.05 and np.linalg.norm(x[-1, 3:6]) < 0.05  # on the ground (z = 0), at rest
    assert np.linalg.norm(x[-1, 0:2] - SHORT.final_position_m[0:2]) < 0.3  # below where it was
    assert np.min(x[:, 2]) > -0.2 and np.min(np.diff(x[:, 2]) / np.diff(t)) > -0.7  # a descent, not a fall
    procs.wait_for(lambda: rec.plant[-1][2]["failsafe_phase"] == "landed", 10.0, "landed", spin=ros_node)
    assert procs.stop("plant") == 0, procs.report()


def _plant_command() -> list[str]:
    from ros_harness import executable

    return [executable("plant")]


def test_fault_free_defaults_change_nothing() -> None:
    # Every fault is off by default: the windows are [0, 0] (none), no delay, no noise.
    faults = CFG.plant.faults
    assert list(faults.odom_drop_windows_s) == [0.0, 0.0] == list(faults.setpoint_drop_windows_s)
    assert faults.odom_delay_s == 0.0 and list(faults.odom_noise_std) == [0.0] * 4
    assert math.isclose(CFG.plant.setpoint_hold_s, 0.05)


def test_the_attitude_guard_takes_over_from_a_planner_that_rolls_the_vehicle_over(procs, ros_node) -> None:
    """A commander that keeps rolling the vehicle (hover thrust, a fifth of the roll torque limit).

    The plant's failsafe takes over as the tilt passes failsafe_tilt_rad, whatever the setpoints,
    levels the vehicle, hands back only once it is upright and still, and catches it again. With
    a constant torque tau from rest the roll rate at the guard is sqrt(2 (tau / I) theta_g); the
    failsafe stops it at the full torque, so the overshoot is theta_g tau / tau_max (0.34 rad),
    plus a step (5 ms) at that rate and 0.1 rad of margin.
    """

    from msg_adapters import time_from_seconds, wrench_from_control
    from vhmpc_ros.core.model import hover_input

    guard_rad = CFG.plant.failsafe_tilt_rad
    torque_nm = 0.2 * CFG.limits.torque_xy_max_nm
    rec, pub = start_plant_with_commander(procs, ros_node)
    hover = hover_input(CFG.vehicle)
    roll = hover + np.array([0.0, torque_nm, 0.0, 0.0])
    state = {"roll_from_s": None}

    def send() -> None:
        stamp = time_from_seconds(ros_node.node.get_clock().now().nanoseconds * 1e-9)
        rolling = len(rec.odom) > 200  # a steady stream first: the failsafe releases
        if rolling and state["roll_from_s"] is None:
            state["roll_from_s"] = rec.odom[-1][0]
        pub.publish(wrench_from_control(roll if rolling else hover, stamp))

    def trips() -> int:
        return int(rec.plant[-1][2]["attitude_guard_trips"]) if rec.plant else 0

    timer = ros_node.node.create_timer(0.01, send)
    try:
        procs.wait_for(lambda: trips() >= 2, 60.0, "the guard tripping twice", ["plant"], ros_node)
    finally:
        ros_node.node.destroy_timer(timer)
    t = np.array([s for s, _ in rec.odom])
    x = np.array([v for _, v in rec.odom])
    rolled = t >= state["roll_from_s"]
    tilt = np.radians(_tilt_deg(x[rolled]))
    rate_at_guard = math.sqrt(2.0 * torque_nm / CFG.vehicle.inertia_xx_kgm2 * guard_rad)
    bound = guard_rad * (1.0 + torque_nm / CFG.limits.torque_xy_max_nm) + 0.005 * rate_at_guard + 0.1
    assert guard_rad < np.max(tilt) <= bound, (np.max(tilt), bound)
    values = rec.plant[-1][2]
    assert int(values["failsafe_releases"]) >= 2  # the first stream, then once upright after the trip
    procs.wait_for_output("plant", r"failsafe engaged: tilt \d+ deg past the attitude guard \(97 deg\)", 5.0)
    assert procs.stop_all() == {"plant": 0}, procs.report()
