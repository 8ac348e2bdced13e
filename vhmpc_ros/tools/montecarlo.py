"""A Monte-Carlo campaign of closed-loop flights: random missions, start states, model mismatch, w(t).

Each run draws, from one seeded generator per run (``numpy.random.default_rng([seed, index])``,
so run ``i`` is the same whatever the number of runs or processes):

- a mission: 3-8 interior waypoints uniform in a box (x, y in [-L/2, L/2], z in [0, H]),
  consecutive points (start included) at least ``2 rho`` apart, then a final rest point and yaw;
- an initial state: a position offset from the origin, a small velocity, attitude and body rates;
- model mismatch between planner and plant: mass and inertia scales, an unmodelled linear drag;
- a disturbance: bound W, profile and components from configured sets, and its seed.

Every draw is rounded to the digits it is printed with, so the ``vhmpc sim`` command of
:meth:`Draw.sim_argv` replays the run exactly (solves run with no wall-time budget, so the
flight does not depend on the machine's speed). Each run is flown by
:func:`vhmpc_ros.tools.simulation.run_closed_loop` and compared with the offline optimum of
the same mission from the same start (:func:`vhmpc_ros.core.planning.plan_mission`).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import math
import multiprocessing
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sim_plant.disturbances import PROFILES
from sim_plant.plant import Mismatch
from vhmpc_ros.core.ocp import SolveStatus
from vhmpc_ros.core.params import NX, Config, Mission
from vhmpc_ros.core.planning import check_mission, plan_mission
from vhmpc_ros.tools.simulation import SimResult, config_with_mismatch, disturbance_from_args, run_closed_loop

DISTURBED_PROFILES = tuple(p for p in PROFILES if p != "none")
POSITION_DIGITS = 2  # cm
ANGLE_DIGITS = 3  # mrad
SCALE_DIGITS = 4
MAX_PLACEMENT_TRIES = 10_000


@dataclasses.dataclass(frozen=True)
class Ranges:
    """What a campaign draws from (every default is the documented default campaign)."""

    box_m: tuple[float, float, float] = (20.0, 20.0, 20.0)  # L_x, L_y (centred on 0), H (z from 0)
    waypoints_min: int = 3
    waypoints_max: int = 8
    min_spacing_m: float | None = None  # consecutive points; None: 2 rho of the config
    position_offset_m: float = 0.5  # |dx|, |dy|, |dz| of the start <= this
    velocity_mps: float = 0.5  # |v_i| <= this
    attitude_rad: float = 0.1  # |phi|, |theta|, |psi| <= this
    rate_radps: float = 0.2  # |p|, |q|, |r| <= this
    mass_error: float = 0.10  # true mass = (1 + e) m, |e| <= this
    inertia_error: float = 0.15  # true inertias = (1 + e) I, |e| <= this
    linear_drag_max_n_per_mps: float = 0.1  # unmodelled F_D = -c v, c uniform in [0, this]
    bounds: tuple[float, ...] = (0.0, 1.0, 2.0)  # W
    profiles: tuple[str, ...] = DISTURBED_PROFILES
    components: tuple[str, ...] = ("all", "translational")

    def __post_init__(self) -> None:
        if len(self.box_m) != 3 or not all(math.isfinite(v) and v > 0 for v in self.box_m):
            raise ValueError(f"box must be three sizes > 0 [m], got {self.box_m!r}")
        if not 1 <= self.waypoints_min <= self.waypoints_max <= 40:
            raise ValueError(
                f"waypoint counts must satisfy 1 <= min <= max <= 40, got {self.waypoints_min}, "
                f"{self.waypoints_max}"
            )
        for name in ("position_offset_m", "velocity_mps", "attitude_rad", "rate_radps",
                     "linear_drag_max_n_per_mps"):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not 0 <= self.attitude_rad < 1.0:
            raise ValueError(f"attitude_rad must be in [0, 1) rad, got {self.attitude_rad!r}")
        for name in ("mass_error", "inertia_error"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value < 0.9):
                raise ValueError(f"{name} must be in [0, 0.9), got {value!r}")
        spacing = self.min_spacing_m
        if spacing is not None and not (math.isfinite(spacing) and spacing > 0):
            raise ValueError(f"min_spacing_m must be > 0, got {self.min_spacing_m!r}")
        if not self.bounds or not all(math.isfinite(w) and w >= 0 for w in self.bounds):
            raise ValueError(f"bounds W must be finite numbers >= 0, got {self.bounds!r}")
        if not self.profiles or not set(self.profiles) <= set(DISTURBED_PROFILES):
            raise ValueError(f"profiles must be among {list(DISTURBED_PROFILES)}, got {list(self.profiles)}")
        if not self.components or not set(self.components) <= {"all", "translational"}:
            raise ValueError(f"components must be among all, translational, got {list(self.components)}")

    def spacing_m(self, cfg: Config) -> float:
        """Return the least distance between consecutive mission points [m]."""
        return 2.0 * cfg.mpc.waypoint_tolerance_m if self.min_spacing_m is None else self.min_spacing_m


@dataclasses.dataclass(frozen=True)
class Draw:
    """Everything one run drew; :meth:`sim_argv` is the ``vhmpc sim`` command that flies it."""

    index: int
    waypoints_m: tuple[tuple[float, float, float], ...]
    final_m: tuple[float, float, float]
    final_yaw_rad: float
    initial_state: tuple[float, ...]  # (12,)
    mass_scale: float
    inertia_scale: float
    linear_drag_n_per_mps: float
    bound: float
    profile: str
    components: str
    disturbance_seed: int

    def mission(self) -> Mission:
        """Return the drawn mission."""
        return Mission(np.array(self.waypoints_m, float), np.array(self.final_m, float), self.final_yaw_rad)

    def x0(self) -> np.ndarray:
        """Return the drawn initial state (12,)."""
        return np.array(self.initial_state, float)

    def mismatch(self) -> Mismatch:
        """Return the plant's mismatch."""
        return Mismatch(self.mass_scale, self.inertia_scale, self.linear_drag_n_per_mps)

    def as_dict(self) -> dict[str, Any]:
        """Return the JSON form."""
        d = dataclasses.asdict(self)
        d["waypoints_m"] = [list(p) for p in self.waypoints_m]
        d["final_m"] = list(self.final_m)
        d["initial_state"] = list(self.initial_state)
        return d

    def sim_argv(self, max_time_s: float) -> list[str]:
        """Return the ``vhmpc sim`` arguments that fly this run (no solve budget)."""

        def nums(values: Any) -> str:
            return ",".join(_num(v) for v in values)

        return [
            f"--waypoints={';'.join(nums(p) for p in self.waypoints_m)}",
            f"--final={nums(self.final_m)}",
            f"--final-yaw-rad={_num(self.final_yaw_rad)}",
            f"--initial-state={nums(self.initial_state)}",
            f"--mass-scale={_num(self.mass_scale)}",
            f"--inertia-scale={_num(self.inertia_scale)}",
            f"--linear-drag={_num(self.linear_drag_n_per_mps)}",
            f"--disturbance={_num(self.bound)}",
            f"--profile={self.profile}",
            f"--components={self.components}",
            f"--seed={self.disturbance_seed}",
            "--budget-s=0",
            f"--max-time-s={_num(max_time_s)}",
        ]


