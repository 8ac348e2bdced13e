"""The nodes' interface: declared parameters, bad parameters, setpoints; the README's mission line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nodes_support import CFG, REALTIME, Recorder
from ros_harness import HarnessTimeout, ProbeNode, ProcessGroup, executable

STARTUP_TIMEOUT_S = 60.0


def _call(procs: ProcessGroup, probe: ProbeNode, srv_type, name: str, request, attempts: int = 6):
    """Call a service; retry, since a response can be lost while discovery is still matching it."""
    client = probe.node.create_client(srv_type, name)
    procs.wait_for(client.service_is_ready, STARTUP_TIMEOUT_S, what=f"service {name}", spin=probe)
    for attempt in range(attempts):
        future = client.call_async(request)
        try:
            procs.wait_for(future.done, 5.0, what=f"the answer of {name}", spin=probe)
        except HarnessTimeout:
            client.remove_pending_request(future)
            if attempt == attempts - 1:
                raise
            continue
        return future.result()
    raise AssertionError("unreachable")


@pytest.mark.ros
def test_parameters_are_declared_with_descriptors_and_read_from_a_params_file(
    procs: ProcessGroup, ros_node: ProbeNode, tmp_path: Path
) -> None:
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters

    params = tmp_path / "override.yaml"
    params.write_text(
        "planner:\n  ros__parameters:\n    mpc:\n      gamma: 0.002\n    odom_timeout_s: 0.25\n"
    )
    procs.start("planner", [executable("planner"), "--ros-args", "--params-file", str(params), *REALTIME])

    names = _call(
        procs, ros_node, ListParameters, "/planner/list_parameters", ListParameters.Request()
    ).result.names
    ours = [n for n in names if n not in ("use_sim_time", "start_type_description_service")]
    described = _call(procs, ros_node, DescribeParameters, "/planner/describe_parameters",
                      DescribeParameters.Request(names=ours)).descriptors  # fmt: skip
    values = _call(procs, ros_node, GetParameters, "/planner/get_parameters",
                   GetParameters.Request(names=["mpc.gamma", "odom_timeout_s"])).values  # fmt: skip

    by_name = {d.name: d for d in described}
    assert {"mpc.cycle_period_s", "mpc.waypoint_tolerance_m", "mpc.gamma", "mpc.nodes_per_phase",
            "mpc.lookahead_phases", "mpc.horizon_mode", "control_rate_hz", "limits.thrust_max_n",
            "odom_topic", "waypoints_topic", "cmd_topic", "clock_mode"} <= set(by_name)  # fmt: skip
    assert all(d.description for d in described)
    cycle = by_name["mpc.cycle_period_s"]
    assert cycle.read_only and cycle.floating_point_range[0].to_value == 10.0
    assert by_name["mpc.nodes_per_phase"].integer_range[0].from_value == 2
    assert not by_name["odom_timeout_s"].read_only
    assert [v.double_value for v in values] == [0.002, 0.25]

    def set_value(name: str, value: float):
        typed = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
        request = SetParameters.Request(parameters=[Parameter(name=name, value=typed)])
        return _call(procs, ros_node, SetParameters, "/planner/set_parameters", request).results[0]

    assert not set_value("mpc.gamma", 0.01).successful  # structural: read-only
    assert not set_value("odom_timeout_s", 100.0).successful  # outside its range
    assert set_value("odom_timeout_s", 0.4).successful
    assert procs.stop_all() == {"planner": 0}, procs.report()


@pytest.mark.ros
@pytest.mark.parametrize(
    ("node", "override", "reason"),
    [
        ("planner", "mpc.nodes_per_phase:=100", r"mpc\.nodes_per_phase"),
        ("planner", "mpc.horizon_mode:=sometimes", r"mpc\.horizon_mode must be one of"),
        ("plant", "disturbance.profile:=hurricane", r"disturbance\.profile must be one of"),
        ("plant", "odom_rate_hz:=100", r"odom_rate_hz"),  # an integer where a double is declared
    ],
)
def test_a_bad_parameter_exits_with_status_2_and_a_reason(
    procs: ProcessGroup, node: str, override: str, reason: str
) -> None:
    proc = procs.start(node, [executable(node), "--ros-args", "-p", override])

    assert proc.wait(timeout=STARTUP_TIMEOUT_S) == 2, procs.report()
    assert "bad parameters" in proc.output()
    procs.wait_for_output(node, reason, 1.0, fail_on_exit=False)


@pytest.mark.ros
def test_plant_rejects_non_finite_and_saturates_out_of_range_setpoints(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    from geometry_msgs.msg import WrenchStamped

    from vhmpc_ros.ros import qos

    # Single setpoints, not a stream: hold each long enough for the WARN to be the latest status.
    procs.start("plant", [executable("plant"), "--ros-args", *REALTIME, "-p", "setpoint_hold_s:=2.0"])
    rec = Recorder(ros_node)
    cmd_pub = ros_node.node.create_publisher(WrenchStamped, "cmd_wrench", qos.CMD_WRENCH)
    procs.wait_for(lambda: rec.plant and cmd_pub.get_subscription_count() > 0, STARTUP_TIMEOUT_S,
                   what="the plant", spin=ros_node)  # fmt: skip
    assert rec.plant[-1][2]["failsafe_active"] == "true"  # no setpoint yet: it holds itself

    def send(thrust_n: float) -> None:
        msg = WrenchStamped()
        msg.header.stamp = ros_node.node.get_clock().now().to_msg()
        msg.header.frame_id = "base_link"
        msg.wrench.force.z = thrust_n
        cmd_pub.publish(msg)

    def counted(key: str) -> int:
        return int(rec.plant[-1][2][key]) if rec.plant else 0

    procs.wait_for(lambda: send(float("nan")) or counted("rejected_setpoints") >= 1, 10.0,
                   what="a rejection", spin=ros_node)  # fmt: skip
    procs.wait_for(lambda: send(100.0) or counted("saturated_setpoints") >= 1, 10.0,
                   what="a saturation", spin=ros_node)  # fmt: skip

    assert rec.plant[-1][0] == 1  # WARN
    procs.wait_for_output("plant", r"setpoint rejected, previous input held: wrench: non-finite", 5.0)
    procs.wait_for_output("plant", r"outside the input limits: saturated", 5.0)
    assert procs.stop_all() == {"plant": 0}, procs.report()


def _fill(msg, fields: dict) -> None:
    """Set message fields from a dict, the way ``ros2 topic pub`` reads its YAML argument."""
    for name, value in fields.items():
        current = getattr(msg, name)
        if isinstance(value, dict):
            _fill(current, value)
        elif isinstance(value, list):
            item_type = type(msg).SLOT_TYPES[list(msg.get_fields_and_field_types()).index(name)]
            items = []
            for entry in value:
                item = _message_class(item_type.value_type)()
                _fill(item, entry)
                items.append(item)
            setattr(msg, name, items)
        else:
            setattr(msg, name, type(current)(value))


def _message_class(namespaced):
    import importlib

    package, *_, name = namespaced.namespaces + [namespaced.name]
    return getattr(importlib.import_module(f"{package}.msg"), name)


def test_the_readme_ros2_topic_pub_line_is_the_thesis_mission() -> None:
    import shlex

    import yaml
    from geometry_msgs.msg import PoseArray

    from msg_adapters import mission_from_pose_array

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    line = next(ln for ln in readme.splitlines() if ln.startswith("ros2 topic pub --once /waypoints"))
    words = shlex.split(line)
    assert words[:6] == ["ros2", "topic", "pub", "--once", "/waypoints", "geometry_msgs/msg/PoseArray"]
    msg = PoseArray()
    _fill(msg, yaml.safe_load(words[6]))

    mission = mission_from_pose_array(msg)

    assert np.array_equal(mission.waypoints_m, CFG.mission.waypoints_m)
    assert np.array_equal(mission.final_position_m, CFG.mission.final_position_m)
    assert mission.final_yaw_rad == CFG.mission.final_yaw_rad
