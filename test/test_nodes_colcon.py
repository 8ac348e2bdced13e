"""The colcon-installed executables (``lib/vhmpc_ros/planner``, ``plant``) connect and fly a short mission."""

from __future__ import annotations

import pytest

from nodes_support import LOCKSTEP, SHORT, Recorder, assert_flown
from ros_harness import ProbeNode, ProcessGroup
from test_colcon_build import PACKAGE, ColconWorkspace, _sourced, workspace  # noqa: F401 - the fixture

pytestmark = [pytest.mark.colcon, pytest.mark.ros]


def test_installed_nodes_fly_a_short_mission(
    workspace: ColconWorkspace,  # noqa: F811 - the fixture imported above
    procs: ProcessGroup,
    ros_node: ProbeNode,
) -> None:
    lib = workspace.prefix / "lib" / PACKAGE
    for name in ("plant", "planner"):
        procs.start(name, _sourced(workspace, str(lib / name), "--ros-args", *LOCKSTEP))
    rec = Recorder(ros_node)
    rec.wait_ready(procs)

    rec.publish(SHORT)
    rec.wait_captured(procs, 1)

    assert_flown(rec, SHORT)
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()