def _num(value: float) -> str:
    """Return the shortest text that reads back as the same float."""
    text = repr(float(value))
    return text[:-2] if text.endswith(".0") else text


def draw_run(seed: int, index: int, ranges: Ranges, cfg: Config) -> Draw:
    """Draw run ``index`` of the campaign with seed ``seed`` (independent of every other run).

    Raises
    ------
    ValueError
        When the box is too small to place the points ``ranges.spacing_m`` apart.
    """
    rng = np.random.default_rng([int(seed), int(index)])
    lx, ly, h = ranges.box_m
    lo = np.array([-lx / 2, -ly / 2, 0.0])
    hi = np.array([lx / 2, ly / 2, h])
    spacing = ranges.spacing_m(cfg)

    x0 = np.zeros(NX)
    x0[0:3] = _uniform(rng, ranges.position_offset_m, 3, POSITION_DIGITS)
    x0[3:6] = _uniform(rng, ranges.velocity_mps, 3, POSITION_DIGITS)
    x0[6:9] = _uniform(rng, ranges.attitude_rad, 3, ANGLE_DIGITS)
    x0[9:12] = _uniform(rng, ranges.rate_radps, 3, ANGLE_DIGITS)

    n = int(rng.integers(ranges.waypoints_min, ranges.waypoints_max + 1))
    points = [x0[0:3]]
    for _ in range(n + 1):  # the waypoints, then the final point
        for _try in range(MAX_PLACEMENT_TRIES):
            p = np.round(rng.uniform(lo, hi), POSITION_DIGITS)
            if np.linalg.norm(p - points[-1]) >= spacing:
                break
        else:
            raise ValueError(f"cannot place points {spacing} m apart in a box of {ranges.box_m} m")
        points.append(p)
    final_yaw = round(float(rng.uniform(-math.pi, math.pi)), ANGLE_DIGITS)

    mass_scale = round(1.0 + float(rng.uniform(-ranges.mass_error, ranges.mass_error)), SCALE_DIGITS)
    inertia_scale = round(1.0 + float(rng.uniform(-ranges.inertia_error, ranges.inertia_error)), SCALE_DIGITS)
    drag = round(float(rng.uniform(0.0, ranges.linear_drag_max_n_per_mps)), SCALE_DIGITS)

    bound = float(ranges.bounds[int(rng.integers(len(ranges.bounds)))])
    profile = str(ranges.profiles[int(rng.integers(len(ranges.profiles)))])
    components = str(ranges.components[int(rng.integers(len(ranges.components)))])
    disturbance_seed = int(rng.integers(0, 2**31 - 1))
    return Draw(
        index=int(index),
        waypoints_m=tuple(tuple(float(v) for v in p) for p in points[1:-1]),
        final_m=tuple(float(v) for v in points[-1]),
        final_yaw_rad=final_yaw,
        initial_state=tuple(float(v) for v in x0),
        mass_scale=mass_scale,
        inertia_scale=inertia_scale,
        linear_drag_n_per_mps=drag,
        bound=bound,
        profile=profile,
        components=components,
        disturbance_seed=disturbance_seed,
    )


