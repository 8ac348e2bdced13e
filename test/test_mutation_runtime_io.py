"""The planner runtime's link verdict, odometry intake and cycle output, exactly (`make mutate`).

What these pin down, as the operator sees it, with no mission solved (a fake wall clock, hand-made
states, the controller's cycle replaced): the slow-link verdict's line and status word for word in
milliseconds; the link judged slow only past its limit (not at it, nor between 80 % of it and it
before it was slow) and flown again once back at 80 % of it, never judged in lockstep; the
``link_too_slow`` and ``solve_budget_ms`` diagnostics; the waypoint a cycle names as its target;
odometry within the stamp resolution of the last being a repeat; every lockstep gap counted; and
odometry in single precision flown as its double-precision value.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from test_mutation_runtime import (
    AT_REST,
    CFG,
    DET,
    SHORT,
    _unsolved,
    at,
    errors,
    infos,
    lockstep_flying,
    realtime_verbs,
    runtime,
)
from test_runtime import ListLog
from vhmpc_ros.core.runtime import STAMP_EPS_S, Level, PlannerRuntime, RuntimeSettings

HOVER_N = CFG.vehicle.hover_thrust_n
BLIND = ": not commanding (the autopilot's failsafe holds the vehicle)"
NO_PLAN = ": not commanding, no new plan (the autopilot's failsafe holds)"

# ---- the link: its verdict in words


def test_a_slow_link_is_said_in_milliseconds_in_the_log_and_the_cycles_status() -> None:
    clock = [1.0]
    rt, log, _ = realtime_verbs(clock, link_delay_max_s=0.6, odom_timeout_s=5.0, latency_compensation=False)
    rt.on_odometry(0.0, at())  # measured at 0, here 1 s later
    assert rt.setpoint(0.0) is None
    problem = (
        "link too slow (odometry arrives 1000 ms old, median of the last 1; limit 600 ms): "
        "its feedback comes too late to stabilise the vehicle"
    )
    assert errors(log) == [problem + BLIND]
    out = rt.run_cycle(0.0)
    assert out.status.level is Level.ERROR
    assert out.status.message == problem + NO_PLAN
    v = out.status.values
    assert (v["commanding"], v["link_too_slow"], v["odom_losses"]) == (False, 1, 0)


def test_the_slow_link_line_counts_the_arrivals_its_median_is_of() -> None:
    clock = [0.75]
    rt, log, _ = realtime_verbs(clock, link_delay_max_s=0.5, odom_timeout_s=5.0, latency_compensation=False)
    for stamp_s in (0.0, 0.125, 0.25):  # each 750, 625 and 500 ms old: the median is 625 ms
        rt.on_odometry(stamp_s, at())
    assert rt.setpoint(0.25) is None
    assert errors(log)[-1] == (
        "link too slow (odometry arrives 625 ms old, median of the last 3; limit 500 ms): "
        "its feedback comes too late to stabilise the vehicle" + BLIND
    )


# ---- the link: where it is too slow and where it is fast enough again

LIMIT_S = 0.15625  # 5/32 s: it, 80 % of it and the ages below are exact in binary
RESUME_S = 0.125  # 0.8 of the limit


def arrive(rt: PlannerRuntime, clock: list[float], stamp_s: float, age_s: float) -> None:
    clock[0] = stamp_s + age_s
    rt.on_odometry(stamp_s, at())


def linked() -> tuple[PlannerRuntime, list[float], ListLog]:
    clock = [0.0]
    rt, log, _ = realtime_verbs(
        clock, link_delay_max_s=LIMIT_S, odom_timeout_s=5.0, latency_compensation=False
    )
    return rt, clock, log


def test_a_link_exactly_at_its_limit_or_between_the_resume_fraction_and_it_is_flown() -> None:
    rt, clock, log = linked()
    arrive(rt, clock, 0.5, 0.140625)  # 90 % of the limit, never found too slow: flown
    assert rt.setpoint(0.5) is not None
    arrive(rt, clock, 0.515625, LIMIT_S)  # the median is the mean of the two: still under
    arrive(rt, clock, 0.53125, LIMIT_S)  # the median is the limit itself: still flown
    assert rt.setpoint(0.53125) is not None
    assert rt.counters["link_too_slow"] == 0 and errors(log) == []
    for stamp_s in (0.546875, 0.5625, 0.578125):  # the median is past the limit: too slow
        arrive(rt, clock, stamp_s, 0.171875)
    assert rt.link_delay_s() > LIMIT_S
    assert rt.setpoint(0.578125) is None
    assert rt.counters["link_too_slow"] == 1


def test_a_slow_link_is_flown_again_at_80_percent_of_its_limit_not_above() -> None:
    rt, clock, log = linked()
    arrive(rt, clock, 0.5, 0.25)
    assert rt.setpoint(0.5) is None  # too slow
    for k in (1, 2):  # 90 % of the limit: the median, under the limit but not under 80 % of it
        arrive(rt, clock, 0.5 + k / 64, 0.140625)
    assert rt.setpoint(0.53125) is None
    for k in (3, 4, 5, 6):  # the median is 80 % of the limit exactly: fast enough again
        arrive(rt, clock, 0.5 + k / 64, RESUME_S)
    assert rt.link_delay_s() == RESUME_S
    assert rt.setpoint(0.59375) is not None
    assert infos(log)[-1] == "link fast enough again after 0.09 s: holding"
    assert rt.counters["link_too_slow"] == 1


def test_a_slow_link_is_not_judged_once_switched_to_lockstep() -> None:
    clock = [1.0]
    rt, log, _ = realtime_verbs(clock, link_delay_max_s=0.2, odom_timeout_s=5.0, latency_compensation=False)
    rt.on_odometry(0.0, at())
    assert rt.setpoint(0.0) is None  # realtime: too slow
    rt.update_settings(lockstep=True)  # simulated time: there is no link delay to judge
    u = rt.setpoint(0.0)
    assert u is not None
    np.testing.assert_allclose(u, [HOVER_N, 0.0, 0.0, 0.0], atol=1e-9)
    assert infos(log)[-1] == "link fast enough again after 0.00 s: holding"
    out = rt.run_cycle(0.0)
    assert out.status.level is Level.OK
    assert out.status.message == "idle: holding hover, waiting for waypoints"
    assert out.status.values["commanding"] is True


# ---- the cycle's diagnostics and output


def test_the_link_too_slow_count_reads_zero_before_any() -> None:
    rt, _, _ = runtime()
    rt.on_odometry(0.0, at())
    v = rt.run_cycle(0.0).status.values
    assert v["link_too_slow"] == 0 and type(v["link_too_slow"]) is int


def test_the_solve_budget_is_reported_in_milliseconds() -> None:
    cfg = dataclasses.replace(CFG, mpc=dataclasses.replace(CFG.mpc, solve_budget_s=0.04))
    rt = PlannerRuntime(cfg, RuntimeSettings(lockstep=False), clock=lambda: 0.0, wall=lambda: 0.0)
    rt.on_odometry(0.0, at())
    assert rt.run_cycle(0.0).status.values["solve_budget_ms"] == pytest.approx(40.0, abs=1e-9)
    det = PlannerRuntime(DET, RuntimeSettings(lockstep=False), clock=lambda: 0.0, wall=lambda: 0.0)
    det.on_odometry(0.0, at())
    assert det.run_cycle(0.0).status.values["solve_budget_ms"] == 0.0


def test_a_flying_cycle_names_the_waypoint_it_flies_to(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, out = lockstep_flying(monkeypatch, _unsolved)
    np.testing.assert_array_equal(out.target, SHORT.waypoints_m[0])  # the mission's start
    np.testing.assert_array_equal(rt.run_cycle(0.1).target, [2.0, 0.0, 2.0])  # and each cycle after


def test_a_captured_mission_names_no_target(monkeypatch: pytest.MonkeyPatch) -> None:
    rt, _, _ = lockstep_flying(monkeypatch, _unsolved, AT_REST, t_s=0.5)
    rt.run_cycle(0.6)
    out = rt.run_cycle(0.7)
    assert out.status.values["phase"] == "captured" and out.target is None


# ---- odometry in


def test_odometry_exactly_one_stamp_resolution_later_is_a_repeat_and_just_after_it_is_new() -> None:
    rt, _, _ = runtime(lockstep=True)
    rt.on_odometry(0.0, at(1.0))
    rt.on_odometry(STAMP_EPS_S, at(3.0))  # the same stamp, as far as stamps go
    assert rt.latest.t_s == 0.0 and rt.latest.x[0] == 1.0
    np.testing.assert_allclose(rt.setpoint(0.0), [HOVER_N, 0.0, 0.0, 0.0], atol=1e-9)  # at the hold
    rt.on_odometry(2 * STAMP_EPS_S, at(3.0))
    assert rt.latest.t_s == 2 * STAMP_EPS_S and rt.latest.x[0] == 3.0


def test_every_lockstep_gap_counts_one_odometry_loss() -> None:
    rt, log, _ = runtime(lockstep=True, odom_timeout_s=0.3)
    rt.on_odometry(0.0, at())
    rt.on_odometry(0.5, at())  # 0.5 s without odometry
    rt.on_odometry(0.6, at())
    rt.on_odometry(1.5, at())  # 0.9 s more
    assert rt.counters["odom_losses"] == 2
    v = rt.run_cycle(1.5).status.values
    assert v["odom_losses"] == 2
    rt.on_odometry(2.0, at())
    assert rt.run_cycle(2.0).status.values["odom_losses"] == 3


def test_single_precision_odometry_is_flown_as_its_double_precision_value() -> None:
    x = at(0.1, 0.2, 1.3, psi=0.4)
    x[3:6] = 0.3, -0.2, 0.1
    x[9:11] = 0.3, -0.1
    single = x.astype(np.float32)
    setpoints = []
    for state in (single, single.astype(np.float64)):
        rt, _, _ = runtime(lockstep=True, odom_timeout_s=0.3)
        rt.on_odometry(0.0, at(0.0, 0.0, 1.0))
        rt.on_odometry(5.0, state)  # a gap: braking where it came back
        setpoints.append(rt.setpoint(5.0))
    np.testing.assert_array_equal(setpoints[0], setpoints[1])
