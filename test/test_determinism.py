"""Lockstep flights are reproducible by construction, not by the machine's luck.

A lockstep flight may depend on nothing but its inputs: no wall-clock limit may
reach the solver (the planner reports the budget it uses, which must be zero),
and two flights of the same mission, one of them with every core kept busy by
other processes, must publish the same setpoints and see the same odometry, bit
for bit. A planner that kept its 30 ms wall-time budget in lockstep passes on an
idle fast machine; under the load its solves stop at different iterates.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from nodes_support import SHORT, Recorder, start_nodes
from ros_harness import ProbeNode, ProcessGroup, start_burners
from vhmpc_ros.core.controller import VhMpc
from vhmpc_ros.core.params import load_config

DISTURBANCE = [
    "-p",
    "disturbance.bound:=0.5",
    "-p",
    "disturbance.profile:=random",
    "-p",
    "disturbance.seed:=2",
]


def test_a_zero_budget_reaches_no_nlp_as_a_wall_time_limit() -> None:
    """The in-process contract lockstep relies on: solve_budget_s = 0 turns every limit off."""
    cfg = load_config()
    assert cfg.mpc.solve_budget_s > 0  # the default has one: the zero below is what is tested
    budgeted = VhMpc(cfg, cfg.mission)
    budgeted.prepare()
    assert all(ocp.settings.max_wall_time_s for ocp in budgeted.problems)
    cfg0 = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, solve_budget_s=0.0))
    ctrl = VhMpc(cfg0, cfg0.mission)
    ctrl.prepare()
    assert ctrl.problems, "prepare built the mission's NLPs"
    assert all(ocp.settings.max_wall_time_s is None for ocp in ctrl.problems)


def _fly(group: ProcessGroup, probe: ProbeNode, burners: int) -> tuple[dict, dict, dict[str, str]]:
    """Fly SHORT in lockstep with ``burners`` busy processes beside; return odometry, setpoints, status."""
    with group:
        start_burners(group, burners)
        start_nodes(group, plant_args=DISTURBANCE)
        rec = Recorder(probe)
        rec.wait_ready(group)
        rec.publish(SHORT)
        rec.wait_captured(group, 1)
        status = rec.status(1)
        assert group["planner"].running() and group["plant"].running(), group.report()
    rec.assert_nothing_rejected()
    until = float(status["capture_time_s"]) + 1.0
    odom = {t: x for t, x in rec.odom if t <= until}
    setpoints: dict[float, np.ndarray] = {}
    for t, u in rec.commands:
        if t <= until:
            # Lockstep answers a re-sent step again: the answer must not change.
            assert t not in setpoints or np.array_equal(setpoints[t], u), f"two setpoints for t = {t}"
            setpoints[t] = u
    return odom, setpoints, status


@pytest.mark.ros
def test_lockstep_flights_are_reproducible_under_cpu_load(
    procs: ProcessGroup, ros_node: ProbeNode, ros_env: dict[str, str], tmp_path: Path
) -> None:
    idle = _fly(procs, ros_node, burners=0)
    loaded = _fly(ProcessGroup(ros_env, tmp_path / "loaded"), ros_node, burners=os.cpu_count() or 2)

    for _, _, status in (idle, loaded):
        assert status["clock_mode"] == "lockstep"
        assert float(status["solve_budget_ms"]) == 0.0  # the effective budget: no wall-time limit
    (odom_a, cmd_a, status_a), (odom_b, cmd_b, status_b) = idle, loaded
    assert status_a["capture_time_s"] == status_b["capture_time_s"]
    assert status_a["cycle"] == status_b["cycle"]
    # The test's best-effort odometry subscription may miss a sample under load, never most.
    for a, b in ((odom_a, odom_b), (cmd_a, cmd_b)):
        common = sorted(set(a) & set(b))
        assert len(common) > 0.9 * max(len(a), len(b)) > 100
        different = [t for t in common if not np.array_equal(a[t], b[t])]  # bit for bit
        assert not different, f"{len(different)} of {len(common)} samples differ, first at t = {different[0]}"