def _uniform(rng: np.random.Generator, half_width: float, size: int, digits: int) -> np.ndarray:
    return np.round(rng.uniform(-half_width, half_width, size), digits)


def time_limit_s(optimal_time_s: float | None, n_targets: int) -> float:
    """Return the simulated time a run may take: 3 T* + 10 s (T* unknown: 10 s per target + 10 s)."""
    if optimal_time_s is None or not math.isfinite(optimal_time_s):
        return 10.0 * n_targets + 10.0
    return round(3.0 * optimal_time_s + 10.0, 1)


def run_campaign_member(cfg: Config, draw: Draw, plan_nodes: int = 20) -> dict[str, Any]:
    """Fly one drawn run and return its montecarlo.json record (never raises on a failed flight).

    ``cfg`` is the planner's configuration (its plant section's mismatch is replaced by the
    draw's); the offline optimum is planned with the nominal model from the drawn start.
    """
    mission, x0 = draw.mission(), draw.x0()
    check_mission(mission, x0[0:3])
    plan = plan_mission(cfg, mission, nodes=plan_nodes, initial_state=x0)
    optimal_s = plan.total_time_s if plan.status is SolveStatus.OPTIMAL else None
    max_time_s = time_limit_s(optimal_s, mission.targets().shape[0])
    record: dict[str, Any] = {
        "index": draw.index,
        "draw": draw.as_dict(),
        "optimal_time_s": optimal_s,
        "optimal_status": plan.status.value,
        "max_time_s": max_time_s,
        "replay": "vhmpc sim " + " ".join(draw.sim_argv(max_time_s)),
    }
    try:
        disturbance = disturbance_from_args(
            cfg, draw.bound, draw.profile, draw.components, draw.disturbance_seed
        )
        run_cfg = config_with_mismatch(cfg, draw.mismatch())
        result = run_closed_loop(run_cfg, mission, disturbance, max_time_s=max_time_s, x0=x0)
    except Exception as exc:  # a diverged plant or a solver crash is this run's outcome
        record.update(
            success=False,
            cause_kind="exception",
            cause=f"{type(exc).__name__}: {' '.join(str(exc).split())}",
            traceback=traceback.format_exc(limit=4),
        )
        return record
    # w on the position rows moves the vehicle at that speed whatever its velocity: holding a
    # point then takes a velocity of that size, which no capture below capture_speed_mps allows.
    w_end = np.asarray(disturbance(float(result.times_s[-1]), result.states[-1]), dtype=float)
    record.update(_flight_record(result, cfg, optimal_s, float(np.linalg.norm(w_end[0:3]))))
    return record


