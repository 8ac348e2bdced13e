"""Property tests of msg_adapters: round trips, angle edge cases, bad input rejected with a reason."""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Pose, PoseArray, WrenchStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from msg_adapters import (
    AdapterError,
    DiagnosticLevel,
    control_from_wrench,
    diagnostics_from_report,
    euler_from_quaternion,
    mission_from_pose_array,
    odometry_from_state,
    path_from_plan,
    pose_array_from_mission,
    quaternion_from_euler,
    rotation_matrix_from_quaternion,
    seconds_from_time,
    state_from_odometry,
    time_from_seconds,
    unwrap_near,
    wrap_angle,
    wrench_from_control,
)
from vhmpc_ros.core.model import rotation_matrix
from vhmpc_ros.core.params import Mission

PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=150)
ANGLE_TOL = 1e-9
NON_FINITE = [math.nan, math.inf, -math.inf]


def angle_diff(a: float, b: float) -> float:
    """Return |a - b| modulo 2 pi."""
    return abs(wrap_angle(a - b))


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


near_pi = st.sampled_from([math.pi, -math.pi]).flatmap(lambda c: finite(-1e-6, 1e-6).map(lambda d: c + d))
yaw = st.one_of(finite(-4 * math.pi, 4 * math.pi), near_pi)
roll = finite(-math.pi + 1e-6, math.pi - 1e-6)
pitch_to_limit = st.one_of(finite(-1.5, 1.5), st.sampled_from([1.2, -1.2, 1.5, -1.5]))


def state_strategy() -> st.SearchStrategy[np.ndarray]:
    return st.tuples(
        hnp.arrays(float, 3, elements=finite(-1e3, 1e3)),
        hnp.arrays(float, 3, elements=finite(-50, 50)),
        roll,
        pitch_to_limit,
        finite(-math.pi, math.pi),
        hnp.arrays(float, 3, elements=finite(-10, 10)),
    ).map(lambda t: np.concatenate([t[0], t[1], [t[2], t[3], t[4]], t[5]]))


# ---------------------------------------------------------------- rotations


@PROPERTY
@given(roll, pitch_to_limit, yaw)
def test_euler_quaternion_round_trip(phi: float, theta: float, psi: float) -> None:
    q = quaternion_from_euler(phi, theta, psi)
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    phi2, theta2, psi2 = euler_from_quaternion(q)
    assert angle_diff(phi2, phi) < ANGLE_TOL
    assert abs(theta2 - theta) < ANGLE_TOL
    assert angle_diff(psi2, psi) < ANGLE_TOL
    assert -math.pi <= phi2 <= math.pi and -math.pi <= psi2 <= math.pi


@PROPERTY
@given(finite(-10, 10), finite(-10, 10), finite(-10, 10))
def test_euler_of_any_attitude_reproduces_the_rotation(phi: float, theta: float, psi: float) -> None:
    # Any angles, pitch beyond +-pi/2 included: the angles may differ but the attitude may not.
    r_model = rotation_matrix(phi, theta, psi)
    q = quaternion_from_euler(phi, theta, psi)
    np.testing.assert_allclose(rotation_matrix_from_quaternion(q), r_model, atol=1e-12)
    np.testing.assert_allclose(rotation_matrix(*euler_from_quaternion(q)), r_model, atol=1e-9)


@pytest.mark.parametrize("theta", [math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-12])
def test_gimbal_lock_is_finite_and_keeps_the_attitude(theta: float) -> None:
    q = quaternion_from_euler(0.3, theta, -0.7)
    angles = euler_from_quaternion(q)
    assert all(math.isfinite(a) for a in angles)
    np.testing.assert_allclose(rotation_matrix(*angles), rotation_matrix(0.3, theta, -0.7), atol=1e-9)


@PROPERTY
@given(roll, finite(-1.5, 1.5), yaw, finite(1e-3, 1e3), st.booleans())
def test_quaternion_scale_and_sign_do_not_matter(phi, theta, psi, scale, negate) -> None:
    q = np.array(quaternion_from_euler(phi, theta, psi)) * scale * (-1 if negate else 1)
    np.testing.assert_allclose(
        euler_from_quaternion(q), euler_from_quaternion(q / np.linalg.norm(q)), atol=ANGLE_TOL
    )


@pytest.mark.parametrize(
    "q, reason",
    [
        ((0, 0, 0, 0), "norm"),
        ((0, 0, 1e-9, 0), "norm"),
        ((math.nan, 0, 0, 1), "non-finite"),
        ((0, math.inf, 0, 1), "non-finite"),
        ((0, 0, 1), "4 components"),
    ],
)
def test_bad_quaternion_rejected(q, reason: str) -> None:
    with pytest.raises(AdapterError, match=reason):
        euler_from_quaternion(q)


