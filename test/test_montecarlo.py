"""``vhmpc montecarlo``: the draws' constraints, a small campaign end to end, and its replay command."""

from __future__ import annotations

import dataclasses
import json
import math
import shlex

import numpy as np
import pytest

from sim_plant.disturbances import PROFILES
from vhmpc_ros.core.params import load_config
from vhmpc_ros.tools.cli import main
from vhmpc_ros.tools.commands.sim import build_parser as sim_parser
from vhmpc_ros.tools.montecarlo import Draw, Ranges, draw_run, failure_cause, write_report

CFG = load_config()
RHO_M = CFG.mpc.waypoint_tolerance_m


def _chain(d: Draw) -> np.ndarray:
    return np.vstack([d.x0()[0:3], np.array(d.waypoints_m), np.array(d.final_m)])


@pytest.mark.parametrize("seed", [0, 1, 12345])
def test_draws_respect_their_ranges(seed):
    r = Ranges()
    lo = np.array([-r.box_m[0] / 2, -r.box_m[1] / 2, 0.0])
    hi = np.array([r.box_m[0] / 2, r.box_m[1] / 2, r.box_m[2]])
    seen_w, seen_profiles, seen_components, seen_counts = set(), set(), set(), set()
    for i in range(150):
        d = draw_run(seed, i, r, CFG)
        assert d.index == i
        n = len(d.waypoints_m)
        seen_counts.add(n)
        assert r.waypoints_min <= n <= r.waypoints_max
        points = np.vstack([np.array(d.waypoints_m), np.array(d.final_m)])
        assert np.all(points >= lo) and np.all(points <= hi)
        gaps = np.linalg.norm(np.diff(_chain(d), axis=0), axis=1)
        assert np.all(gaps >= 2 * RHO_M), gaps
        assert -math.pi <= d.final_yaw_rad <= math.pi
        x0 = d.x0()
        assert np.all(np.abs(x0[0:3]) <= r.position_offset_m)
        assert np.all(np.abs(x0[3:6]) <= r.velocity_mps)
        assert np.all(np.abs(x0[6:9]) <= r.attitude_rad)
        assert np.all(np.abs(x0[9:12]) <= r.rate_radps)
        assert abs(d.mass_scale - 1) <= r.mass_error + 1e-12
        assert abs(d.inertia_scale - 1) <= r.inertia_error + 1e-12
        assert 0 <= d.linear_drag_n_per_mps <= r.linear_drag_max_n_per_mps
        assert d.bound in r.bounds and d.profile in r.profiles and d.components in r.components
        seen_w.add(d.bound)
        seen_profiles.add(d.profile)
        seen_components.add(d.components)
    # 150 draws cover every choice of the default sets.
    assert seen_w == {0.0, 1.0, 2.0}
    assert seen_profiles == set(PROFILES) - {"none"}
    assert seen_components == {"all", "translational"}
    assert seen_counts == set(range(3, 9))


def test_a_run_is_the_same_whatever_the_campaign_and_differs_between_seeds():
    r = Ranges()
    assert draw_run(4, 17, r, CFG) == draw_run(4, 17, r, CFG)
    assert draw_run(4, 17, r, CFG) != draw_run(5, 17, r, CFG)
    assert draw_run(4, 17, r, CFG) != draw_run(4, 18, r, CFG)


def test_spacing_and_box_are_options():
    r = Ranges(box_m=(4.0, 4.0, 3.0), waypoints_min=5, waypoints_max=5, min_spacing_m=2.5)
    for i in range(40):
        d = draw_run(0, i, r, CFG)
        assert len(d.waypoints_m) == 5
        assert np.all(np.linalg.norm(np.diff(_chain(d), axis=0), axis=1) >= 2.5)
    with pytest.raises(ValueError, match="cannot place"):
        draw_run(0, 0, Ranges(box_m=(0.5, 0.5, 0.5)), CFG)
    with pytest.raises(ValueError, match="profiles"):
        Ranges(profiles=("hurricane",))
    with pytest.raises(ValueError, match="waypoint counts"):
        Ranges(waypoints_min=4, waypoints_max=3)


def test_the_replay_command_parses_back_to_the_draw():
    for i in range(20):
        d = draw_run(3, i, Ranges(), CFG)
        args = sim_parser().parse_args(d.sim_argv(42.5))
        assert [tuple(float(v) for v in p.split(",")) for p in args.waypoints.split(";")] == list(
            d.waypoints_m
        )
        assert tuple(float(v) for v in args.final.split(",")) == d.final_m
        assert tuple(float(v) for v in args.initial_state.split(",")) == d.initial_state
        assert args.final_yaw_rad == d.final_yaw_rad
        assert (args.mass_scale, args.inertia_scale, args.linear_drag) == (
            d.mass_scale, d.inertia_scale, d.linear_drag_n_per_mps
        )  # fmt: skip
        assert (args.disturbance, args.profile, args.components, args.seed) == (
            d.bound, d.profile, d.components, d.disturbance_seed
        )  # fmt: skip
        assert args.budget_s == 0 and args.max_time_s == 42.5