def _flight_record(
    result: SimResult, cfg: Config, optimal_s: float | None, position_drift_mps: float = 0.0
) -> dict[str, Any]:
    summary = result.summary()
    targets = summary["waypoints"] + [summary["final"]]
    flight_s = float(summary["flight_time_s"])
    tilt = np.max(np.abs(result.states[:, 6:8])) if result.states.size else 0.0
    record: dict[str, Any] = {
        "success": summary["success"],
        "flight_time_s": flight_s,
        "time_ratio": flight_s / optimal_s if summary["success"] and optimal_s else None,
        "closest_approach_m": [t["min_distance_m"] for t in targets],
        "passed": [t["passed"] for t in targets],
        "final_error_m": summary["final_error_m"],
        "final_speed_mps": summary["final_speed_mps"],
        "max_tilt_rad": float(tilt),
        "solves": summary["cycles"],
        "solve_ms": summary["solve_ms"],
        "warm_solve_ms": summary["warm_solve_ms"],
        "cold_solve_ms": summary["cold_solve_ms"],
        "iterations_median": summary["iterations_median"],
        "fallbacks": summary["fallbacks"],
        "solver_failures": summary["solver_failures"],
        "solver_failure_statuses": summary["solver_failure_statuses"],
        "max_disturbance_norm": summary["max_disturbance_norm"],
        "final_position_drift_mps": position_drift_mps,
        "wall_time_s": summary["wall_time_s"],
        "solve_times_ms": [round(float(v), 3) for v in result.solve_times_ms()],
    }
    record.update(failure_cause(summary, cfg, float(tilt), position_drift_mps))
    return record