@pytest.mark.parametrize("bad", NON_FINITE)
def test_non_finite_euler_rejected(bad: float) -> None:
    with pytest.raises(AdapterError, match="non-finite"):
        quaternion_from_euler(0.0, bad, 0.0)


@PROPERTY
@given(finite(-100, 100), finite(-100, 100))
def test_unwrap_near_picks_the_closest_turn(angle: float, reference: float) -> None:
    out = unwrap_near(angle, reference)
    assert angle_diff(out, angle) < 1e-9
    assert abs(out - reference) <= math.pi + 1e-9


# ---------------------------------------------------------------- stamps


@PROPERTY
@given(finite(0, 2e9))
def test_stamp_round_trip(t: float) -> None:
    stamp = time_from_seconds(t)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert abs(seconds_from_time(stamp) - t) <= 1e-9 + 1e-15 * t


def test_stamp_rounds_up_into_the_next_second() -> None:
    assert time_from_seconds(2.9999999999) == Time(sec=3, nanosec=0)


@pytest.mark.parametrize("t", [-1.0, 2.0**31, 1.797693134862316e299])
def test_stamp_out_of_range_is_rejected_with_a_reason(t: float) -> None:
    with pytest.raises(AdapterError, match="outside"):
        time_from_seconds(t)


def test_rclpy_time_accepted_as_stamp() -> None:
    from rclpy.time import Time as RclpyTime

    msg = wrench_from_control(np.zeros(4), RclpyTime(seconds=7, nanoseconds=5))
    assert msg.header.stamp == Time(sec=7, nanosec=5)


@pytest.mark.parametrize("t", [-0.5, 2.0**31, "soon", None, *NON_FINITE])
def test_bad_stamp_rejected(t: float) -> None:
    with pytest.raises(AdapterError, match="stamp"):
        time_from_seconds(t)


# ---------------------------------------------------------------- odometry


@PROPERTY
@given(state_strategy(), finite(0, 1e6))
def test_state_odometry_round_trip(x: np.ndarray, t: float) -> None:
    msg = odometry_from_state(x, t)
    assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
    # REP 105: the twist is the world velocity seen in the body frame.
    v_body = [msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z]
    np.testing.assert_allclose(v_body, rotation_matrix(*x[6:9]).T @ x[3:6], atol=1e-12)
    back = state_from_odometry(msg)
    np.testing.assert_allclose(
        back[[0, 1, 2, 3, 4, 5, 7, 9, 10, 11]], x[[0, 1, 2, 3, 4, 5, 7, 9, 10, 11]], atol=1e-9
    )
    assert angle_diff(back[6], x[6]) < ANGLE_TOL and angle_diff(back[8], x[8]) < ANGLE_TOL


def test_twist_is_in_the_body_frame() -> None:
    # Yawed +90 deg and flying world +x: the body sees the motion along its -y (right).
    x = np.zeros(12)
    x[3], x[8], x[11] = 2.0, math.pi / 2, 0.4
    msg = odometry_from_state(x, Time(sec=5))
    lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
    np.testing.assert_allclose([lin.x, lin.y, lin.z], [0.0, -2.0, 0.0], atol=1e-12)
    assert (ang.x, ang.y, ang.z) == (0.0, 0.0, 0.4)
    assert msg.header.stamp == Time(sec=5)


def test_yaw_reference_gives_continuous_yaw() -> None:
    x = np.zeros(12)
    x[8] = 3.0 * math.pi / 2  # reported as -pi/2
    msg = odometry_from_state(x, 0.0)
    assert state_from_odometry(msg)[8] == pytest.approx(-math.pi / 2)
    assert state_from_odometry(msg, yaw_reference_rad=4.5)[8] == pytest.approx(3 * math.pi / 2)


ODOM_FIELDS = [
    (part, attr, c)
    for part, attr, comps in (
        ("pose", "position", "xyz"),
        ("pose", "orientation", "xyzw"),
        ("twist", "linear", "xyz"),
        ("twist", "angular", "xyz"),
    )
    for c in comps
]


@pytest.mark.parametrize("bad", NON_FINITE)
@pytest.mark.parametrize("part, attr, c", ODOM_FIELDS)
def test_non_finite_odometry_rejected_naming_the_field(part: str, attr: str, c: str, bad: float) -> None:
    msg = odometry_from_state(np.zeros(12), 0.0)
    setattr(getattr(getattr(getattr(msg, part), part), attr), c, bad)
    with pytest.raises(AdapterError, match=rf"non-finite .* {part}\.{attr}\.{c}"):
        state_from_odometry(msg)


