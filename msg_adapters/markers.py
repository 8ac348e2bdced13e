"""What a viewer shows of a mission -> ``visualization_msgs/MarkerArray``.

Every marker has a fixed namespace and id, so RViz or Foxglove replaces it on
the next update instead of drawing a second one:

========================  ==================  ===================================================
namespace                 id                  marker
========================  ==================  ===================================================
``waypoints``             i = 0 .. n-1        tolerance sphere (radius rho) of interior waypoint i
``waypoint_labels``       i = 0 .. n-1        its number, above the sphere
``final``                 0                   the final rest point's sphere (radius rho)
``final``                 1                   an arrow along the final yaw
``trail``                 0                   the flown path (line strip)
``plan_knots``            0                   the current plan's phase knots (sphere list)
========================  ==================  ===================================================

Colours say the state of each target: passed (green), active (orange) and
pending (grey); the final point counts as passed once captured.  A marker that
was shown before and is no longer (fewer waypoints, no plan, a trail too short
to draw) is sent once with action DELETE: pass the keys returned by the
previous call as ``shown``.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import threading
from collections.abc import Iterable

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.rotations import quaternion_from_euler
from msg_adapters.stamps import Stamp, as_time
from msg_adapters.validation import AdapterError, as_finite_array

WAYPOINTS_NS = "waypoints"
LABELS_NS = "waypoint_labels"
FINAL_NS = "final"
TRAIL_NS = "trail"
KNOTS_NS = "plan_knots"
FINAL_SPHERE_ID = 0
FINAL_ARROW_ID = 1

MarkerKey = tuple[str, int]

LABEL_HEIGHT_M = 0.25  # text height
LINE_WIDTH_M = 0.04  # trail width
KNOT_DIAMETER_M = 0.12
ARROW_LENGTH_M = 0.6
ARROW_SHAFT_M = 0.06
SPHERE_ALPHA = 0.35  # tolerance spheres are see-through so the vehicle and trail show inside


class TargetState(enum.Enum):
    """Where a waypoint (or the final point) stands in the mission."""

    PASSED = "passed"
    ACTIVE = "active"
    PENDING = "pending"


STATE_RGB = {
    TargetState.PASSED: (0.2, 0.75, 0.3),
    TargetState.ACTIVE: (1.0, 0.55, 0.0),
    TargetState.PENDING: (0.6, 0.6, 0.6),
}
TRAIL_RGBA = (0.15, 0.45, 0.95, 1.0)
KNOTS_RGBA = (0.85, 0.2, 0.85, 1.0)
LABEL_RGBA = (1.0, 1.0, 1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class MissionScene:
    """The mission as a viewer is to see it.

    ``targets_m`` are the interior waypoints then the final rest point, shape
    (n+1, 3) [m]; ``passed`` (n+1,) says which were passed (the last: the final
    state captured); ``active`` is the index of the target flown to (n+1 or more:
    none); ``trail_m`` (M, 3) the flown positions; ``knots_m`` (K+1, 3) the
    positions at the current plan's phase boundaries (empty: no plan).
    """

    targets_m: np.ndarray
    passed: np.ndarray
    active: int
    tolerance_m: float
    final_yaw_rad: float = 0.0
    trail_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    knots_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))

    def states(self) -> list[TargetState]:
        """Return the state of each target: passed, else active if it is the active one, else pending."""
        out = []
        for i, passed in enumerate(np.asarray(self.passed, dtype=bool)):
            if passed:
                out.append(TargetState.PASSED)
            elif i == self.active:
                out.append(TargetState.ACTIVE)
            else:
                out.append(TargetState.PENDING)
        return out


class Trail:
    """The flown positions, thinned to a minimum spacing and capped in length (oldest dropped).

    One thread may add while another reads (a lock guards the points).
    """

    def __init__(self, min_spacing_m: float = 0.05, max_points: int = 2000) -> None:
        if not (math.isfinite(min_spacing_m) and min_spacing_m >= 0):
            raise AdapterError(f"trail: min_spacing_m must be finite and >= 0, got {min_spacing_m}")
        if max_points < 2:
            raise AdapterError(f"trail: max_points must be at least 2, got {max_points}")
        self.min_spacing_m = float(min_spacing_m)
        self.max_points = int(max_points)
        self._points: list[np.ndarray] = []
        self._lock = threading.Lock()

    def add(self, position_m: Iterable[float]) -> bool:
        """Append a finite position farther than the spacing from the last; return whether it was."""
        p = np.asarray(position_m, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            return False
        with self._lock:
            if self._points and np.linalg.norm(p - self._points[-1]) < self.min_spacing_m:
                return False
            self._points.append(p.copy())
            if len(self._points) > self.max_points:
                del self._points[0]
        return True

    def clear(self) -> None:
        """Forget every point."""
        with self._lock:
            self._points.clear()

    @property
    def points_m(self) -> np.ndarray:
        """Return the positions, shape (M, 3)."""
        with self._lock:
            return np.array(self._points).reshape(-1, 3)


def _rgba(rgb_or_rgba: tuple[float, ...], alpha: float | None = None) -> ColorRGBA:
    r, g, b = rgb_or_rgba[:3]
    a = alpha if alpha is not None else (rgb_or_rgba[3] if len(rgb_or_rgba) == 4 else 1.0)
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


def _point(p: np.ndarray) -> Point:
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _marker(ns: str, marker_id: int, marker_type: int, header_stamp, frame_id: str) -> Marker:
    m = Marker()
    m.header.stamp = header_stamp
    m.header.frame_id = frame_id
    m.ns, m.id, m.type, m.action = ns, marker_id, marker_type, Marker.ADD
    m.pose.orientation.w = 1.0
    return m


def _sphere(ns: str, i: int, centre: np.ndarray, radius_m: float, rgb, stamp, frame_id: str) -> Marker:
    m = _marker(ns, i, Marker.SPHERE, stamp, frame_id)
    m.pose.position = _point(centre)
    m.scale.x = m.scale.y = m.scale.z = 2.0 * radius_m
    m.color = _rgba(rgb, SPHERE_ALPHA)
    return m


def _checked_scene(scene: MissionScene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    targets = as_finite_array(scene.targets_m, (-1, 3), "markers: targets_m")
    if targets.shape[0] == 0:
        raise AdapterError("markers: targets_m is empty (need at least the final rest point)")
    passed = np.asarray(scene.passed, dtype=bool).reshape(-1)
    if passed.shape != (targets.shape[0],):
        raise AdapterError(f"markers: passed has {passed.shape[0]} entries for {targets.shape[0]} targets")
    rho = float(scene.tolerance_m)
    if not (math.isfinite(rho) and rho > 0):
        raise AdapterError(f"markers: tolerance_m must be finite and > 0, got {rho}")
    if not math.isfinite(float(scene.final_yaw_rad)):
        raise AdapterError(f"markers: non-finite final yaw {scene.final_yaw_rad}")
    return (
        targets,
        passed,
        _points(scene.trail_m, "markers: trail_m"),
        _points(scene.knots_m, "markers: knots_m"),
    )


def _points(values: object, what: str) -> np.ndarray:
    """Return an (M, 3) array of finite positions; an empty sequence is no points."""
    if np.size(values) == 0:
        return np.zeros((0, 3))
    return as_finite_array(values, (-1, 3), what)


def markers_from_scene(
    scene: MissionScene,
    stamp: Stamp,
    frame_id: str = "odom",
    shown: Iterable[MarkerKey] = (),
) -> tuple[MarkerArray, frozenset[MarkerKey]]:
    """Return the markers of a mission scene and the keys they occupy.

    Parameters
    ----------
    scene : MissionScene
        Targets (n+1, 3) [m] with their states, tolerance radius [m], trail
        (M, 3) [m] and plan knots (K+1, 3) [m]; every number finite.
    stamp : builtin_interfaces.msg.Time or float
        Header stamp of every marker ([s] if a float).
    frame_id : str
        World frame the positions are in.
    shown : iterable of (str, int)
        Keys ``(ns, id)`` returned by the previous call: those not drawn now
        are deleted.

    Returns
    -------
    visualization_msgs.msg.MarkerArray
        ADD markers (see the module's table), then one DELETE per key of
        ``shown`` no longer drawn.
    frozenset of (str, int)
        The keys drawn now, to pass as ``shown`` next time.
    """
    targets, _, trail, knots = _checked_scene(scene)
    header_stamp = as_time(stamp)
    states = scene.states()
    rho = float(scene.tolerance_m)
    out = MarkerArray()
    n_interior = targets.shape[0] - 1
    for i in range(n_interior):
        rgb = STATE_RGB[states[i]]
        out.markers.append(_sphere(WAYPOINTS_NS, i, targets[i], rho, rgb, header_stamp, frame_id))
        label = _marker(LABELS_NS, i, Marker.TEXT_VIEW_FACING, header_stamp, frame_id)
        label.pose.position = _point(targets[i] + np.array([0.0, 0.0, rho + LABEL_HEIGHT_M]))
        label.scale.z = LABEL_HEIGHT_M
        label.color = _rgba(LABEL_RGBA)
        label.text = f"{i + 1} {states[i].value}"
        out.markers.append(label)
    final, final_rgb = targets[-1], STATE_RGB[states[-1]]
    out.markers.append(_sphere(FINAL_NS, FINAL_SPHERE_ID, final, rho, final_rgb, header_stamp, frame_id))
    arrow = _marker(FINAL_NS, FINAL_ARROW_ID, Marker.ARROW, header_stamp, frame_id)
    arrow.pose.position = _point(final)
    o = arrow.pose.orientation
    o.x, o.y, o.z, o.w = quaternion_from_euler(0.0, 0.0, float(scene.final_yaw_rad))
    arrow.scale.x, arrow.scale.y, arrow.scale.z = ARROW_LENGTH_M, ARROW_SHAFT_M, ARROW_SHAFT_M
    arrow.color = _rgba(final_rgb)
    out.markers.append(arrow)
    if trail.shape[0] >= 2:  # a line strip needs two points
        line = _marker(TRAIL_NS, 0, Marker.LINE_STRIP, header_stamp, frame_id)
        line.scale.x = LINE_WIDTH_M
        line.color = _rgba(TRAIL_RGBA)
        line.points = [_point(p) for p in trail]
        out.markers.append(line)
    if knots.shape[0] >= 1:
        dots = _marker(KNOTS_NS, 0, Marker.SPHERE_LIST, header_stamp, frame_id)
        dots.scale.x = dots.scale.y = dots.scale.z = KNOT_DIAMETER_M
        dots.color = _rgba(KNOTS_RGBA)
        dots.points = [_point(p) for p in knots]
        out.markers.append(dots)
    drawn = frozenset((m.ns, m.id) for m in out.markers)
    out.markers.extend(deletions(set(shown) - drawn, header_stamp, frame_id).markers)
    return out, drawn


def deletions(shown: Iterable[MarkerKey], stamp: Stamp, frame_id: str = "odom") -> MarkerArray:
    """Return DELETE markers for every key shown (the scene is gone: no mission any more)."""
    out = MarkerArray()
    for ns, marker_id in sorted(set(shown)):
        gone = _marker(ns, marker_id, Marker.ARROW, as_time(stamp), frame_id)
        gone.action = Marker.DELETE
        out.markers.append(gone)
    return out


def scene_knots(states: np.ndarray) -> np.ndarray:
    """Return the positions (K+1, 3) [m] at the phase boundaries of a plan's node states (K, N+1, 12)."""
    xs = np.asarray(states, dtype=float)
    if xs.ndim != 3 or xs.shape[0] == 0:
        return np.zeros((0, 3))
    return np.vstack([xs[:, 0, 0:3], xs[-1:, -1, 0:3]])