def failure_cause(
    summary: dict[str, Any], cfg: Config, max_tilt_rad: float, position_drift_mps: float = 0.0
) -> dict[str, Any]:
    """Return {cause_kind, cause} of a flight (both None when it succeeded).

    The kinds: ``stalled`` (the time limit came with an interior waypoint not yet passed),
    ``not_captured`` (every waypoint passed, the final rest state not held), each with what
    was seen: the closest approach, the fallbacks and their solver statuses, a tilt at the limit,
    and, when the disturbance on the position rows at the end (``position_drift_mps``, the
    speed it moves the vehicle at) exceeds the capture speed, that rest was not attainable.
    """
    if summary["success"]:
        return {"cause_kind": None, "cause": None}
    rho = cfg.mpc.waypoint_tolerance_m
    notes = []
    if summary["fallbacks"]:
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(summary["solver_failure_statuses"].items()))
        notes.append(f"{summary['fallbacks']} fallbacks in {summary['cycles_total']} cycles ({statuses})")
    if max_tilt_rad >= 0.95 * cfg.limits.tilt_max_rad:
        notes.append(f"tilt reached {max_tilt_rad:.2f} rad (limit {cfg.limits.tilt_max_rad} rad)")
    tail = ("; " + "; ".join(notes)) if notes else ""
    missed = [k for k, w in enumerate(summary["waypoints"]) if not w["passed"]]
    t_end = summary["flight_time_s"]
    if missed:
        k = missed[0]
        d = summary["waypoints"][k]["min_distance_m"]
        return {
            "cause_kind": "stalled",
            "cause": f"waypoint {k + 1} of {len(summary['waypoints'])} not passed by {t_end:.1f} s: "
            f"closest approach {d:.2f} m > rho {rho} m{tail}",
        }
    capture_mps = cfg.mpc.capture_speed_mps
    if position_drift_mps > capture_mps:
        tail += (
            f"; rest not attainable: w moves the position at {position_drift_mps:.2f} m/s, so holding "
            f"the point takes a velocity of that size, above the capture speed {capture_mps} m/s"
        )
    return {
        "cause_kind": "not_captured",
        "cause": f"final rest state not captured by {t_end:.1f} s: position error "
        f"{summary['final_error_m']:.2f} m, speed {summary['final_speed_mps']:.2f} m/s "
        f"(capture within rho {rho} m below {capture_mps} m/s){tail}",
    }


# ---- the campaign


def _member(args: tuple[Config, Draw, int]) -> dict[str, Any]:
    return run_campaign_member(*args)