def test_zero_orientation_odometry_rejected() -> None:
    msg = odometry_from_state(np.zeros(12), 0.0)
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(AdapterError, match="norm"):
        state_from_odometry(msg)


@pytest.mark.parametrize(
    "frame_id, child_frame_id, field",
    [
        ("map", "base_link", "header.frame_id"),
        ("", "base_link", "header.frame_id"),
        ("odom", "imu", "child_frame_id"),
    ],
)
def test_wrong_odometry_frame_rejected(frame_id: str, child_frame_id: str, field: str) -> None:
    msg = odometry_from_state(np.zeros(12), 0.0, frame_id=frame_id, child_frame_id=child_frame_id)
    with pytest.raises(AdapterError, match=field):
        state_from_odometry(msg)
    state_from_odometry(msg, frame_ids=None, child_frame_ids=None)  # checks can be switched off
    state_from_odometry(msg, frame_ids=[frame_id], child_frame_ids=[child_frame_id])


@pytest.mark.parametrize("index", range(12))
@pytest.mark.parametrize("bad", NON_FINITE)
def test_non_finite_state_never_becomes_odometry(index: int, bad: float) -> None:
    x = np.zeros(12)
    x[index] = bad
    with pytest.raises(AdapterError, match="non-finite"):
        odometry_from_state(x, 0.0)


def test_wrong_state_shape_rejected() -> None:
    with pytest.raises(AdapterError, match="shape"):
        odometry_from_state(np.zeros(9), 0.0)


# ---------------------------------------------------------------- waypoints

THESIS = Mission(
    waypoints_m=np.array([[10, 10, 15], [10, 10, 0], [13, 18, 20], [10, 10, 15]], dtype=float),
    final_position_m=np.array([10.0, 10.0, 5.0]),
    final_yaw_rad=0.0,
)


def poses(points, frame_id: str = "odom") -> PoseArray:
    msg = PoseArray()
    msg.header.frame_id = frame_id
    for p in points:
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
        msg.poses.append(pose)
    return msg


def distinct_consecutive(points: np.ndarray) -> bool:
    return bool(np.all(np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-3))


@PROPERTY
@given(
    st.integers(0, 6)
    .flatmap(lambda n: hnp.arrays(float, (n + 1, 3), elements=finite(-100, 100)))
    .filter(distinct_consecutive),
    yaw,
)
def test_mission_pose_array_round_trip(points: np.ndarray, final_yaw: float) -> None:
    mission = Mission(points[:-1], points[-1], final_yaw)
    msg = pose_array_from_mission(mission, 12.5)
    assert len(msg.poses) == len(points) and msg.header.frame_id == "odom"
    back = mission_from_pose_array(msg)
    assert back.waypoints_m.shape == (len(points) - 1, 3)
    np.testing.assert_array_equal(back.waypoints_m, mission.waypoints_m)
    np.testing.assert_array_equal(back.final_position_m, mission.final_position_m)
    assert angle_diff(back.final_yaw_rad, final_yaw) < ANGLE_TOL


def test_thesis_mission_from_a_bare_topic_pub_message() -> None:
    # What `ros2 topic pub` sends: no frame, default (identity) orientations.
    mission = mission_from_pose_array(poses([*THESIS.waypoints_m, THESIS.final_position_m], frame_id=""))
    np.testing.assert_array_equal(mission.targets(), THESIS.targets())
    np.testing.assert_array_equal(mission.final_state(), THESIS.final_state())


def test_single_pose_is_a_rest_point_without_waypoints() -> None:
    msg = poses([[1.0, 2.0, 3.0]])
    o = msg.poses[0].orientation
    o.x, o.y, o.z, o.w = quaternion_from_euler(0.0, 0.0, 1.0)
    mission = mission_from_pose_array(msg)
    assert mission.waypoints_m.shape == (0, 3)
    np.testing.assert_array_equal(mission.final_position_m, [1.0, 2.0, 3.0])
    assert mission.final_yaw_rad == pytest.approx(1.0)


def test_final_yaw_ignores_roll_and_pitch_of_the_last_pose() -> None:
    msg = poses([[0, 0, 1], [0, 0, 2]])
    o = msg.poses[-1].orientation
    o.x, o.y, o.z, o.w = (2 * v for v in quaternion_from_euler(0.2, -0.3, -2.5))  # not unit: normalised
    assert mission_from_pose_array(msg).final_yaw_rad == pytest.approx(-2.5)


