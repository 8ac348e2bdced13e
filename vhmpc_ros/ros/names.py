"""Names of the ROS interface that depend on the node's namespace: diagnostics, frames.

Several vehicles share one domain, each pair of nodes in a namespace of its own
(``--ros-args -r __ns:=/uav1``): their topics are relative and land under it,
but diagnostics go to the absolute ``/diagnostics`` the aggregator reads, so
each status name carries the vehicle (``uav1/planner: mpc``). ROS-free, so the
tools that read a record use the same rule.
"""

from __future__ import annotations

DIAGNOSTICS_TOPIC = "/diagnostics"  # absolute: diagnostic_aggregator reads this one


def status_prefix(namespace: str) -> str:
    """Return the prefix of a vehicle's status names: 'uav1/' in namespace /uav1, '' at the root."""
    ns = namespace.strip("/")
    return f"{ns}/" if ns else ""


def status_name(namespace: str, task: str) -> str:
    """Return the status name of a task of a node in ``namespace`` ('uav1/plant: simulation')."""
    return status_prefix(namespace) + task


def topic_name(namespace: str, relative: str) -> str:
    """Return the absolute name of a relative topic in a namespace ('' or '/': the root)."""
    ns = namespace.strip("/")
    return f"/{ns}/{relative}" if ns else f"/{relative}"


def vehicle_frames(namespace: str) -> tuple[str, str]:
    """Return (odom_frame, base_frame) of a vehicle: REP 105's names, prefixed by its namespace if any."""
    prefix = status_prefix(namespace)
    return f"{prefix}odom", f"{prefix}base_link"