def run_campaign(
    cfg: Config,
    ranges: Ranges,
    runs: int,
    seed: int,
    jobs: int = 2,
    plan_nodes: int = 20,
    on_done: Callable[[dict[str, Any], int], None] | None = None,
) -> list[dict[str, Any]]:
    """Draw and fly ``runs`` runs, ``jobs`` processes at a time; return the records in run order.

    ``on_done(record, finished)`` is called as each run finishes (in finishing order).
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    draws = [draw_run(seed, i, ranges, cfg) for i in range(runs)]
    tasks = [(cfg, d, plan_nodes) for d in draws]
    records: list[dict[str, Any]] = []
    if jobs <= 1:
        for task in tasks:
            records.append(_member(task))
            if on_done is not None:
                on_done(records[-1], len(records))
    else:
        # Spawned workers: no CasADi state is shared with a forked parent.
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
            futures = [pool.submit(_member, task) for task in tasks]
            for future in concurrent.futures.as_completed(futures):
                records.append(future.result())
                if on_done is not None:
                    on_done(records[-1], len(records))
    return sorted(records, key=lambda r: r["index"])


def campaign_summary(records: list[dict[str, Any]], ranges: Ranges) -> dict[str, Any]:
    """Return the aggregate numbers of a campaign (completion overall, per W, per profile, ...)."""
    ok = [r for r in records if r["success"]]
    ratios = np.array([r["time_ratio"] for r in ok if r.get("time_ratio") is not None])
    solve_ms = np.concatenate([np.asarray(r.get("solve_times_ms", []), float) for r in records] or [[]])

    def rate(group: list[dict[str, Any]]) -> dict[str, Any]:
        n_ok = sum(1 for r in group if r["success"])
        return {"runs": len(group), "completed": n_ok, "rate": n_ok / len(group) if group else None}

    def by(key: Callable[[dict[str, Any]], Any], values: Any, only_disturbed: bool = False) -> dict[str, Any]:
        group = [r for r in records if r["draw"]["bound"] > 0 or not only_disturbed]
        return {str(v): rate([r for r in group if key(r) == v]) for v in values}

    return {
        "runs": len(records),
        "completed": len(ok),
        "completion_rate": len(ok) / len(records),
        "by_bound": by(lambda r: r["draw"]["bound"], ranges.bounds),
        # The profile and components of a W = 0 run change nothing: counted over W > 0 only.
        "by_profile": by(lambda r: r["draw"]["profile"], ranges.profiles, only_disturbed=True),
        "by_components": by(lambda r: r["draw"]["components"], ranges.components, only_disturbed=True),
        "failure_kinds": dict(collections.Counter(r["cause_kind"] for r in records if not r["success"])),
        "time_ratio": _stats(ratios),
        "solve_ms": _stats(solve_ms),
        "fallbacks_total": int(sum(r.get("fallbacks", 0) for r in records)),
        "runs_with_fallbacks": int(sum(1 for r in records if r.get("fallbacks", 0))),
    }


def _stats(values: np.ndarray) -> dict[str, float | None]:
    if values.size == 0:
        return {"n": 0, "median": None, "p05": None, "p95": None, "max": None, "min": None}
    return {
        "n": int(values.size),
        "min": float(np.min(values)),
        "p05": float(np.percentile(values, 5)),
        "median": float(np.median(values)),
        "p95": float(np.percentile(values, 95)),
        "max": float(np.max(values)),
    }


# ---- report.md and its figures


def write_figures(records: list[dict[str, Any]], ranges: Ranges, out: Path) -> list[Path]:
    """Write the campaign's four figures into ``out``; return their paths."""
    from vhmpc_ros.tools.plotting import new_figure, save_figure

    paths = []
    fig = new_figure(6.0, 4.0)
    ax = fig.add_subplot()
    labels, rates, counts = [], [], []
    for w in ranges.bounds:
        group = [r for r in records if r["draw"]["bound"] == w]
        labels.append(f"W = {w:g}")
        rates.append(100.0 * sum(r["success"] for r in group) / len(group) if group else 0.0)
        counts.append(len(group))
    bars = ax.bar(labels, rates, color="tab:blue")
    for bar, n in zip(bars, counts, strict=True):
        ax.annotate(f"n={n}", (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom")
    ax.set_ylim(0, 110)
    ax.set_ylabel("completed [%]")
    ax.set_title("completion vs disturbance bound W")
    paths.append(save_figure(fig, out / "completion_vs_w.png"))

    fig = new_figure(10.0, 3.6)
    panels = (
        ("mass_scale", "plant mass / planner mass", 1.0 - ranges.mass_error, 1.0 + ranges.mass_error),
        ("inertia_scale", "plant inertia / planner inertia", 1.0 - ranges.inertia_error,
         1.0 + ranges.inertia_error),
        ("linear_drag_n_per_mps", "unmodelled drag c [N s/m]", 0.0, ranges.linear_drag_max_n_per_mps),
    )  # fmt: skip
    for i, (key, label, lo, hi) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1)
        edges = np.linspace(lo, hi, 5) if hi > lo else np.array([lo - 0.5, lo + 0.5])
        values = np.array([r["draw"][key] for r in records])
        success = np.array([r["success"] for r in records])
        bins = np.clip(np.digitize(values, edges[1:-1]), 0, len(edges) - 2)
        centres = 0.5 * (edges[:-1] + edges[1:])
        rate = [
            100.0 * success[bins == b].mean() if np.any(bins == b) else np.nan for b in range(centres.size)
        ]
        ax.bar(centres, rate, width=0.9 * (edges[1] - edges[0]), color="tab:green")
        ax.set_ylim(0, 110)
        ax.set_xlabel(label)
        if i == 0:
            ax.set_ylabel("completed [%]")
    fig.suptitle("completion vs model mismatch")
    paths.append(save_figure(fig, out / "completion_vs_mismatch.png"))

    fig = new_figure(6.0, 4.0)
    ax = fig.add_subplot()
    ratios = [r["time_ratio"] for r in records if r.get("time_ratio") is not None]
    if ratios:
        ax.hist(ratios, bins=20, color="tab:orange")
    ax.set_xlabel("flight time / offline optimum")
    ax.set_ylabel("runs")
    ax.set_title("flight-time ratio (completed runs)")
    paths.append(save_figure(fig, out / "time_ratio.png"))

    fig = new_figure(6.0, 4.0)
    ax = fig.add_subplot()
    solve_ms = np.concatenate([np.asarray(r.get("solve_times_ms", []), float) for r in records] or [[]])
    if solve_ms.size:
        ax.hist(solve_ms, bins=np.logspace(np.log10(max(solve_ms.min(), 0.1)), np.log10(solve_ms.max()), 40))
        ax.set_xscale("log")
    ax.set_xlabel("solve wall time [ms] (no budget, loaded machine)")
    ax.set_ylabel("solves")
    ax.set_title("solve-time distribution, all runs")
    paths.append(save_figure(fig, out / "solve_times.png"))
    return paths


def write_report(campaign: dict[str, Any], figures: list[Path], out: Path) -> Path:
    """Write ``report.md``: the rates, the figures and every failed run with its replay command."""
    s = campaign["summary"]
    ranges = campaign["ranges"]
    lines = [
        "# Monte-Carlo campaign",
        "",
        f"Command: `{campaign['command']}`",
        "",
        f"**{s['completed']} of {s['runs']} runs completed ({100 * s['completion_rate']:.1f} %).** "
        f"Seed {campaign['seed']}; load average at start {campaign['loadavg_start']}, at the end "
        f"{campaign.get('loadavg_end')}, "
        f"wall time {campaign['wall_time_s']:.0f} s.",
        "",
        "Draws: " + ", ".join(f"{k} = {v}" for k, v in ranges.items()),
        "",
        "Profiles and components are counted over the runs with W > 0 (with W = 0 they change nothing).",
        "",
        "| group | runs | completed | rate |",
        "|---|---|---|---|",
    ]
    for title, key in (("W", "by_bound"), ("profile", "by_profile"), ("components", "by_components")):
        for value, g in s[key].items():
            rate = "-" if g["rate"] is None else f"{100 * g['rate']:.0f} %"
            lines.append(f"| {title} = {value} | {g['runs']} | {g['completed']} | {rate} |")
    tr, sm = s["time_ratio"], s["solve_ms"]
    lines += [""]
    if tr["n"]:
        lines.append(
            f"Flight time over the offline optimum of the same mission (completed runs): median "
            f"{tr['median']:.3f}, 5-95 % {tr['p05']:.3f}-{tr['p95']:.3f}, max {tr['max']:.3f}."
        )
    if sm["n"]:
        lines.append(
            f"Solve wall time over {sm['n']} solves: median {sm['median']:.1f} ms, p95 {sm['p95']:.1f} ms, "
            f"max {sm['max']:.1f} ms (no budget; the machine was shared, see the load average)."
        )
    lines += [
        f"Fallbacks: {s['fallbacks_total']} in all, in {s['runs_with_fallbacks']} runs.",
        "",
    ]
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    failed = [r for r in campaign["runs"] if not r["success"]]
    lines += ["", f"## Failed runs ({len(failed)})", ""]
    if failed:
        lines += [
            "| run | W, profile, components | mass, inertia, drag | waypoints | cause |",
            "|---|---|---|---|---|",
        ]
        for r in failed:
            d = r["draw"]
            lines.append(
                f"| {r['index']} | {d['bound']:g}, {d['profile']}, {d['components']} | {d['mass_scale']}, "
                f"{d['inertia_scale']}, {d['linear_drag_n_per_mps']} | {len(d['waypoints_m'])} "
                f"| {r['cause']} |"
            )
        lines += ["", "Replay each with:", ""]
        for r in failed:
            lines += [f"- run {r['index']}:", "", "  ```", f"  {r['replay']}", "  ```"]
    else:
        lines.append("None.")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
