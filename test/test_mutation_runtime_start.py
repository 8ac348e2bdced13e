"""The planner runtime's initial state, its status words and its cycle exclusion, exactly (`make mutate`).

What test_mutation_runtime.py left open about a runtime that has just been made and its first
cycles: the diagnostics before any mission (no NLP built), the first look at the link (judged
against its limit, not the lower resume threshold), the first lockstep step after a release (it
runs a cycle), the bounded windows of solve times behind the expected latencies and the bounded
odometry buffer of a cycle; then the status words (a cycle that ran no plan, a failed solve, the
faults named beside a conflict or stale odometry), odometry exactly as old as the timeout, and a
cycle asked for while another runs. Same style: a fake wall clock, hand-made states, no mission
solved (the controller's cycle replaced by a hand-made report).
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from test_mutation_runtime import (
    OTHER,
    SHORT,
    Planner,
    _unsolved,
    at,
    lockstep_flying,
    lockstep_started,
    odometry,
    realtime_scripted,
    realtime_verbs,
    runtime,
    said,
    start,
)
from vhmpc_ros.core.runtime import OBSERVATION_BUFFER, Level

IDLE = "idle: holding hover, waiting for waypoints"


# ---- a runtime just made


def test_before_any_mission_the_diagnostics_say_no_nlp_was_built() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at())
    v = rt.run_cycle(0.0).status.values
    assert v["mission_nlps_built"] == 0 and type(v["mission_nlps_built"]) is int
    assert math.isnan(v["mission_build_s"]) and v["mission_start_s"] == "nan"


def test_a_link_under_its_limit_at_the_first_look_is_flown_over() -> None:
    # 180 ms one way, limit 200 ms: under the limit, though over the 160 ms a slow link must
    # come back under before it is flown again.
    clock = [0.18]
    rt, log, _ = realtime_verbs(clock, link_delay_max_s=0.2, odom_timeout_s=1.0, latency_compensation=False)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.18) is not None
    assert rt.counters["link_too_slow"] == 0 and log.lines == []
    out = rt.run_cycle(0.18)
    assert (out.status.level, out.status.message) == (Level.OK, IDLE)
    assert out.status.values["commanding"] is True and out.status.values["odom_age_ms"] == pytest.approx(
        180.0
    )


def test_the_first_lockstep_step_after_a_release_runs_a_cycle() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at(1.0, 2.0, 3.0))
    rt.submit_mission(SHORT)  # simulated time has started
    rt.suspend()
    assert said(rt.release()) == (True, "released 0 NLPs and mission 1 (waiting)")
    rt.wake()
    step = rt.answer_step(0.0)  # nothing waits, nothing to replan: the cycle is due by the clock
    assert step.setpoint is not None and step.output is not None
    assert (step.output.status.level, step.output.status.message) == (Level.OK, IDLE)
    rt.on_odometry(0.05, at(1.0, 2.0, 3.0))
    assert rt.answer_step(0.05).output is None  # within the cycle period
    rt.on_odometry(0.1, at(1.0, 2.0, 3.0))
    assert rt.answer_step(0.1).output.status.values["time_s"] == "0.100000"


def test_the_expected_latency_is_the_median_of_the_latest_latency_window_warm_solves(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    Planner(monkeypatch, [0.2, 0.01, 0.01, 0.05, 0.05])  # a first solve, then warm ones
    rt, _, _ = runtime(lockstep=True, latency_window=2)
    rt.on_odometry(0.0, at(z=2.0))
    start(rt, SHORT, 0.0)
    expected = [rt.run_cycle(t).status.values["expected_latency_ms"] for t in (0.1, 0.2, 0.3, 0.4)]
    assert expected == pytest.approx([10.0, 10.0, 30.0, 50.0])  # the two latest: older ones forgotten


def test_a_new_mission_allows_for_the_median_of_the_latest_latency_window_first_solves(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    solver, clock, rt, _ = realtime_scripted(monkeypatch, 1.0, latency_window=1)
    solver.solves = [(0.3, 2.0), (0.1, 2.0), (0.01, 2.0)]
    assert start(rt, SHORT, 1.0).status.values["latency_compensation_ms"] == pytest.approx(60.0)
    odometry(rt, clock, 1.3)
    assert start(rt, OTHER, 1.3).status.values["latency_compensation_ms"] == pytest.approx(310.0)
    odometry(rt, clock, 1.6)
    v = start(rt, SHORT, 1.6).status.values  # only the latest first solve (100 ms), not the 300 ms one
    assert v["mission_id"] == 3 and v["mission_start_s"] == "1.710000"
    assert v["latency_compensation_ms"] == pytest.approx(110.0)


@pytest.mark.parametrize("after, passed", [(OBSERVATION_BUFFER - 1, 1), (OBSERVATION_BUFFER, 0)])
def test_a_cycle_sees_the_latest_2000_odometry_samples_only(monkeypatch, after: int, passed: int) -> None:
    # Flying SHORT from (1, 2, 3): one sample at its waypoint (2, 0, 2), then `after` samples back
    # at the start, 10 ms apart. The passage counts only if its sample is among the 2000 kept.
    rt, _, _ = lockstep_started(monkeypatch)
    rt.on_odometry(0.01, at(2.0, 0.0, 2.0))
    for k in range(after):
        rt.on_odometry(0.02 + 0.01 * k, at(1.0, 2.0, 3.0))
    out = rt.run_cycle(0.02 + 0.01 * after)
    assert out.status.values["active_waypoint"] == passed
    np.testing.assert_array_equal(out.target, [2.0, 2.0, 2.0] if passed else [2.0, 0.0, 2.0])


# ---- the status words


def test_a_failed_solve_flown_on_braking_is_an_error_in_its_own_words(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, _unsolved)
    out = rt.run_cycle(0.1)
    assert (out.status.level, out.status.message) == (Level.ERROR, "not solved")
    assert out.status.values["source"] == "hover"


STALL_SAID = "setpoint stream stalled (900 ms): not commanding"


def stalled(**settings):
    """An idle realtime runtime at (0, 0, 1) whose setpoint stream just stalled 900 ms (limit 50 ms)."""
    rt, log, wall = runtime(command_stall_s=0.05, command_resume_s=1.0, **settings)
    rt.on_odometry(0.0, at())
    rt.setpoint(0.0)
    wall.t_s += 0.9
    assert rt.setpoint(0.0) is None
    return rt, log


def test_a_conflict_names_the_faults_beside_it() -> None:
    rt, _ = stalled()
    rt.set_conflict("another node publishes on the command topic")
    out = rt.run_cycle(0.0)
    assert out.status.level is Level.ERROR
    assert out.status.message == f"another node publishes on the command topic: not commanding; {STALL_SAID}"


def test_stale_odometry_names_the_faults_beside_it() -> None:
    rt, _ = stalled(odom_timeout_s=0.3)
    out = rt.run_cycle(0.5)
    assert out.status.level is Level.ERROR
    assert out.status.message == (
        "odometry stale (0.500 s old, timeout 0.3 s): not commanding, no new plan "
        f"(the autopilot's failsafe holds); {STALL_SAID}"
    )


# ---- odometry freshness


def test_odometry_exactly_as_old_as_the_timeout_is_still_fresh() -> None:
    rt, log, _ = runtime(odom_timeout_s=0.25)
    rt.on_odometry(0.5, at())
    assert rt.setpoint(0.75) is not None  # 0.25 s old: not past the timeout
    assert rt.counters["odom_losses"] == 0 and log.lines == []
    out = rt.run_cycle(0.75)
    assert (out.status.level, out.status.message) == (Level.OK, IDLE)
    assert out.status.values["commanding"] is True
    assert rt.setpoint(0.76) is None and rt.counters["odom_losses"] == 1  # past it


# ---- one cycle at a time


def test_a_cycle_asked_for_while_another_runs_returns_at_once_with_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    entered, leave = threading.Event(), threading.Event()
    solves = []

    def cycle(self, t_s: float, x: np.ndarray):
        solves.append(t_s)
        if len(solves) == 2:  # the first replan: hangs until the test lets it go
            entered.set()
            leave.wait(10.0)
        return _unsolved(self, t_s, x)

    rt, _, _ = lockstep_started(monkeypatch, cycle)
    outputs = []
    worker = threading.Thread(target=lambda: outputs.append(rt.run_cycle(0.1)), daemon=True)
    worker.start()
    try:
        assert entered.wait(10.0), "the first cycle never started"
        assert rt.run_cycle(0.2) is None  # at once: no waiting for the one running
        assert len(solves) == 2 and not leave.is_set()  # the start's solve and the running one
    finally:
        leave.set()
        worker.join(10.0)
    assert outputs[0].status.message == "not solved"  # the running cycle ends as usual