def test_failure_causes_name_what_went_wrong():
    base = {
        "success": False,
        "waypoints": [
            {"passed": True, "min_distance_m": 0.3, "time_s": 2.0},
            {"passed": False, "min_distance_m": 3.2, "time_s": None},
        ],
        "final": {"passed": False, "min_distance_m": 9.0, "time_s": None},
        "flight_time_s": 30.0,
        "fallbacks": 4,
        "cycles_total": 300,
        "solver_failure_statuses": {"iteration_limit": 4},
        "final_error_m": 9.0,
        "final_speed_mps": 3.0,
    }
    stalled = failure_cause(base, CFG, max_tilt_rad=1.19)
    assert stalled["cause_kind"] == "stalled"
    assert "waypoint 2 of 2" in stalled["cause"] and "3.20 m" in stalled["cause"]
    assert "4 fallbacks in 300 cycles (iteration_limit 4)" in stalled["cause"]
    assert "tilt reached 1.19 rad" in stalled["cause"]
    for w in base["waypoints"]:
        w["passed"] = True
    capture = failure_cause({**base, "fallbacks": 0}, CFG, max_tilt_rad=0.2)
    assert capture["cause_kind"] == "not_captured"
    assert "speed 3.00 m/s" in capture["cause"] and "fallback" not in capture["cause"]
    assert "not attainable" not in capture["cause"]
    pushed = failure_cause({**base, "fallbacks": 0}, CFG, max_tilt_rad=0.2, position_drift_mps=0.88)
    assert "rest not attainable: w moves the position at 0.88 m/s" in pushed["cause"]
    assert failure_cause({**base, "success": True}, CFG, 0.0) == {"cause_kind": None, "cause": None}


def test_report_lists_each_failed_run_with_its_cause_and_replay(tmp_path):
    d = draw_run(0, 0, Ranges(), CFG)
    failed = {"index": 0, "draw": d.as_dict(), "success": False, "cause": "waypoint 2 of 4 not passed",
              "replay": "vhmpc sim " + " ".join(d.sim_argv(30.0))}  # fmt: skip
    campaign = {
        "command": "vhmpc montecarlo --runs 1",
        "seed": 0,
        "loadavg_start": [1.0, 1.0, 1.0],
        "wall_time_s": 1.0,
        "ranges": dataclasses.asdict(Ranges()),
        "summary": {
            "runs": 1,
            "completed": 0,
            "completion_rate": 0.0,
            "by_bound": {},
            "by_profile": {},
            "by_components": {},
            "time_ratio": {"n": 0},
            "solve_ms": {"n": 0},
            "fallbacks_total": 0,
            "runs_with_fallbacks": 0,
        },  # fmt: skip
        "runs": [failed],
    }
    text = write_report(campaign, [], tmp_path).read_text()
    assert "0 of 1 runs completed" in text
    assert "waypoint 2 of 4 not passed" in text
    assert failed["replay"] in text


def test_small_campaign_end_to_end_and_its_replay_reproduces_a_run(tmp_path, capsys):
    out = tmp_path / "mc"
    argv = ["montecarlo", "--runs", "2", "--seed", "5", "--jobs", "2", "--box-m", "8,8,6",
            "--waypoints-min", "3", "--waypoints-max", "3", "--plan-nodes", "10",
            "--out", str(out)]  # fmt: skip
    code = main(argv)
    err = capsys.readouterr().err
    campaign = json.loads((out / "montecarlo.json").read_text())
    runs = campaign["runs"]
    assert code == (0 if all(r["success"] for r in runs) else 1)
    # Progress: every run, out of the total, with an ETA.
    assert "run 1/2" in err and "run 2/2" in err and "ETA" in err
    assert [r["index"] for r in runs] == [0, 1]
    s = campaign["summary"]
    assert s["runs"] == 2 and s["completed"] == sum(r["success"] for r in runs)
    for r in runs:
        assert len(r["draw"]["waypoints_m"]) == 3
        assert len(r["closest_approach_m"]) == 4
        assert r["optimal_time_s"] > 0 and r["max_time_s"] > r["optimal_time_s"]
        assert set(r["solve_ms"]) == {"median", "p95", "p99", "max"}
        if r["success"]:
            assert r["cause"] is None and r["time_ratio"] == pytest.approx(
                r["flight_time_s"] / r["optimal_time_s"]
            )
            assert max(r["closest_approach_m"]) <= RHO_M
        else:
            assert r["cause"]
    report = (out / "report.md").read_text()
    for fig in campaign["figures"]:
        assert (out / fig).stat().st_size > 1000
        assert f"({fig})" in report

    # The replay command flies the same flight (solves without a wall-time budget are deterministic).
    r = runs[0]
    replay = shlex.split(r["replay"])
    assert replay[:2] == ["vhmpc", "sim"]
    sim_out = tmp_path / "replay"
    code = main([*replay[1:], "--quiet", "--out", str(sim_out)])
    assert code == (0 if r["success"] else 1)
    sim = json.loads((sim_out / "sim.json").read_text())
    assert sim["success"] == r["success"]
    assert sim["flight_time_s"] == r["flight_time_s"]
    assert [w["min_distance_m"] for w in sim["waypoints"] + [sim["final"]]] == r["closest_approach_m"]
    assert sim["fallbacks"] == r["fallbacks"]
