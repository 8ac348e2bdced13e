"""Pure conversions between ROS messages and numpy arrays, with validation.

No node, no spinning: every function takes a message or array and returns the
other, or raises ``AdapterError`` with a human-readable reason (except
``diagnostics_from_report``, which never raises).
"""

from msg_adapters.diagnostics import DiagnosticLevel, diagnostics_from_report, format_value
from msg_adapters.odometry import odometry_from_state, state_from_odometry
from msg_adapters.path import path_from_plan
from msg_adapters.rotations import (
    euler_from_quaternion,
    normalized_quaternion,
    quaternion_from_euler,
    rotation_matrix_from_quaternion,
    unwrap_near,
    wrap_angle,
)
from msg_adapters.stamps import Stamp, seconds_from_time, time_from_seconds
from msg_adapters.validation import AdapterError
from msg_adapters.waypoints import mission_from_pose_array, pose_array_from_mission
from msg_adapters.wrench import control_from_wrench, wrench_from_control

__all__ = [
    "AdapterError",
    "DiagnosticLevel",
    "Stamp",
    "control_from_wrench",
    "diagnostics_from_report",
    "euler_from_quaternion",
    "format_value",
    "mission_from_pose_array",
    "normalized_quaternion",
    "odometry_from_state",
    "path_from_plan",
    "pose_array_from_mission",
    "quaternion_from_euler",
    "rotation_matrix_from_quaternion",
    "seconds_from_time",
    "state_from_odometry",
    "time_from_seconds",
    "unwrap_near",
    "wrap_angle",
    "wrench_from_control",
]
