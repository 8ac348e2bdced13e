"""Property tests of msg_adapters.markers: stable keys, DELETE of vanished markers, states, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters import AdapterError
from msg_adapters.markers import (
    FINAL_NS,
    KNOTS_NS,
    LABELS_NS,
    STATE_RGB,
    TRAIL_NS,
    WAYPOINTS_NS,
    MissionScene,
    TargetState,
    Trail,
    markers_from_scene,
    scene_knots,
)

PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=120)
coordinate = st.floats(-100, 100, allow_nan=False, allow_infinity=False)


@st.composite
def scenes(draw: st.DrawFn) -> MissionScene:
    n_targets = draw(st.integers(1, 8))
    targets = draw(hnp.arrays(float, (n_targets, 3), elements=coordinate))
    n_passed = draw(st.integers(0, n_targets))
    passed = np.arange(n_targets) < n_passed
    active = draw(st.integers(n_passed, n_targets))
    return MissionScene(
        targets_m=targets,
        passed=passed,
        active=active,
        tolerance_m=draw(st.floats(0.01, 5.0)),
        final_yaw_rad=draw(st.floats(-math.pi, math.pi)),
        trail_m=draw(hnp.arrays(float, (draw(st.integers(0, 30)), 3), elements=coordinate)),
        knots_m=draw(hnp.arrays(float, (draw(st.sampled_from([0, 2, 3, 6])), 3), elements=coordinate)),
    )


class Viewer:
    """What RViz keeps: one marker per (ns, id); ADD replaces, DELETE removes."""

    def __init__(self) -> None:
        self.markers: dict[tuple[str, int], Marker] = {}

    def apply(self, msg: MarkerArray) -> None:
        for m in msg.markers:
            key = (m.ns, m.id)
            if m.action == Marker.ADD:
                self.markers[key] = m
            elif m.action == Marker.DELETE:
                self.markers.pop(key, None)
            elif m.action == Marker.DELETEALL:
                self.markers.clear()


def by_key(msg: MarkerArray, action: int = Marker.ADD) -> dict[tuple[str, int], Marker]:
    return {(m.ns, m.id): m for m in msg.markers if m.action == action}


def xyz(p) -> list[float]:
    return [p.x, p.y, p.z]


@PROPERTY
@given(scenes())
def test_each_target_has_its_tolerance_sphere_coloured_by_state(scene: MissionScene) -> None:
    msg, keys = markers_from_scene(scene, 12.5)
    added = by_key(msg)
    assert len(added) == len(msg.markers) == len(keys)  # every key once, nothing to delete
    n_interior = scene.targets_m.shape[0] - 1
    states = scene.states()
    for i in range(n_interior):
        sphere = added[(WAYPOINTS_NS, i)]
        assert sphere.type == Marker.SPHERE
        np.testing.assert_allclose(xyz(sphere.pose.position), scene.targets_m[i])
        assert sphere.scale.x == sphere.scale.y == sphere.scale.z == pytest.approx(2 * scene.tolerance_m)
        assert (sphere.color.r, sphere.color.g, sphere.color.b) == pytest.approx(STATE_RGB[states[i]])
        assert added[(LABELS_NS, i)].text.startswith(f"{i + 1} ")
    final = added[(FINAL_NS, 0)]
    np.testing.assert_allclose(xyz(final.pose.position), scene.targets_m[-1])
    assert (final.color.r, final.color.g, final.color.b) == pytest.approx(STATE_RGB[states[-1]])
    assert sum(s is TargetState.ACTIVE for s in states) == int(scene.active < scene.targets_m.shape[0])
    assert all(m.header.stamp.sec == 12 and m.header.stamp.nanosec == 500_000_000 for m in msg.markers)
    assert all(m.header.frame_id == "odom" for m in msg.markers)


@PROPERTY
@given(scenes())
def test_trail_and_knots_are_drawn_through_their_points(scene: MissionScene) -> None:
    added = by_key(markers_from_scene(scene, 0.0, frame_id="uav1/odom")[0])
    trail = added.get((TRAIL_NS, 0))
    assert (trail is not None) == (scene.trail_m.shape[0] >= 2)
    if trail is not None:
        assert trail.type == Marker.LINE_STRIP
        np.testing.assert_allclose([xyz(p) for p in trail.points], scene.trail_m)
    knots = added.get((KNOTS_NS, 0))
    assert (knots is not None) == (scene.knots_m.shape[0] > 0)
    if knots is not None:
        np.testing.assert_allclose([xyz(p) for p in knots.points], scene.knots_m)
    assert {m.header.frame_id for m in added.values()} == {"uav1/odom"}


@PROPERTY
@given(st.lists(scenes(), min_size=2, max_size=5))
def test_a_viewer_holds_exactly_the_latest_markers(sequence: list[MissionScene]) -> None:
    viewer, shown = Viewer(), frozenset()
    for scene in sequence:
        msg, new_shown = markers_from_scene(scene, 1.0, shown=shown)
        deleted = set(by_key(msg, Marker.DELETE))
        assert deleted == set(shown) - set(new_shown)
        assert len({(m.ns, m.id) for m in msg.markers}) == len(msg.markers)  # no key twice in one message
        viewer.apply(msg)
        assert set(viewer.markers) == set(new_shown) == set(by_key(msg))
        shown = new_shown


@PROPERTY
@given(scenes())
def test_keys_do_not_depend_on_positions_or_states(scene: MissionScene) -> None:
    moved = MissionScene(
        targets_m=scene.targets_m + 3.0,
        passed=np.zeros_like(scene.passed),
        active=0,
        tolerance_m=scene.tolerance_m * 2,
        trail_m=scene.trail_m[::-1],
        knots_m=scene.knots_m - 1.0,
    )
    assert markers_from_scene(scene, 0.0)[1] == markers_from_scene(moved, 0.0)[1]


def test_fewer_waypoints_and_no_plan_delete_the_leftovers() -> None:
    big = MissionScene(
        targets_m=np.arange(12.0).reshape(4, 3),
        passed=np.array([True, False, False, False]),
        active=1,
        tolerance_m=0.5,
        trail_m=np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
        knots_m=np.ones((4, 3)),
    )
    _, shown = markers_from_scene(big, 0.0)
    small = MissionScene(targets_m=np.ones((2, 3)), passed=np.zeros(2, bool), active=0, tolerance_m=0.5)
    msg, _ = markers_from_scene(small, 0.0, shown=shown)
    deleted = set(by_key(msg, Marker.DELETE))
    assert deleted == {
        (WAYPOINTS_NS, 1),
        (WAYPOINTS_NS, 2),
        (LABELS_NS, 1),
        (LABELS_NS, 2),
        (TRAIL_NS, 0),
        (KNOTS_NS, 0),
    }


def test_states_passed_active_pending() -> None:
    scene = MissionScene(
        targets_m=np.zeros((4, 3)), passed=np.array([1, 1, 0, 0], bool), active=2, tolerance_m=1
    )
    assert scene.states() == [TargetState.PASSED, TargetState.PASSED, TargetState.ACTIVE, TargetState.PENDING]
    captured = MissionScene(targets_m=np.zeros((2, 3)), passed=np.ones(2, bool), active=2, tolerance_m=1)
    assert captured.states() == [TargetState.PASSED, TargetState.PASSED]


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"targets_m": np.array([[0.0, math.nan, 0.0]])}, "non-finite"),
        ({"targets_m": np.zeros((0, 3)), "passed": np.zeros(0, bool)}, "empty"),
        ({"passed": np.zeros(3, bool)}, "entries"),
        ({"tolerance_m": 0.0}, "tolerance"),
        ({"tolerance_m": math.inf}, "tolerance"),
        ({"final_yaw_rad": math.nan}, "yaw"),
        ({"trail_m": np.array([[0.0, 0.0, math.inf], [1.0, 0.0, 0.0]])}, "trail"),
        ({"knots_m": np.array([[0.0, 0.0]])}, "knots"),
    ],
)
def test_bad_scene_rejected_with_a_reason(change: dict, reason: str) -> None:
    fields = {"targets_m": np.zeros((2, 3)), "passed": np.zeros(2, bool), "active": 0, "tolerance_m": 0.5}
    with pytest.raises(AdapterError, match=reason):
        markers_from_scene(MissionScene(**{**fields, **change}), 0.0)


def test_trail_thins_and_caps_and_skips_non_finite() -> None:
    trail = Trail(min_spacing_m=0.1, max_points=5)
    assert trail.add([0, 0, 0]) and not trail.add([0.05, 0, 0]) and trail.add([0.25, 0, 0])
    assert not trail.add([math.nan, 0, 0]) and not trail.add([1, 2])
    for k in range(2, 10):
        assert trail.add([0.25 * k, 0, 0])
    np.testing.assert_allclose(trail.points_m[:, 0], [1.25, 1.5, 1.75, 2.0, 2.25])
    trail.clear()
    assert trail.points_m.shape == (0, 3)
    with pytest.raises(AdapterError):
        Trail(max_points=1)


def test_knots_are_the_phase_boundaries() -> None:
    states = np.zeros((3, 5, 12))
    for k in range(3):
        states[k, :, 0] = np.linspace(k, k + 1, 5)
    np.testing.assert_allclose(scene_knots(states)[:, 0], [0, 1, 2, 3])
    assert scene_knots(np.zeros((0, 5, 12))).shape == (0, 3)
