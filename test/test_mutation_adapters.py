"""Exact outcomes of the adapters that the property tests leave free (found by `make mutate`).

What a viewer draws (every field of a fixed scene's markers), what an operator reads (the
words of each refusal, the diagnostics' formatting), and the edges of stamps, shapes and
frames.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseArray, WrenchStamped
from visualization_msgs.msg import Marker

from msg_adapters import AdapterError
from msg_adapters.diagnostics import DiagnosticLevel, diagnostics_from_report, format_value
from msg_adapters.markers import MissionScene, Trail, deletions, markers_from_scene, scene_knots
from msg_adapters.odometry import odometry_from_state, state_from_odometry
from msg_adapters.path import path_from_plan
from msg_adapters.rotations import normalized_quaternion, wrap_angle
from msg_adapters.stamps import as_time, seconds_from_time, time_from_seconds
from msg_adapters.validation import as_finite_array, require_finite, require_frame
from msg_adapters.waypoints import final_orientation_norm, mission_from_pose_array, pose_array_from_mission
from msg_adapters.wrench import control_from_wrench, wrench_from_control
from test_adapters import poses
from vhmpc_ros.core.params import Mission


def rgba(c) -> tuple[float, float, float, float]:
    return (round(c.r, 6), round(c.g, 6), round(c.b, 6), round(c.a, 6))


def xyz(p) -> tuple[float, float, float]:
    return (p.x, p.y, p.z)


SCENE = MissionScene(
    targets_m=np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]),
    passed=np.array([True, False, False]),
    active=1,
    tolerance_m=0.5,
    final_yaw_rad=math.pi / 2,
    trail_m=np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]),
    knots_m=np.array([[0.0, 0.0, 1.0]]),
)


def test_every_field_of_a_fixed_scene_is_what_a_viewer_is_to_draw() -> None:
    msg, drawn = markers_from_scene(SCENE, 12.5, frame_id="map", shown={("old", 3)})
    m = {(k.ns, k.id, k.action): k for k in msg.markers}
    assert [(k.ns, k.id) for k in msg.markers] == [
        ("waypoints", 0), ("waypoint_labels", 0), ("waypoints", 1), ("waypoint_labels", 1),
        ("final", 0), ("final", 1), ("trail", 0), ("plan_knots", 0), ("old", 3),
    ]  # fmt: skip
    assert drawn == frozenset((k.ns, k.id) for k in msg.markers[:-1])
    for k in msg.markers:
        assert k.header.frame_id == "map"
        assert (k.header.stamp.sec, k.header.stamp.nanosec) == (12, 500_000_000)
    for k in msg.markers[:-1]:
        assert k.action == Marker.ADD
    sphere0, sphere1 = m["waypoints", 0, Marker.ADD], m["waypoints", 1, Marker.ADD]
    assert sphere0.type == Marker.SPHERE
    assert xyz(sphere0.pose.position) == (1.0, 2.0, 3.0)
    assert xyz(sphere0.scale) == (1.0, 1.0, 1.0)  # diameter 2 rho
    assert (sphere0.pose.orientation.x, sphere0.pose.orientation.w) == (0.0, 1.0)
    assert rgba(sphere0.color) == (0.2, 0.75, 0.3, 0.35)  # passed: green, see-through
    assert rgba(sphere1.color) == (1.0, 0.55, 0.0, 0.35)  # active: orange
    label = m["waypoint_labels", 1, Marker.ADD]
    assert label.type == Marker.TEXT_VIEW_FACING
    assert label.text == "2 active"
    assert m["waypoint_labels", 0, Marker.ADD].text == "1 passed"
    assert xyz(label.pose.position) == (4.0, 5.0, 6.0 + 0.5 + 0.25)
    assert label.scale.z == 0.25
    assert rgba(label.color) == (1.0, 1.0, 1.0, 1.0)
    final = m["final", 0, Marker.ADD]
    assert final.type == Marker.SPHERE and xyz(final.pose.position) == (7.0, 8.0, 9.0)
    assert rgba(final.color) == (0.6, 0.6, 0.6, 0.35)  # pending: grey
    arrow = m["final", 1, Marker.ADD]
    assert arrow.type == Marker.ARROW and xyz(arrow.pose.position) == (7.0, 8.0, 9.0)
    q = arrow.pose.orientation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)
    assert xyz(arrow.scale) == (0.6, 0.06, 0.06)
    assert rgba(arrow.color) == (0.6, 0.6, 0.6, 1.0)
    trail = m["trail", 0, Marker.ADD]
    assert trail.type == Marker.LINE_STRIP and trail.scale.x == 0.04
    assert [xyz(p) for p in trail.points] == [(0.0, 0.0, 0.0), (1.0, 1.0, 1.0)]
    assert rgba(trail.color) == (0.15, 0.45, 0.95, 1.0)
    knots = m["plan_knots", 0, Marker.ADD]
    assert knots.type == Marker.SPHERE_LIST and xyz(knots.scale) == (0.12, 0.12, 0.12)
    assert [xyz(p) for p in knots.points] == [(0.0, 0.0, 1.0)]
    assert rgba(knots.color) == (0.85, 0.2, 0.85, 1.0)
    gone = m["old", 3, Marker.DELETE]
    assert gone.header.frame_id == "map"


def test_a_captured_final_point_is_green_and_one_trail_point_draws_no_line() -> None:
    scene = MissionScene(
        targets_m=np.array([[0.0, 0.0, 1.0]]),
        passed=np.array([True]),
        active=1,
        tolerance_m=0.2,
        trail_m=np.array([[0.0, 0.0, 0.0]]),
    )
    msg, drawn = markers_from_scene(scene, 0.0)
    assert drawn == {("final", 0), ("final", 1)}
    assert rgba(msg.markers[0].color) == (0.2, 0.75, 0.3, 0.35)
    assert msg.markers[0].header.frame_id == "odom"


def test_deletions_are_sorted_deletes_stamped_in_the_frame() -> None:
    msg = deletions({("b", 1), ("a", 2), ("a", 1)}, 3.0, frame_id="map")
    assert [(k.ns, k.id, k.action) for k in msg.markers] == [
        ("a", 1, Marker.DELETE), ("a", 2, Marker.DELETE), ("b", 1, Marker.DELETE),
    ]  # fmt: skip
    assert all(k.header.frame_id == "map" and k.header.stamp.sec == 3 for k in msg.markers)
    assert deletions((), 0.0).markers == []


def test_the_trail_keeps_a_point_at_exactly_the_spacing_and_caps_at_two() -> None:
    trail = Trail(min_spacing_m=1.0, max_points=2)
    assert trail.add([0.0, 0.0, 0.0])
    assert not trail.add([0.0, 0.0, 0.999])
    assert trail.add([0.0, 0.0, 1.0])  # exactly the spacing is far enough
    assert trail.add([0.0, 0.0, 2.0])
    np.testing.assert_array_equal(trail.points_m, [[0, 0, 1], [0, 0, 2]])  # oldest dropped
    assert not trail.add([0.0, 0.0, 2.0, 0.0])  # not a position
    assert Trail(min_spacing_m=0.0).add([1.0, 1.0, 1.0])
    with pytest.raises(AdapterError, match="max_points must be at least 2, got 1"):
        Trail(max_points=1)
    with pytest.raises(AdapterError, match="min_spacing_m must be finite and >= 0, got -0.1"):
        Trail(min_spacing_m=-0.1)
    trail.clear()
    assert trail.points_m.shape == (0, 3)


def test_scene_knots_of_no_plan_is_empty_and_of_two_phases_three_points() -> None:
    assert scene_knots(np.zeros((0, 5, 12))).shape == (0, 3)
    assert scene_knots(np.zeros((5, 12))).shape == (0, 3)
    xs = np.zeros((2, 4, 12))
    xs[0, 0, 0:3], xs[1, 0, 0:3], xs[1, -1, 0:3] = [1, 0, 0], [2, 0, 0], [3, 0, 0]
    xs[0, -1, 0:3] = [9, 9, 9]  # the end of phase 0 is the start of phase 1, not drawn twice
    np.testing.assert_array_equal(scene_knots(xs), [[1, 0, 0], [2, 0, 0], [3, 0, 0]])


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"targets_m": np.zeros((0, 3))}, "targets_m is empty"),
        ({"passed": np.array([True])}, "passed has 1 entries for 3 targets"),
        ({"tolerance_m": 0.0}, "tolerance_m must be finite and > 0, got 0.0"),
        ({"tolerance_m": math.inf}, "tolerance_m must be finite and > 0, got inf"),
        ({"final_yaw_rad": math.nan}, "non-finite final yaw nan"),
        ({"trail_m": np.array([[0.0, math.nan, 0.0]])}, "markers: trail_m: non-finite"),
        ({"knots_m": np.array([[0.0, 0.0]])}, "markers: knots_m: expected shape nx3"),
    ],
)
def test_a_bad_scene_is_refused_with_its_exact_reason(change: dict, reason: str) -> None:
    import dataclasses

    with pytest.raises(AdapterError, match=f"^markers: .*{reason}|{reason}"):
        markers_from_scene(dataclasses.replace(SCENE, **change), 0.0)


def test_shape_and_finiteness_errors_name_the_shape_and_the_entry() -> None:
    with pytest.raises(AdapterError, match=r"^x: expected shape nx3, got \(2, 2\)$"):
        as_finite_array(np.zeros((2, 2)), (-1, 3), "x")
    with pytest.raises(AdapterError, match=r"^x: expected shape scalar, got \(1,\)$"):
        as_finite_array([1.0], (), "x")
    with pytest.raises(AdapterError, match=r"^x: expected shape 4, got \(\)$"):
        as_finite_array(1.0, (4,), "x")
    with pytest.raises(AdapterError, match=r"^x: not an array of numbers"):
        as_finite_array(["a", "b"], (2,), "x")
    out = as_finite_array([1, 2], (2,), "x")
    assert out.dtype == np.float64 and out.tolist() == [1.0, 2.0]
    source = np.zeros(2)
    as_finite_array(source, (2,), "x")[0] = 5.0
    assert source[0] == 0.0  # a copy
    with pytest.raises(AdapterError, match=r"^y: non-finite value inf at entry \(1, 0\)$"):
        require_finite(np.array([[0.0, 1.0], [math.inf, 0.0]]), "y")
    with pytest.raises(AdapterError, match=r"^y: non-finite value nan at b$"):
        require_finite(np.array([0.0, math.nan, math.nan]), "y", ["a", "b", "c"])
    require_finite(np.zeros(3), "y")
    with pytest.raises(AdapterError, match=r"^z: frame 'map' is not accepted \(expected '', 'odom'\)$"):
        require_frame("map", ("odom", ""), "z")
    require_frame("", ("odom", ""), "z")


def test_stamps_at_their_edges() -> None:
    t = time_from_seconds(2.0**31 - 1)
    assert (t.sec, t.nanosec) == (2**31 - 1, 0)
    t = time_from_seconds(1.9999999999)
    assert (t.sec, t.nanosec) == (2, 0)
    t = time_from_seconds(0)
    assert (t.sec, t.nanosec) == (0, 0)
    # the largest double below 2**31 s still rounds into int32 seconds; 2**31 - 1e-7 is 2**31 in float
    t = time_from_seconds(math.nextafter(2.0**31, 0.0))
    assert (t.sec, t.nanosec) == (2**31 - 1, 999999744)  # the product rounds to a multiple of 256 ns
    with pytest.raises(AdapterError, match=r"^stamp: time 2147483648.0 s is outside \[0, 2147483647\] s$"):
        time_from_seconds(2.0**31 - 1e-7)
    with pytest.raises(AdapterError, match=r"^stamp: 'x' is not a time in seconds$"):
        time_from_seconds("x")
    with pytest.raises(AdapterError, match=r"^stamp: non-finite time nan$"):
        time_from_seconds(math.nan)
    with pytest.raises(AdapterError, match=r"outside \[0, 2147483647\] s"):
        time_from_seconds(-1e-12)
    assert seconds_from_time(Time(sec=3, nanosec=250_000_000)) == 3.25
    given = Time(sec=4, nanosec=999_999_999)
    copy = as_time(given)
    assert copy is not given and (copy.sec, copy.nanosec) == (4, 999_999_999)
    assert as_time(Time(sec=4, nanosec=0)).nanosec == 0
    assert (as_time(1.5).sec, as_time(1.5).nanosec) == (1, 500_000_000)


def test_a_path_is_stamped_per_pose_in_its_frame_and_names_a_decrease() -> None:
    xs = np.zeros((3, 12))
    xs[:, 0] = [0.0, 1.0, 2.0]
    xs[2, 8] = math.pi / 2
    msg = path_from_plan([0.0, 0.5, 0.5], xs, 10.0, frame_id="map")
    assert msg.header.frame_id == "map" and msg.header.stamp.sec == 10
    assert [p.header.frame_id for p in msg.poses] == ["map"] * 3
    assert [(p.header.stamp.sec, p.header.stamp.nanosec) for p in msg.poses] == [
        (10, 0), (10, 500_000_000), (10, 500_000_000),
    ]  # fmt: skip
    assert [p.pose.position.x for p in msg.poses] == [0.0, 1.0, 2.0]
    assert msg.poses[2].pose.orientation.z == pytest.approx(math.sqrt(0.5))
    with pytest.raises(AdapterError, match=r"^plan times: decrease at index 2 \(1.0 -> 0.5 s\)$"):
        path_from_plan([0.0, 1.0, 0.5], xs, 0.0)
    with pytest.raises(AdapterError, match=r"^plan states: expected shape 3x12"):
        path_from_plan([0.0, 1.0, 2.0], np.zeros((2, 12)), 0.0)


def test_diagnostics_format_and_notes() -> None:
    assert format_value(True) == "true" and format_value(np.bool_(False)) == "false"
    assert format_value(np.int64(7)) == "7" and format_value(3) == "3"
    assert format_value(1.0 / 3.0) == "0.333333333"
    assert format_value(123456789012.0) == "1.23456789e+11"
    assert format_value(np.float32(0.5)) == "0.5"
    assert format_value(math.inf) == "inf" and format_value(-math.inf) == "-inf"
    assert format_value("text") == "text" and format_value(None) == "None"
    msg = diagnostics_from_report(
        "n", DiagnosticLevel.WARN, "m", {"a": 1.5, "b": True}, 2.0, hardware_id="hw"
    )
    (status,) = msg.status
    assert status.level == bytes([1]) and status.name == "n" and status.hardware_id == "hw"
    assert status.message == "m" and msg.header.stamp.sec == 2
    assert [(kv.key, kv.value) for kv in status.values] == [("a", "1.5"), ("b", "true")]
    assert diagnostics_from_report("n", 3, "m", {}, 0.0).status[0].level == bytes([3])
    assert diagnostics_from_report("n", 0, "m", {}, 0.0).status[0].hardware_id == "vhmpc"
    bad = diagnostics_from_report("n", 9, "m", [1, 2], -1.0).status[0]
    assert bad.level == bytes([2])
    assert bad.message == "m; invalid level 9; invalid stamp -1.0; values of type list dropped"
    assert bad.values == []
    assert diagnostics_from_report("n", "x", "m", {}, "soon").header.stamp == Time()


def test_odometry_frames_are_written_and_a_skipped_check_accepts_any() -> None:
    x = np.zeros(12)
    x[3] = 1.0
    x[8] = math.pi / 2  # facing +y: world +x is body -y
    msg = odometry_from_state(x, 1.0, frame_id="map", child_frame_id="body")
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "body")
    np.testing.assert_allclose(xyz(msg.twist.twist.linear), (0.0, -1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(state_from_odometry(msg, None, None), x, atol=1e-12)
    np.testing.assert_allclose(state_from_odometry(msg, ("map",), ("body",)), x, atol=1e-12)
    with pytest.raises(AdapterError, match=r"^odometry header.frame_id: frame 'map'"):
        state_from_odometry(msg)
    with pytest.raises(AdapterError, match=r"^odometry child_frame_id: frame 'body'"):
        state_from_odometry(msg, ("map",))
    msg.pose.pose.orientation.w = math.nan
    with pytest.raises(AdapterError, match=r"^odometry: non-finite value nan at pose.orientation.w$"):
        state_from_odometry(msg, None, None)
    with pytest.raises(AdapterError, match=r"^state: expected shape 12, got \(11,\)$"):
        odometry_from_state(np.zeros(11), 0.0)


def test_wrench_words_and_frames() -> None:
    msg = wrench_from_control([9.0, 0.1, 0.2, 0.3], 1.0, frame_id="fc")
    assert msg.header.frame_id == "fc" and (msg.wrench.force.x, msg.wrench.force.y) == (0.0, 0.0)
    assert msg.wrench.force.z == 9.0 and xyz(msg.wrench.torque) == (0.1, 0.2, 0.3)
    with pytest.raises(AdapterError, match=r"^wrench header.frame_id: frame 'fc'"):
        control_from_wrench(msg)
    assert control_from_wrench(msg, ("fc",)).tolist() == [9.0, 0.1, 0.2, 0.3]
    bare = WrenchStamped()
    bare.wrench.force.y = 0.5
    with pytest.raises(
        AdapterError, match=r"^wrench: lateral force \(0, 0.5\) N cannot be applied; only force.z"
    ):
        control_from_wrench(bare)
    bare.wrench.force.y = 0.0
    bare.wrench.torque.y = math.inf
    with pytest.raises(AdapterError, match=r"^wrench: non-finite value inf at torque.y$"):
        control_from_wrench(bare)
    with pytest.raises(AdapterError, match=r"^control: expected shape 4, got \(5,\)$"):
        wrench_from_control(np.zeros(5), 0.0)


def pose_array(points, frame_id: str = "") -> PoseArray:
    msg = poses(points, frame_id)
    for pose in msg.poses:
        pose.orientation.w = 1.0
    return msg


def test_waypoint_refusals_name_the_poses_and_the_distance() -> None:
    with pytest.raises(
        AdapterError,
        match=r"^waypoints: poses\[1\] and poses\[2\] are 5e-07 m apart, closer than 1e-06 m \(consecutive",
    ):
        mission_from_pose_array(pose_array([[0, 0, 0], [1, 0, 0], [1, 5e-7, 0]]))
    assert mission_from_pose_array(pose_array([[0, 0, 0], [1e-6, 0, 0]])).waypoints_m.shape == (1, 3)
    with pytest.raises(AdapterError, match=r"closer than 0.5 m"):
        mission_from_pose_array(pose_array([[0, 0, 0], [0.4, 0, 0]]), duplicate_tolerance_m=0.5)
    msg = pose_array([[0, 0, 0], [1, 0, 0]], frame_id="odom")
    msg.poses[1].orientation.w = 0.0
    with pytest.raises(AdapterError, match=r"^waypoints: poses\[1\] \(final rest point\) orientation: "):
        mission_from_pose_array(msg)
    with pytest.raises(AdapterError, match=r"^waypoints header.frame_id: frame 'odom'"):
        mission_from_pose_array(pose_array([[0, 0, 0]], "odom"), frame_ids=("",))
    with pytest.raises(AdapterError, match=r"^waypoints: non-finite value nan at poses\[0\].position.y$"):
        mission_from_pose_array(pose_array([[0, math.nan, 0]]))


def test_final_orientation_norm_and_the_written_mission() -> None:
    assert math.isnan(final_orientation_norm(PoseArray()))
    msg = pose_array([[0, 0, 0], [1, 0, 0]])
    msg.poses[1].orientation.x = 1.0
    msg.poses[0].orientation.z = 5.0  # interior orientations do not count
    assert final_orientation_norm(msg) == pytest.approx(math.sqrt(2))
    mission = Mission(waypoints_m=np.array([[1.0, 2.0, 3.0]]), final_position_m=np.array([4.0, 5.0, 6.0]),
                      final_yaw_rad=-math.pi / 2)  # fmt: skip
    out = pose_array_from_mission(mission, 2.5, frame_id="map")
    assert out.header.frame_id == "map" and (out.header.stamp.sec, out.header.stamp.nanosec) == (2, 5 * 10**8)
    assert [xyz(p.position) for p in out.poses] == [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]
    o0, o1 = out.poses[0].orientation, out.poses[1].orientation
    assert (o0.x, o0.y, o0.z, o0.w) == (0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose([o1.x, o1.y, o1.z, o1.w], [0, 0, -math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)
    assert pose_array_from_mission(mission, 0.0).header.frame_id == "odom"


def test_quaternion_words_and_the_wrap_edges() -> None:
    with pytest.raises(AdapterError, match=r"^q: expected 4 components \(x, y, z, w\), got shape \(3,\)$"):
        normalized_quaternion([0, 0, 1], "q")
    with pytest.raises(AdapterError, match=r"^q: non-finite component in \[0.0, 0.0, nan, 1.0\]$"):
        normalized_quaternion([0, 0, math.nan, 1], "q")
    with pytest.raises(AdapterError, match=r"^q: norm 1e-07 is too small to define an attitude$"):
        normalized_quaternion([0, 0, 0, 1e-7], "q")
    np.testing.assert_allclose(normalized_quaternion([0, 0, 0, 1e-6]), [0, 0, 0, 1])
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


# ---- survivors of `make mutate` (adapters group), each killed by its outcome


def test_any_other_value_is_shown_as_its_text() -> None:
    assert format_value([1, 2]) == "[1, 2]"
    assert format_value(Marker) != "None"


def test_a_bad_target_array_is_named_in_the_scene_error() -> None:
    import dataclasses

    with pytest.raises(AdapterError, match=r"^markers: targets_m: expected shape nx3"):
        markers_from_scene(dataclasses.replace(SCENE, targets_m=np.zeros((2, 2))), 0.0)


def test_one_phase_has_two_knots() -> None:
    xs = np.zeros((1, 4, 12))
    xs[0, 0, 0], xs[0, -1, 0] = 1.0, 2.0
    np.testing.assert_array_equal(scene_knots(xs), [[1, 0, 0], [2, 0, 0]])


def test_the_default_trail_keeps_2000_points_and_takes_any_position_shape() -> None:
    trail = Trail()
    for i in range(2001):
        assert trail.add([0.1 * i, 0.0, 0.0])
    assert trail.points_m.shape == (2000, 3) and trail.points_m[0, 0] == pytest.approx(0.1)
    assert not trail.add([200.0 + 0.049, 0.0, 0.0])  # the default spacing is 5 cm
    column = Trail()
    assert column.add([[1], [2], [3]]) and column.add(np.array([[4, 5, 6]]))
    assert column.points_m.dtype == np.float64
    np.testing.assert_array_equal(column.points_m, [[1, 2, 3], [4, 5, 6]])


def test_a_velocity_that_overflows_in_rotation_is_refused_both_ways() -> None:
    x = np.zeros(12)
    x[3:5] = 1.7e308
    x[8] = math.pi / 4  # facing (1, 1) / sqrt 2: the body velocity along x is 1.7e308 * sqrt 2
    with np.errstate(over="ignore"), pytest.raises(AdapterError, match=r"^state: body velocity overflowed"):
        odometry_from_state(x, 0.0)
    msg = odometry_from_state(np.zeros(12), 0.0)
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = math.sin(math.pi / 8), math.cos(math.pi / 8)
    msg.twist.twist.linear.x = msg.twist.twist.linear.y = 1.7e308
    with (
        np.errstate(over="ignore"),
        pytest.raises(AdapterError, match=r"^odometry world velocity: non-finite"),
    ):
        state_from_odometry(msg)


def test_the_first_decrease_is_named_after_equal_times() -> None:
    with pytest.raises(AdapterError, match=r"^plan times: decrease at index 3 \(0.5 -> 0.2 s\)$"):
        path_from_plan([0.0, 0.5, 0.5, 0.2], np.zeros((4, 12)), 0.0)
    with pytest.raises(AdapterError, match=r"^plan times: non-finite value nan"):
        path_from_plan([0.0, math.nan], np.zeros((2, 12)), 0.0)


def test_the_default_names_of_the_quaternion_and_the_mission_in_errors() -> None:
    with pytest.raises(AdapterError, match=r"^quaternion: expected 4 components"):
        normalized_quaternion([0.0, 0.0, 1.0])
    with pytest.raises(
        AdapterError, match=r"^waypoints: the pose list is empty \(need at least the final rest point\)$"
    ):
        mission_from_pose_array(PoseArray())
    bad = Mission(np.array([[0.0, math.inf, 1.0]]), np.zeros(3))
    with pytest.raises(AdapterError, match=r"^mission\.waypoints_m: non-finite value inf at entry \(0, 1\)$"):
        pose_array_from_mission(bad, 0.0)


def test_a_missing_number_is_non_finite() -> None:
    with pytest.raises(AdapterError, match=r"^v: non-finite value nan at entry \(1,\)$"):
        require_finite([1.0, None], "v")


# ---- survivors of the all-mutant run (adapters, 990 mutants)


def test_a_stamp_of_exactly_1e9_nanoseconds_is_refused_with_the_range() -> None:
    with pytest.raises(AdapterError, match=r"stamp: nanosec 1000000000 is outside \[0, 1e9\)"):
        as_time(Time(sec=1, nanosec=1_000_000_000))
    assert (as_time(Time(sec=1, nanosec=999_999_999)).nanosec) == 999_999_999


def test_the_final_orientation_is_read_from_the_last_of_three_poses() -> None:
    msg = poses([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    msg.poses[-1].orientation.w = 2.0  # the middle pose keeps the default (0, 0, 0, 1)
    assert final_orientation_norm(msg) == 2.0


def test_a_deletion_defaults_to_the_odom_frame() -> None:
    (gone,) = deletions({("trail", 0)}, 1.0).markers
    assert gone.header.frame_id == "odom" and gone.action == Marker.DELETE


def test_a_non_finite_final_point_is_named_in_the_refusal() -> None:
    mission = Mission(np.array([[1.0, 0.0, 1.0]]), np.array([math.nan, 0.0, 1.0]), 0.0)
    with pytest.raises(AdapterError, match=r"^mission\.final_position_m"):
        pose_array_from_mission(mission, 0.0)


EMPTY_TARGETS = r"^markers: targets_m is empty \(need at least the final rest point\)$"


def test_a_scene_without_targets_or_with_a_short_passed_list_is_refused_in_words() -> None:
    with pytest.raises(AdapterError, match=EMPTY_TARGETS):
        markers_from_scene(MissionScene(np.zeros((0, 3)), np.zeros(0, bool), 0, 0.5), 0.0)
    targets = np.array([[1.0, 0.0, 1.0], [2.0, 0.0, 1.0]])
    with pytest.raises(AdapterError, match=r"^markers: passed has 1 entries for 2 targets$"):
        markers_from_scene(MissionScene(targets, np.array([True]), 0, 0.5), 0.0)


# ---- the 27 survivors of the all-mutant run left unclassified (the others are listed equivalent)


def test_every_marker_and_every_deletion_can_be_sent() -> None:
    """A viewer receives what DDS can serialize: a marker with a field left unset (a type of None) is
    accepted by the message class, which does not check its fields here, and fails only at publish."""
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray

    shown = {("waypoints", 7), ("trail", 0)}
    drawn, _ = markers_from_scene(SCENE, 2.0, shown=shown)
    for msg in (drawn, deletions(shown, 3.0)):
        back = deserialize_message(serialize_message(msg), MarkerArray)
        assert [(k.ns, k.id, k.type, k.action) for k in back.markers] == [
            (k.ns, k.id, k.type, k.action) for k in msg.markers
        ]
    gone = deletions(shown, 3.0).markers
    assert [(k.ns, k.id, k.action) for k in gone] == [
        ("trail", 0, Marker.DELETE), ("waypoints", 7, Marker.DELETE),
    ]  # fmt: skip


def test_an_empty_trail_or_plan_given_as_plain_lists_draws_neither() -> None:
    """Before the first odometry and the first plan a caller may pass [] for both: no line, no knots."""
    import dataclasses

    scene = dataclasses.replace(SCENE, trail_m=[], knots_m=[])
    msg, drawn = markers_from_scene(scene, 0.0, shown={("trail", 0), ("plan_knots", 0)})
    assert ("trail", 0) not in drawn and ("plan_knots", 0) not in drawn
    assert [(k.ns, k.action) for k in msg.markers if k.ns in ("trail", "plan_knots")] == [
        ("plan_knots", Marker.DELETE), ("trail", Marker.DELETE),
    ]  # fmt: skip
    with pytest.raises(AdapterError, match=r"^markers: trail_m: expected shape nx3, got \(1,\)$"):
        markers_from_scene(dataclasses.replace(SCENE, trail_m=[5.0]), 0.0)


def test_the_passed_flags_may_come_as_a_column() -> None:
    """passed is read as n + 1 flags in order whatever its shape: a column draws the flat list's colours."""
    import dataclasses

    column = dataclasses.replace(SCENE, passed=np.array([[True], [False], [False]]))
    flat_msg, flat_drawn = markers_from_scene(SCENE, 0.0)
    msg, drawn = markers_from_scene(column, 0.0)
    assert drawn == flat_drawn
    assert [rgba(k.color) for k in msg.markers] == [rgba(k.color) for k in flat_msg.markers]
    assert [k.text for k in msg.markers][:4] == ["", "1 passed", "", "2 active"]


