"""Safety over DDS: the plant's setpoint watchdog and failsafe, and clean stops on SIGINT."""

from __future__ import annotations

import numpy as np
import pytest

from nodes_support import CFG, LOCKSTEP, REALTIME, RHO_M, SHORT, THESIS, Recorder, planner_gone, start_nodes
from ros_harness import ProbeNode, ProcessGroup

pytestmark = pytest.mark.ros

SETPOINT_HOLD_S = 0.25  # the realtime watchdog's hold in the test below (default 0.05 s)


def _failsafe_entries(rec: Recorder) -> list[tuple[float, dict[str, str]]]:
    return [(stamp, values) for stamp, (_, _, values) in zip(rec.plant_stamps, rec.plant)
            if values["failsafe_active"] == "true"]  # fmt: skip


def test_setpoint_loss_engages_the_failsafe_after_the_hold_time(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    # Realtime: the watchdog under test runs on the wall clock. The hold is 0.25 s here (default
    # 0.05 s): a planner starved of the CPU for 50 ms on a loaded machine would trip it before the
    # stop, and the hold's value is not what is tested, that it is waited out is.
    hold = ("-p", f"setpoint_hold_s:={SETPOINT_HOLD_S}")
    start_nodes(procs, clock=REALTIME, plant_args=hold)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    procs.wait_for(
        lambda: rec.plant and rec.plant[-1][2]["failsafe_active"] == "false" and len(rec.commands) > 50,
        30.0,
        what="the plant following the planner's setpoints",
        spin=ros_node,
    )
    engaged_before = len(_failsafe_entries(rec))

    assert procs.stop("planner") == 0, procs.report()
    procs.wait_for(
        lambda: len(_failsafe_entries(rec)) > engaged_before,
        10.0,
        what="the plant's failsafe",
        fail_on_exit=["plant"],
        spin=ros_node,
    )
    stamp, values = _failsafe_entries(rec)[engaged_before]  # published as it engaged
    procs.wait_for(lambda: rec.odom[-1][0] > stamp + 2.0, 10.0, "2 s of failsafe hover", ["plant"], ros_node)

    last_setpoint_s = rec.commands[-1][0]
    # Not before the hold time, in the plant's own terms: its time since the setpoint's stamp
    # (the status's stamp), or its wall time since the setpoint arrived (setpoint_age_s, taken as
    # it engaged). A plant catching up after a stall engages on an early step of the catch-up,
    # whose stamp lags the wall clock: the second then holds. 20 ms for the stamps' own slack.
    waited_s = max(stamp - last_setpoint_s, float(values["setpoint_age_s"]))
    assert waited_s >= SETPOINT_HOLD_S - 0.02, (stamp - last_setpoint_s, values)
    assert int(values["setpoint_losses"]) >= 1
    hold = np.array([x for t, x in rec.odom if t >= stamp])
    assert np.max(np.abs(hold[:, 2] - hold[0, 2])) < 0.2  # holds its altitude: does not fall
    assert np.linalg.norm(hold[-1, 3:6]) < 0.1
    procs.wait_for_output(
        "plant", r"failsafe engaged: setpoint older than 0\.25 s", 5.0, fail_on_exit=["plant"]
    )
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


def test_lockstep_plant_runs_on_in_failsafe_when_the_planner_is_gone(
    procs: ProcessGroup, ros_node: ProbeNode
) -> None:
    start_nodes(procs)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(SHORT)
    rec.wait_captured(procs, 1)

    assert procs.stop("planner") == 0, procs.report()
    planner_gone(ros_node, procs)
    procs.wait_for(lambda: _failsafe_entries(rec), 20.0, "the plant's failsafe", ["plant"], ros_node)
    stamp, _ = _failsafe_entries(rec)[-1]
    procs.wait_for(
        lambda: rec.odom[-1][0] > stamp + 2.0, 20.0, "simulated time going on", ["plant"], ros_node
    )

    hold = np.array([x for t, x in rec.odom if t >= stamp])
    assert np.max(np.linalg.norm(hold[:, 0:3] - SHORT.final_position_m, axis=1)) < RHO_M
    procs.wait_for_output("plant", r"failsafe engaged: no answer for step", 5.0, fail_on_exit=["plant"])
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()


@pytest.mark.parametrize("clock", [REALTIME, LOCKSTEP], ids=["realtime", "lockstep"])
def test_sigint_stops_each_node_cleanly_mid_flight(procs: ProcessGroup, ros_node: ProbeNode, clock) -> None:
    start_nodes(procs, clock=clock)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(THESIS)
    procs.wait_for(
        lambda: (s := rec.status(1)) is not None and int(s["cycle"]) >= 10,
        60.0,
        what="ten MPC cycles of the mission",
        spin=ros_node,
    )

    assert procs.stop("planner") == 0, procs.report()
    assert procs.stop("plant") == 0, procs.report()
    for name in ("planner", "plant"):
        assert not procs[name].escalated, procs.report()
        assert "Traceback" not in procs[name].output(), procs.report()


def test_setpoints_keep_their_rate_while_the_optimizer_runs(procs: ProcessGroup, ros_node: ProbeNode) -> None:
    slow = ["-p", "mpc.nodes_per_phase:=30", "-p", "mpc.solve_budget_s:=0.0"]  # solves of up to seconds
    # The stops on late ticks and on old odometry are off: under a heavy load (coverage at load 7)
    # they held the mission back (eight cycles not reached in 120 s), and what this test judges is
    # whether the setpoint loop waits for the optimizer, not those stops (test_starved, test_runtime).
    slow += ["-p", "command_stall_s:=10.0", "-p", "link_delay_max_s:=10.0"]
    start_nodes(procs, clock=REALTIME, planner_args=slow)
    rec = Recorder(ros_node)
    rec.wait_ready(procs)
    rec.publish(THESIS)
    procs.wait_for(
        lambda: (s := rec.status(1)) is not None and int(s["cycle"]) >= 8,
        120.0,
        what="eight MPC cycles",
        spin=ros_node,
    )

    flying = [v for _, _, v in rec.planner if v.get("mission_id") == "1" and v["status"] != "none"]
    solve_ms = np.array([float(v["solve_ms"]) for v in flying])
    start = float(flying[0]["time_s"])
    stamps = np.array([t for t, _ in rec.commands if t >= start])
    gap_s = float(np.max(np.diff(stamps)))
    longest_s = float(np.max(solve_ms)) * 1e-3
    period_s = 1.0 / CFG.planner.control_rate_hz
    # Judged against the solves themselves, not a wall-clock figure: a load that stretches the
    # gaps stretches the solves too. The cold solves at N = 30 last many setpoint periods
    # (at least 5 are needed to tell anything) ...
    assert longest_s >= 5 * period_s, solve_ms
    # ... and a setpoint loop that waited for the optimizer (or a solver holding the GIL) would
    # stop for a whole solve: this one never stops for half of the longest.
    assert gap_s < 0.5 * longest_s, f"setpoints waited {gap_s * 1e3:.0f} ms (solves {np.round(solve_ms)} ms)"
    assert procs.stop_all() == {"plant": 0, "planner": 0}, procs.report()
