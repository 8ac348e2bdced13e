"""The plant node when its integration diverges (found by `make coverage`: no test reached it).

No validated configuration makes the simulation diverge (the disturbance is bounded to
1000, setpoints are clipped to the input box), so the test injects the fault: the plant
node runs with ``Plant.advance`` raising ``NonFiniteStateError`` once a trigger file
exists, as a broken model or integrator would. What a user watching the vehicle must
see: never a non-finite odometry, the last finite state held, the plant's diagnostics
at ERROR saying so, one log line, and a clean stop.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from msg_adapters import time_from_seconds, wrench_from_control
from nodes_support import REALTIME, Recorder
from ros_harness import ProbeNode, ProcessGroup
from sim_plant.plant import hover_input
from vhmpc_ros.core.params import load_config
from vhmpc_ros.ros import qos

pytestmark = pytest.mark.ros

ERROR = 2

INJECT = """
import os, sys
from sim_plant import plant, plant_node

TRIGGER = os.environ["VHMPC_TEST_DIVERGE"]
real_advance = plant.Plant.advance


def advance(self, *args, **kwargs):
    if os.path.exists(TRIGGER):
        raise plant.NonFiniteStateError(f"injected divergence at t = {self.time_s} s")
    return real_advance(self, *args, **kwargs)


plant.Plant.advance = advance
sys.argv[0] = "plant"
raise SystemExit(plant_node.main())
"""


def test_a_diverged_integration_holds_the_last_finite_state_and_says_so(
    procs: ProcessGroup, ros_node: ProbeNode, tmp_path: Path
) -> None:
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry

    from msg_adapters import seconds_from_time, state_from_odometry

    trigger = tmp_path / "diverge"
    procs.start("plant", [sys.executable, "-c", INJECT, "--ros-args", *REALTIME],
                env={"VHMPC_TEST_DIVERGE": str(trigger)})  # fmt: skip
    rec = Recorder(ros_node)  # counts any odometry the adapters refuse (a non-finite one)
    after: list[tuple[float, np.ndarray]] = []  # every odometry message once the fault is injected
    ros_node.node.create_subscription(
        Odometry,
        "odom",
        lambda msg: after.append((seconds_from_time(msg.header.stamp), state_from_odometry(msg)))
        if trigger.exists() else None,
        qos.ODOM,
    )  # fmt: skip
    pub = ros_node.node.create_publisher(WrenchStamped, "cmd_wrench", qos.CMD_WRENCH)
    climb = hover_input(load_config().vehicle) + np.array([2.0, 0.0, 0.0, 0.0])  # 2 N above hover: climbing

    def send() -> None:
        # Stamped with the plant's own time (its last odometry): still accepted once that time
        # stops, so the failsafe stays out. (A commander on its own clock gets its setpoints
        # refused as ahead a second later; the lost stream below stands for that.)
        if rec.odom:
            pub.publish(wrench_from_control(climb, time_from_seconds(rec.odom[-1][0])))

    def climbing() -> bool:
        released = rec.plant and rec.plant[-1][2]["failsafe_active"] == "false"
        return bool(released and rec.odom and rec.odom[-1][1][5] > 0.2)

    timer = ros_node.node.create_timer(0.01, send)
    try:
        procs.wait_for(climbing, 60.0, "the plant climbing on the commander's stream", ["plant"], ros_node)
        n_before = len(rec.plant)
        last_t, last_x = rec.odom[-1]
        trigger.touch()
        procs.wait_for(lambda: len(rec.plant) >= n_before + 3, 30.0, "three statuses", ["plant"], ros_node)
    finally:
        ros_node.node.destroy_timer(timer)
    statuses = rec.plant[n_before + 1 :]  # the first may predate the fault
    assert all(s[:2] == (ERROR, "integration diverged") for s in statuses), [s[:2] for s in statuses]
    assert all(v["failsafe_active"] == "false" for _, _, v in statuses)
    # The stream stops: the failsafe engages, and the status still names the divergence first.
    engaged = lambda: rec.plant[-1][2]["failsafe_active"] == "true"  # noqa: E731
    procs.wait_for(engaged, 30.0, "the failsafe", ["plant"], ros_node)
    level, message, _ = rec.plant[-1]
    assert level == ERROR and message.startswith("integration diverged; failsafe "), message
    assert len({v["sim_time_s"] for _, _, v in statuses}) == 1  # the simulation stopped
    rec.assert_nothing_rejected()  # no non-finite odometry, before or after
    # The odometry goes on (the planner sees it stale and stops commanding), always the last
    # finite state: the vehicle was climbing, not at rest at the origin.
    frozen_t, frozen_x = after[-1]
    repeats = [x for t, x in after if t == frozen_t]
    assert frozen_t >= last_t and len(repeats) >= 10  # a second of 100 Hz odometry at least
    assert frozen_x[2] > 0.0 and frozen_x[5] > 0.2 and np.all(np.isfinite(frozen_x))
    for x in repeats:
        np.testing.assert_array_equal(x, frozen_x)
    assert all(t <= frozen_t for t, _ in after)  # time never moved past the divergence
    assert procs["plant"].output().count("integration diverged, state frozen: injected divergence") == 1
    assert procs.stop_all() == {"plant": 0}, procs.report()