def test_the_knots_of_a_hand_written_integer_plan_are_float_positions() -> None:
    xs = np.zeros((2, 3, 12), dtype=int)
    xs[0, 0, 0:3], xs[1, 0, 0:3], xs[1, -1, 0:3] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    knots = scene_knots(xs)
    assert knots.dtype == np.float64
    np.testing.assert_array_equal(knots, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    knots /= 2  # a float result takes an in-place scaling; an integer one would refuse it
    np.testing.assert_array_equal(knots[0], [0.5, 1.0, 1.5])


def test_a_missing_angle_or_quaternion_component_is_refused_as_non_finite() -> None:
    """None reads as nan (as in require_finite): refused with the adapters' words, not a TypeError."""
    from msg_adapters.rotations import quaternion_from_euler

    with pytest.raises(AdapterError, match=r"^euler angles: non-finite value in \[0.0, nan, 0.0\]$"):
        quaternion_from_euler(0.0, None, 0.0)
    with pytest.raises(AdapterError, match=r"^q: non-finite component in \[0.0, 0.0, nan, 1.0\]$"):
        normalized_quaternion([0.0, 0.0, None, 1.0], "q")
    assert quaternion_from_euler("0", "0", "0") == (0.0, 0.0, 0.0, 1.0)  # numbers as text are numbers


def test_a_float32_quaternion_is_normalised_in_double_precision() -> None:
    q = normalized_quaternion(np.array([0.1, 0.2, 0.3, 0.9], dtype=np.float32))
    assert q.dtype == np.float64
    assert abs(float(np.linalg.norm(q)) - 1.0) < 4e-16  # float32 arithmetic: about 6e-8 off


# 60 digits of pi: the oracle below wraps exactly, with no floating point.
PI_EXACT = __import__("fractions").Fraction("3.14159265358979323846264338327950288419716939937510582097494")


def test_wrap_angle_keeps_an_angle_in_range_bit_for_bit_and_never_leaves_the_range() -> None:
    """An angle already in [-pi, pi) is returned unchanged (a yaw re-wrapped must not move); every result
    is in [-pi, pi); a large angle lands within one float-2-pi error per turn of the exact wrap."""
    from fractions import Fraction

    rng = np.random.default_rng(7)
    mantissa, exponent = rng.uniform(1.0, 2.0, 4000), rng.integers(-40, 2, 4000)
    signed = rng.choice([-1.0, 1.0], 4000) * mantissa * 2.0**exponent
    inside = [float(a) for a in signed if -math.pi <= a < math.pi]
    inside += [-math.pi, float(np.nextafter(math.pi, 0.0)), 0.001, -0.0, 5e-324, 0.1, -3.0]
    for a in inside:
        assert -math.pi <= a < math.pi
        assert wrap_angle(a) == a, a
    edges = [math.pi, float(np.nextafter(-math.pi, -4.0)), 3 * math.pi, -3 * math.pi, 2 * math.pi, 1e6]
    large = edges + list(rng.uniform(-1e4, 1e4, 2000))
    for a in large:
        out = wrap_angle(a)
        assert -math.pi <= out < math.pi, (a, out)
        turns = math.floor((Fraction(a) + PI_EXACT) / (2 * PI_EXACT))
        exact = Fraction(a) - 2 * PI_EXACT * turns
        miss = abs(Fraction(out) - exact)
        miss = min(miss, abs(miss - 2 * PI_EXACT))  # the same angle across the +-pi cut
        assert float(miss) <= (abs(turns) + 1) * 2.5e-16, (a, out)  # |2 pi - float 2 pi| = 2.45e-16
    assert math.isnan(wrap_angle(math.inf)) and math.isnan(wrap_angle(-math.inf))
    assert math.isnan(wrap_angle(math.nan))