def test_interior_orientations_are_ignored() -> None:
    msg = poses([[0, 0, 1], [0, 0, 2]])
    msg.poses[0].orientation.w = 0.0  # zero quaternion on an interior waypoint: not used
    assert mission_from_pose_array(msg).waypoints_m.shape == (1, 3)


def test_empty_pose_array_rejected() -> None:
    with pytest.raises(AdapterError, match="empty"):
        mission_from_pose_array(PoseArray())


POSE_FIELDS = [("position", c) for c in "xyz"] + [("orientation", c) for c in "xyzw"]


@pytest.mark.parametrize("bad", NON_FINITE)
@pytest.mark.parametrize("index", [0, 2])
@pytest.mark.parametrize("attr, c", POSE_FIELDS)
def test_non_finite_waypoint_rejected_naming_the_pose(attr: str, c: str, index: int, bad: float) -> None:
    msg = poses([[0, 0, 1], [0, 0, 2], [0, 0, 3]])
    setattr(getattr(msg.poses[index], attr), c, bad)
    with pytest.raises(AdapterError, match=rf"non-finite .* poses\[{index}\]\.{attr}\.{c}"):
        mission_from_pose_array(msg)


def test_zero_quaternion_on_the_final_pose_rejected() -> None:
    msg = poses([[0, 0, 1], [0, 0, 2]])
    msg.poses[-1].orientation.w = 0.0
    with pytest.raises(AdapterError, match=r"poses\[1\] \(final rest point\) orientation: .*norm"):
        mission_from_pose_array(msg)


@pytest.mark.parametrize("offset_m", [0.0, 1e-7, 9e-7])
def test_consecutive_duplicates_rejected(offset_m: float) -> None:
    msg = poses([[0, 0, 1], [5, 5, 5], [5, 5, 5 + offset_m], [0, 0, 2]])
    with pytest.raises(AdapterError, match=r"poses\[1\] and poses\[2\] .*duplicate"):
        mission_from_pose_array(msg)


def test_close_but_distinct_and_repeated_non_consecutive_points_accepted() -> None:
    # The thesis mission itself visits (10,10,15) twice, not consecutively.
    mission = mission_from_pose_array(poses([[0, 0, 1], [0, 0, 1 + 1e-5], [0, 0, 1], [0, 0, 3]]))
    assert mission.waypoints_m.shape == (3, 3)


@pytest.mark.parametrize("frame_id", ["map", "base_link", "world"])
def test_waypoints_in_a_foreign_frame_rejected(frame_id: str) -> None:
    with pytest.raises(AdapterError, match="frame"):
        mission_from_pose_array(poses([[0, 0, 1]], frame_id=frame_id))


def test_non_finite_mission_never_becomes_a_message() -> None:
    with pytest.raises(AdapterError, match="non-finite"):
        pose_array_from_mission(Mission(np.array([[0, math.nan, 1.0]]), np.array([0, 0, 2.0])), 0.0)
    with pytest.raises(AdapterError, match="non-finite"):
        pose_array_from_mission(Mission(np.zeros((0, 3)), np.array([0, 0, 2.0]), math.inf), 0.0)


# ---------------------------------------------------------------- wrench


@PROPERTY
@given(hnp.arrays(float, 4, elements=finite(-1e6, 1e6)), finite(0, 1e6))
def test_control_wrench_round_trip(u: np.ndarray, t: float) -> None:
    msg = wrench_from_control(u, t)
    assert msg.header.frame_id == "base_link"
    assert (msg.wrench.force.x, msg.wrench.force.y) == (0.0, 0.0)
    np.testing.assert_array_equal(control_from_wrench(msg), u)


@PROPERTY
@given(hnp.arrays(float, 4, elements=st.floats(allow_nan=True, allow_infinity=True)))
def test_wrench_is_never_non_finite(u: np.ndarray) -> None:
    try:
        msg = wrench_from_control(u, 1.0)
    except AdapterError as exc:
        assert not np.all(np.isfinite(u)) and "non-finite" in str(exc)
        return
    w = msg.wrench
    assert np.all(np.isfinite([w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]))


def test_wrong_control_shape_rejected() -> None:
    with pytest.raises(AdapterError, match="shape"):
        wrench_from_control(np.zeros(3), 0.0)


@pytest.mark.parametrize("bad", NON_FINITE)
@pytest.mark.parametrize("attr, c", [(a, c) for a in ("force", "torque") for c in "xyz"])
def test_non_finite_wrench_rejected_naming_the_field(attr: str, c: str, bad: float) -> None:
    msg = WrenchStamped()
    setattr(getattr(msg.wrench, attr), c, bad)
    with pytest.raises(AdapterError, match=rf"non-finite .* {attr}\.{c}"):
        control_from_wrench(msg)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_lateral_force_rejected(axis: str) -> None:
    msg = wrench_from_control(np.array([4.6, 0, 0, 0]), 0.0)
    setattr(msg.wrench.force, axis, 0.1)
    with pytest.raises(AdapterError, match="lateral force"):
        control_from_wrench(msg)


def test_wrench_frame_checked() -> None:
    msg = wrench_from_control(np.array([4.6, 0, 0, 0]), 0.0, frame_id="odom")
    with pytest.raises(AdapterError, match="frame 'odom'") as refused:
        control_from_wrench(msg)
    assert "wrench header.frame_id" in str(refused.value)  # which field of which message
    msg.header.frame_id = ""  # a bare `ros2 topic pub`
    np.testing.assert_array_equal(control_from_wrench(msg), [4.6, 0, 0, 0])


# ---------------------------------------------------------------- path


@PROPERTY
@given(
    st.integers(1, 30).flatmap(
        lambda n: st.tuples(
            hnp.arrays(float, n, elements=finite(0, 60)).map(np.sort),
            st.lists(state_strategy(), min_size=n, max_size=n).map(np.array),
        )
    )
)
def test_path_from_plan(plan) -> None:
    times, states = plan
    msg = path_from_plan(times, states, Time(sec=100, nanosec=250_000_000))
    assert msg.header.frame_id == "odom" and len(msg.poses) == len(times)
    for t, x, pose in zip(times, states, msg.poses, strict=True):
        assert pose.header.frame_id == "odom"
        assert seconds_from_time(pose.header.stamp) == pytest.approx(100.25 + t, abs=1e-9)
        p, o = pose.pose.position, pose.pose.orientation
        assert (p.x, p.y, p.z) == tuple(x[0:3])
        np.testing.assert_allclose(
            rotation_matrix_from_quaternion([o.x, o.y, o.z, o.w]), rotation_matrix(*x[6:9]), atol=1e-12
        )


def test_bad_plans_rejected() -> None:
    x = np.zeros((2, 12))
    with pytest.raises(AdapterError, match="shape"):
        path_from_plan([0.0, 0.1, 0.2], x, 0.0)
    with pytest.raises(AdapterError, match="decrease"):
        path_from_plan([0.2, 0.1], x, 0.0)
    x[1, 7] = math.nan
    with pytest.raises(AdapterError, match="non-finite"):
        path_from_plan([0.0, 0.1], x, 0.0)


# ---------------------------------------------------------------- diagnostics


def test_diagnostics_report() -> None:
    values = {
        "solve_ms": 12.3456789012,
        "status": "solved",
        "active_waypoint": 2,
        "cost": math.nan,
        "horizon_s": math.inf,
        "fallback": False,
        "stale": np.bool_(True),
        "count": np.int64(7),
    }
    msg = diagnostics_from_report("vhmpc_planner: solve", DiagnosticLevel.WARN, "slow", values, 3.5)
    assert seconds_from_time(msg.header.stamp) == 3.5
    (status,) = msg.status
    assert status.level == DiagnosticStatus.WARN
    assert (status.name, status.message, status.hardware_id) == ("vhmpc_planner: solve", "slow", "vhmpc")
    assert {kv.key: kv.value for kv in status.values} == {
        "solve_ms": "12.3456789",
        "status": "solved",
        "active_waypoint": "2",
        "cost": "nan",
        "horizon_s": "inf",
        "fallback": "false",
        "stale": "true",
        "count": "7",
    }
    assert [kv.key for kv in status.values] == list(values)


@PROPERTY
@given(
    st.dictionaries(
        st.text(max_size=8),
        st.one_of(st.floats(), st.integers(), st.text(max_size=8), st.booleans()),
        max_size=6,
    ),
    st.integers(-5, 300),
    st.one_of(st.floats(), st.builds(Time, sec=st.integers(0, 2**31 - 1), nanosec=st.integers(0, 2 * 10**9))),
)
def test_diagnostics_never_raise(values, level, stamp) -> None:
    msg = diagnostics_from_report("x", level, "m", values, stamp)
    (status,) = msg.status
    assert status.level in (bytes([lvl]) for lvl in DiagnosticLevel)
    assert len(status.values) == len(values)
    assert all(isinstance(kv.value, str) for kv in status.values)
    if level not in list(DiagnosticLevel):
        assert status.level == DiagnosticStatus.ERROR and "invalid level" in status.message
