"""The comparative experiments of thesis Section 4.3 with our model, and their report.

- Case A (Fig. 4.2-4.3): the fixed-horizon MPC (one phase of T_p ending at the
  active target at rest) against the VH-MPC on the config's mission; position
  error to the first waypoint against time.
- Case B (Fig. 4.4-4.5, Theorem 1): the VH-MPC flies to the first waypoint, by
  default the thesis' target (passed through within rho on the way to the second,
  ``target="pass-through"``; ``"rest"``: the first segment rest-to-rest), under bounded
  disturbances ||w(t)|| <= W for a sweep of W around the computed W_max, K seeds
  each, in several variants: the ``random`` profile, the ``adversarial`` one (the whole
  budget on the acceleration, against the motion toward the target: the worst case
  of Lemma 2's bound) and either of them ``-open-loop`` (the plan's input without the
  tracking feedback, as Lemma 2 assumes). Completion rate and infeasibility rate (a
  run with any solver failure) against W per variant; the thesis' pair W = 3.5 and 6
  against its bound 4.5 is scaled to ours as (3.5 / 4.5) W_max and (6 / 4.5) W_max.
- Case C (Fig. 4.6-4.7, Theorem 2): the same target for a sweep of gamma around
  gamma_max under a fixed W: completion, and whether J* decreases cycle to cycle.

Runs go to a process pool (``max_workers=2``): each worker builds its own
controller and plant; every disturbance is seeded and the solver runs without a
wall-time budget, so the outcome of a run does not depend on the machine's load.
A run whose vehicle diverges (farther than ``DIVERGED_FACTOR`` times its start
distance from the target, plus 5 m) is stopped and counted as not completed.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_plant.disturbances import disturbance_from_settings
from sim_plant.plant import plant_from_config
from vhmpc_ros.core.json_values import finite_or_none, json_safe
from vhmpc_ros.core.params import NX, Config, Mission
from vhmpc_ros.tools import theory
from vhmpc_ros.tools.plotting import new_figure, save_figure

THESIS_W_BOUND = 4.5  # the thesis' W_max (Case B)
THESIS_W_PAIR = (3.5, 6.0)  # feasible / infeasible disturbances of Fig. 4.5 / 4.4
THESIS_GAMMA = 1e-4
DIVERGED_FACTOR = 2.0
DEFAULT_SEEDS = 3
DEFAULT_W_LEVELS = "0.5x,3.5/4.5x,1x,6/4.5x,2x,0.01,0.1,1,3,6,10,15,20"
DEFAULT_GAMMA_LEVELS = "1e-4,1e-3,0.01x,0.1x,1x,10x,1000x"
DEFAULT_CASE_C_W = "3.5/4.5x,3"
SOLVER_PROFILES = ("reference", "fast")
TARGETS = ("pass-through", "rest")
DEFAULT_CASE_B_VARIANTS = "random,adversarial,adversarial-open-loop"
OPEN_LOOP_SUFFIX = "-open-loop"
SEEDED_PROFILES = ("random", "constant", "sinusoid", "gust")  # the others draw nothing: one seed suffices


class _Diverged(Exception):
    """Raised from the cycle callback to stop a run that has flown away."""


class _Reached(Exception):
    """Raised from the cycle callback when a pass-through run has passed its target."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """A Case B variant: a disturbance profile, with or without the tracking feedback."""

    name: str
    profile: str
    feedback: bool


def parse_variants(text: str) -> list[Variant]:
    """Parse "random,adversarial,adversarial-open-loop" (profile names, "-open-loop" without feedback).

    Raises
    ------
    ValueError
        On an empty list or an unknown profile.
    """
    from sim_plant.disturbances import PROFILES

    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise ValueError("no Case B variant given")
    out = []
    for item in items:
        open_loop = item.endswith(OPEN_LOOP_SUFFIX)
        profile = item[: -len(OPEN_LOOP_SUFFIX)] if open_loop else item
        if profile not in PROFILES or profile == "none":
            raise ValueError(f"Case B variant {item!r}: profile must be one of {', '.join(PROFILES[1:])}")
        out.append(Variant(item, profile, not open_loop))
    return out


@dataclasses.dataclass(frozen=True)
class Level:
    """A sweep level: an absolute value, or a multiple of a computed bound ("2x")."""

    text: str
    value: float | None = None
    scale: float | None = None

    def resolve(self, reference: float) -> float:
        """Return the level's value given the bound it may be a multiple of."""
        return float(self.value) if self.value is not None else float(self.scale) * reference


def parse_levels(text: str, what: str = "level") -> list[Level]:
    """Parse "0.5x,3.5/4.5x,3" (multiples of the bound with an x, else absolute; a/b allowed).

    Raises
    ------
    ValueError
        On an empty list, a malformed, negative or non-finite entry.
    """
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise ValueError(f"no {what} given")
    out = []
    for item in items:
        scaled = item.lower().endswith("x")
        body = item[:-1] if scaled else item
        try:
            num, _, den = body.partition("/")
            number = float(num) / float(den) if den else float(num)
        except (ValueError, ZeroDivisionError):
            raise ValueError(f"{what} {item!r} is not a number or a multiple like 2x") from None
        if not math.isfinite(number) or number < 0:
            raise ValueError(f"{what} {item!r} must be finite and >= 0")
        out.append(Level(item, None, number) if scaled else Level(item, number, None))
    return out


@dataclasses.dataclass(frozen=True)
class ExperimentSettings:
    """What ``run_experiments`` sweeps and how long each run may fly."""

    seeds: int = DEFAULT_SEEDS
    w_levels: str = DEFAULT_W_LEVELS  # Case B
    gamma_levels: str = DEFAULT_GAMMA_LEVELS  # Case C
    case_c_w: str = DEFAULT_CASE_C_W  # disturbance levels of Case C
    profile: str = "random"  # disturbance profile of Case C
    case_b_variants: str = DEFAULT_CASE_B_VARIANTS  # Case B: profiles, "-open-loop" without feedback
    target: str = "pass-through"  # Cases B and C: the thesis' pass-through target, or "rest"
    components: str = "all"  # all 12 state derivatives, as the thesis' w in R^n
    max_time_s: float = 8.0  # simulated time of a Case B / C run
    case_a_max_time_s: float = 12.0
    workers: int = 2
    cases: str = "ABC"
    # reference: every cycle solved to convergence (tol 1e-8), so a failure is the OCP's,
    # not an iteration cap's; fast: the controller as shipped (FAST_PROFILE).
    solver_profile: str = "reference"

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ValueError("seeds must be >= 1")
        if not (self.max_time_s > 0 and self.case_a_max_time_s > 0):
            raise ValueError("max times must be > 0")
        if self.workers < 1:
            raise ValueError("workers must be >= 1")
        if self.solver_profile not in SOLVER_PROFILES:
            raise ValueError(f"solver_profile must be one of {SOLVER_PROFILES}, got {self.solver_profile!r}")
        if not self.cases or set(self.cases.upper()) - set("ABC"):
            raise ValueError(f"cases must be letters of ABC, got {self.cases!r}")
        for text, what in ((self.w_levels, "W"), (self.gamma_levels, "gamma"), (self.case_c_w, "W")):
            parse_levels(text, what)
        parse_variants(self.case_b_variants)
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of a case."""

    case: str
    label: str
    horizon_mode: str  # variable | fixed
    mission: Mission
    w: float
    gamma: float
    seed: int
    profile: str
    components: str
    max_time_s: float
    solver_profile: str = "reference"
    feedback: bool = True  # the controller's tracking feedback (False: the plan's input open loop)
    variant: str = ""  # Case B variant name
    pass_through: bool = False  # done when the first target is passed (the thesis' Case B target)


def first_segment_mission(cfg: Config) -> Mission:
    """Return the first segment as a mission: a single rest point at the first waypoint."""
    return theory.first_segment_scenario(cfg).mission


def case_mission(cfg: Config, target: str) -> Mission:
    """Return the mission of Cases B and C: pass-through (the thesis') or rest at the first waypoint."""
    if target == "pass-through":
        return theory.pass_through_scenario(cfg).mission
    return first_segment_mission(cfg)


def case_scenario(cfg: Config, target: str) -> theory.Scenario:
    """Return the bounds scenario matching ``case_mission``."""
    if target == "pass-through":
        return theory.pass_through_scenario(cfg)
    return theory.first_segment_scenario(cfg)


# ---- one run (in a worker process)


def run_spec(cfg: Config, spec: RunSpec) -> dict[str, Any]:
    """Fly one run and return its outcome as JSON-ready data (the worker function)."""
    from vhmpc_ros.core.controller import FAST_PROFILE, REFERENCE_PROFILE, CommandSource, VhMpc
    from vhmpc_ros.tools.simulation import run_closed_loop

    mpc = dataclasses.replace(
        cfg.mpc,
        horizon_mode=spec.horizon_mode,
        gamma=spec.gamma,
        solve_budget_s=0.0,
        tracking_feedback=spec.feedback and cfg.mpc.tracking_feedback,
    )
    run_cfg = dataclasses.replace(cfg, mpc=mpc)
    settings = dataclasses.replace(
        cfg.plant.disturbance, profile=spec.profile, bound=spec.w, components=spec.components, seed=spec.seed
    )
    disturbance = disturbance_from_settings(settings)
    plant = plant_from_config(run_cfg, x0=np.zeros(NX), disturbance=disturbance)
    first = spec.mission.targets()[0]
    start_distance = float(np.linalg.norm(first - plant.state[0:3]))
    final = spec.mission.final_position_m
    limit = DIVERGED_FACTOR * float(np.linalg.norm(final - plant.state[0:3])) + 5.0
    times, errors, costs = [0.0], [start_distance], []
    reports: list[Any] = []
    failure_distances: list[float] = []
    state: dict[str, Any] = {"distance": float(np.linalg.norm(final - plant.state[0:3]))}

    def on_cycle(t: float, ctrl: Any, report: Any) -> None:
        state["ctrl"] = ctrl
        reports.append(report)
        if report.fallback and report.status is not None:  # distance when the cycle began
            failure_distances.append(state["distance"])
        state["distance"] = float(np.linalg.norm(plant.state[0:3] - final))
        times.append(float(t))
        errors.append(float(np.linalg.norm(plant.state[0:3] - first)))
        if report.status is not None:
            solved = report.source is CommandSource.SOLVED and not report.fallback
            costs.append((report.time_s, report.active_waypoint, report.cost if solved else None))
        if np.linalg.norm(plant.state[0:3] - final) > limit:
            raise _Diverged(f"diverged at t = {t:.2f} s")
        if spec.pass_through and ctrl.records and ctrl.records[0].passed:
            raise _Reached()

    start = time.perf_counter()
    stopped = None
    try:
        profile = REFERENCE_PROFILE if spec.solver_profile == "reference" else FAST_PROFILE
        ctrl = VhMpc(run_cfg, profile=profile)
        run_closed_loop(
            run_cfg, spec.mission, max_time_s=spec.max_time_s, progress=on_cycle, controller=ctrl, plant=plant
        )
    except _Diverged as exc:
        stopped = str(exc)
    except _Reached:
        pass
    ctrl = state.get("ctrl")
    records = ctrl.records if ctrl is not None else []
    captured = bool(ctrl is not None and ctrl.done)
    if spec.pass_through:
        success = bool(records and records[0].passed) and stopped is None
    else:
        success = captured and all(r.passed for r in records[:-1]) and stopped is None
    infeasible = sum(1 for r in reports if r.status is not None and r.status.value == "infeasible")
    first_rec = records[0] if records else None
    decrease = cost_decrease(costs)
    return {
        "case": spec.case,
        "label": spec.label,
        "variant": spec.variant,
        "feedback": spec.feedback,
        "pass_through": spec.pass_through,
        "horizon_mode": spec.horizon_mode,
        "w": spec.w,
        "gamma": spec.gamma,
        "seed": spec.seed,
        "profile": spec.profile,
        "components": spec.components,
        "solver_profile": spec.solver_profile,
        "success": bool(success),
        "first_target_reached": bool(first_rec is not None and first_rec.passed),
        "first_target_time_s": None if first_rec is None or first_rec.time_s is None else first_rec.time_s,
        "first_target_min_distance_m": finite_or_none(first_rec.min_distance_m if first_rec else None),
        "flight_time_s": (
            first_rec.time_s
            if spec.pass_through and first_rec is not None and first_rec.passed
            else ctrl.capture_time_s
            if captured
            else float(times[-1])
        ),
        "cycles": len(reports),
        "solver_failures": int(ctrl.solver_failures) if ctrl is not None else 0,
        "infeasible_reports": int(infeasible),
        "failure_distances_m": failure_distances,
        "solver_failures_away_from_target": sum(
            d > 2 * cfg.mpc.waypoint_tolerance_m for d in failure_distances
        ),
        "fallbacks": int(ctrl.fallbacks) if ctrl is not None else 0,
        "max_disturbance_norm": float(plant.max_disturbance_norm),
        "final_error_m": float(np.linalg.norm(plant.state[0:3] - final)),
        "stopped": stopped,
        "cost_history": [c[2] for c in costs],
        "cost_decrease": decrease,
        "error_times_s": times,
        "error_to_first_target_m": errors,
        "wall_time_s": time.perf_counter() - start,
    }


def cost_decrease(costs: Sequence[tuple[float, int, float | None]]) -> dict[str, Any]:
    """Return how often J* fell between consecutive solved cycles toward the same target.

    Parameters
    ----------
    costs : (time, active target, J* or None for a cycle without a usable solve).

    Returns
    -------
    dict
        ``pairs`` compared, ``fraction`` that decreased, ``monotone`` (all did) and
        ``max_increase`` (the largest rise of J*, 0 when none).
    """
    pairs, down, rise = 0, 0, 0.0
    for (_, a0, j0), (_, a1, j1) in zip(costs[:-1], costs[1:]):
        if j0 is None or j1 is None or a0 != a1:
            continue
        pairs += 1
        down += int(j1 < j0)
        rise = max(rise, j1 - j0)
    return {
        "pairs": pairs,
        "fraction": down / pairs if pairs else None,
        "monotone": bool(pairs and down == pairs),
        "max_increase": rise,
    }


# ---- running many


def run_all(
    cfg: Config,
    specs: Sequence[RunSpec],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the specs on a pool of ``workers`` processes; outcomes in the order of the specs."""
    outcomes: list[dict[str, Any] | None] = [None] * len(specs)
    if workers == 1:
        for i, spec in enumerate(specs):
            outcomes[i] = run_spec(cfg, spec)
            if progress is not None:
                progress(i + 1, len(specs))
        return [o for o in outcomes if o is not None]
    # fork: the children inherit the loaded modules (no re-import, no interpreter re-exec).
    context = multiprocessing.get_context("fork")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_spec, cfg, spec): i for i, spec in enumerate(specs)}
        for done, fut in enumerate(concurrent.futures.as_completed(futures), start=1):
            outcomes[futures[fut]] = fut.result()
            if progress is not None:
                progress(done, len(specs))
    return [o for o in outcomes if o is not None]


def case_a_specs(cfg: Config, st: ExperimentSettings) -> list[RunSpec]:
    """Return the fixed- and variable-horizon runs of Case A (no disturbance, the config's mission)."""
    return [
        RunSpec("A", mode, mode, cfg.mission, 0.0, cfg.mpc.gamma, 0, "none", "all", st.case_a_max_time_s,
                st.solver_profile)
        for mode in ("fixed", "variable")
    ]  # fmt: skip


def case_b_specs(cfg: Config, w_values: Sequence[float], st: ExperimentSettings) -> list[RunSpec]:
    """Return the Case B runs: every variant, W level and seed (one seed for unseeded profiles)."""
    mission = case_mission(cfg, st.target)
    passing = st.target == "pass-through"
    return [
        RunSpec("B", f"{v.name} W={w:.4g}", "variable", mission, w, cfg.mpc.gamma, seed, v.profile,
                st.components, st.max_time_s, st.solver_profile, v.feedback, v.name, passing)
        for v in parse_variants(st.case_b_variants)
        for w in w_values
        for seed in range(st.seeds if v.profile in SEEDED_PROFILES else 1)
    ]  # fmt: skip


def case_c_specs(
    cfg: Config, gamma_values: Sequence[float], w_values: Sequence[float], st: ExperimentSettings
) -> list[RunSpec]:
    """Return the Case C runs: every gamma level at every Case C disturbance, times every seed."""
    mission = case_mission(cfg, st.target)
    return [
        RunSpec("C", f"gamma={g:.4g} W={w:.4g}", "variable", mission, w, g, seed, st.profile, st.components,
                st.max_time_s, st.solver_profile, True, st.profile, st.target == "pass-through")
        for w in w_values
        for g in gamma_values
        for seed in range(st.seeds)
    ]  # fmt: skip


def summarize(outcomes: Sequence[dict[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    """Group runs by the given keys and return completion / infeasibility rates per group."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for o in outcomes:
        groups.setdefault(tuple(o[k] for k in keys), []).append(o)
    rows = []
    for key, runs in sorted(groups.items()):
        fractions = [
            r["cost_decrease"]["fraction"] for r in runs if r["cost_decrease"]["fraction"] is not None
        ]
        rows.append(
            {
                **dict(zip(keys, key)),
                "runs": len(runs),
                "completion_rate": float(np.mean([r["success"] for r in runs])),
                "infeasibility_rate": float(np.mean([r["solver_failures"] > 0 for r in runs])),
                "infeasible_report_rate": float(np.mean([r["infeasible_reports"] > 0 for r in runs])),
                "infeasibility_rate_away_from_target": float(
                    np.mean([r["solver_failures_away_from_target"] > 0 for r in runs])
                ),
                "solver_failures_mean": float(np.mean([r["solver_failures"] for r in runs])),
                "flight_time_mean_s": float(np.mean([r["flight_time_s"] for r in runs])),
                "j_decrease_fraction_mean": float(np.mean(fractions)) if fractions else None,
                "j_monotone_rate": float(np.mean([r["cost_decrease"]["monotone"] for r in runs])),
                "max_disturbance_norm": float(max(r["max_disturbance_norm"] for r in runs)),
            }
        )
    return rows


# ---- the whole study


@dataclasses.dataclass
class ExperimentsResult:
    """Bounds, every run and the per-level summaries (``experiments.json``)."""

    bounds: dict[str, Any]
    settings: ExperimentSettings
    case_a: list[dict[str, Any]]
    case_b: list[dict[str, Any]]
    case_c: list[dict[str, Any]]
    wall_time_s: float

    def bound(self, name: str) -> float:
        """Return a bounds.json value (NaN when missing)."""
        v = self.bounds.get(name, {}).get("value")
        return float("nan") if v is None else float(v)

    def to_json(self) -> dict[str, Any]:
        """Return the experiments.json document."""
        w_max, g_max = self.bound("w_max"), self.bound("gamma_max")
        b_rows = summarize(self.case_b, ["variant", "w"])
        w_dec = (self.bounds.get("w_max_decrease") or {}).get("value")
        for row in b_rows:
            row["w_over_w_max"] = row["w"] / w_max if w_max > 0 else None
            row["w_over_w_max_decrease"] = row["w"] / w_dec if w_dec else None
        variants = list(dict.fromkeys(r["variant"] for r in self.case_b))
        c_rows = summarize(self.case_c, ["w", "gamma"])
        for row in c_rows:
            row["gamma_over_gamma_max"] = row["gamma"] / g_max if g_max > 0 else None
        pair = [THESIS_W_PAIR[0] / THESIS_W_BOUND * w_max, THESIS_W_PAIR[1] / THESIS_W_BOUND * w_max]
        return json_safe(
            {
                "bounds": {name: self.bounds.get(name) for name in _CONTRACT},
                "bounds_extras": self.bounds.get("extras", {}),
                "settings": dataclasses.asdict(self.settings),
                "case_a": {"runs": self.case_a, "summary": _case_a_summary(self.case_a)},
                "case_b": {
                    "w_max": w_max,
                    "thesis_pair_scaled": pair,
                    "target": self.settings.target,
                    "variants": variants,
                    "levels": b_rows,
                    "observed": {
                        v: observed_thresholds([r for r in b_rows if r["variant"] == v], "w")
                        for v in variants
                    },  # fmt: skip
                    "runs": self.case_b,
                },
                "case_c": {
                    "gamma_max": g_max,
                    "w_max_decrease": (self.bounds.get("w_max_decrease") or {}).get("value"),
                    "levels": c_rows,
                    "runs": self.case_c,
                },
                "wall_time_s": self.wall_time_s,
            }
        )


_CONTRACT = ("L_f", "L_f_certified", "M", "M_certified", "L_H", "L_H_certified", "L_t", "L_J", "sup_u",
             "t_max_s", "w_max", "w_max_certified", "w_max_decrease", "gamma_max")  # fmt: skip


def _case_a_summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    return {
        r["horizon_mode"]: {
            "first_waypoint_reached": r["first_target_reached"],
            "first_waypoint_time_s": r["first_target_time_s"],
            "closest_approach_m": r["first_target_min_distance_m"],
            "mission_completed": r["success"],
        }
        for r in runs
    }


def observed_thresholds(rows: Sequence[dict[str, Any]], key: str) -> dict[str, Any]:
    """Return the largest level below which every run completed and the smallest with a failure."""
    ordered = sorted(rows, key=lambda r: r[key])
    first_fail = next((r[key] for r in ordered if r["completion_rate"] < 1.0), None)
    ok = [r[key] for r in ordered if first_fail is None or r[key] < first_fail]
    first_infeasible = next((r[key] for r in ordered if r["infeasibility_rate"] > 0), None)
    first_far = next((r[key] for r in ordered if r.get("infeasibility_rate_away_from_target", 0) > 0), None)
    return {
        f"largest_{key}_all_completed_below_first_failure": max(ok) if ok else None,
        f"smallest_{key}_with_a_failed_run": first_fail,
        f"smallest_{key}_with_a_solver_failure": first_infeasible,
        f"smallest_{key}_with_a_solver_failure_away_from_target": first_far,
    }


def run_experiments(
    cfg: Config,
    settings: ExperimentSettings = ExperimentSettings(),
    bounds: dict[str, Any] | None = None,
    bounds_settings: theory.BoundsSettings | None = None,
    progress: Any = None,
) -> ExperimentsResult:
    """Compute the bounds of the first segment (unless given) and run Cases A, B, C.

    Parameters
    ----------
    cfg : configuration (gamma, N, fixed horizon T_p, ... as in the config).
    settings : sweeps and limits.
    bounds : a bounds.json document to use instead of computing one.
    bounds_settings : sampling of ``theory.compute_bounds`` when computing.
    progress : a ``stage(name)`` / ``step(count)`` display.
    """
    start = time.perf_counter()
    if bounds is None:
        scenario = case_scenario(cfg, settings.target)
        sampling = bounds_settings if bounds_settings is not None else theory.BoundsSettings()
        bounds = theory.compute_bounds(cfg, scenario, settings=sampling, progress=progress).to_json()
    for name in ("w_max", "gamma_max"):
        v = (bounds.get(name) or {}).get("value")
        if v is None or not math.isfinite(float(v)):
            raise ValueError(f"bounds has no finite {name}")
    w_max, g_max = float(bounds["w_max"]["value"]), float(bounds["gamma_max"]["value"])
    cases = settings.cases.upper()
    specs_by_case: dict[str, list[RunSpec]] = {"A": [], "B": [], "C": []}
    if "A" in cases:
        specs_by_case["A"] = case_a_specs(cfg, settings)
    if "B" in cases:
        w_values = sorted({lv.resolve(w_max) for lv in parse_levels(settings.w_levels, "W")})
        specs_by_case["B"] = case_b_specs(cfg, w_values, settings)
    if "C" in cases:
        g_values = sorted({lv.resolve(g_max) for lv in parse_levels(settings.gamma_levels, "gamma")})
        c_w = sorted({lv.resolve(w_max) for lv in parse_levels(settings.case_c_w, "W")})
        specs_by_case["C"] = case_c_specs(cfg, g_values, c_w, settings)
    all_specs = specs_by_case["A"] + specs_by_case["B"] + specs_by_case["C"]
    if progress is not None:
        progress.stage(f"{len(all_specs)} closed-loop runs on {settings.workers} workers")

    def tick(done: int, total: int) -> None:
        if progress is not None:
            progress.step(done, total=total)

    outcomes = run_all(cfg, all_specs, settings.workers, tick)
    n_a, n_b = len(specs_by_case["A"]), len(specs_by_case["B"])
    return ExperimentsResult(
        bounds,
        settings,
        outcomes[:n_a],
        outcomes[n_a : n_a + n_b],
        outcomes[n_a + n_b :],
        time.perf_counter() - start,
    )


# ---- figures and report.md


def write_report(
    result: ExperimentsResult, out_dir: Path, command: str | None = None
) -> tuple[Path, dict[str, Any]]:
    """Write the figures and report.md to out_dir; return (report path, experiments.json document).

    ``command`` is the command line that reproduces the run, printed at the top of the report.
    """
    doc = result.to_json()
    if command is not None:
        doc["command"] = command
    figures: list[str] = []
    if result.case_a:
        figures.append(_figure_case_a(result, out_dir / "case_a_error.png").name)
    if result.case_b:
        figures.append(_figure_rates(doc["case_b"]["levels"], "w", result, out_dir / "case_b_rates.png").name)
        figures.append(_figure_traces(result.case_b, "w", result, out_dir / "case_b_error.png").name)
    if result.case_c:
        figures.append(_figure_case_c(doc["case_c"]["levels"], result, out_dir / "case_c_gamma.png").name)
        figures.append(_figure_cost(result.case_c, out_dir / "case_c_cost.png").name)
    doc["figures"] = figures
    path = out_dir / "report.md"
    path.write_text(format_report(doc))
    return path, doc


def _rho(result: ExperimentsResult) -> float:
    return float(result.bounds.get("rho_m", 0.5))


def _figure_case_a(result: ExperimentsResult, path: Path) -> Path:
    fig = new_figure(8.0, 4.5)
    ax = fig.subplots()
    for r in result.case_a:
        label = "fixed horizon" if r["horizon_mode"] == "fixed" else "variable horizon (VH-MPC)"
        ax.plot(r["error_times_s"], r["error_to_first_target_m"], label=label)
        if r["first_target_time_s"] is not None:
            ax.axvline(r["first_target_time_s"], color="0.6", linestyle=":", linewidth=0.8)
    ax.axhline(_rho(result), color="tab:red", linestyle="--", label=f"rho = {_rho(result):g} m")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to the first waypoint [m]")
    ax.set_title("Case A: fixed against variable horizon (no disturbance)")
    ax.legend()
    return save_figure(fig, path)


def _figure_rates(rows: list[dict[str, Any]], key: str, result: ExperimentsResult, path: Path) -> Path:
    fig = new_figure(8.0, 4.5)
    ax = fig.subplots()
    for i, variant in enumerate(dict.fromkeys(r.get("variant", "") for r in rows)):
        sub = [r for r in rows if r.get("variant", "") == variant]
        xs = [max(r[key], 1e-12) for r in sub]
        color = f"C{i % 10}"
        ax.plot(xs, [r["completion_rate"] for r in sub], "o-", color=color, label=f"{variant}: completion")
        ax.plot(xs, [r["infeasibility_rate"] for r in sub], "s:", color=color, alpha=0.6,
                label=f"{variant}: runs with a solver failure")  # fmt: skip
    w_max = result.bound("w_max")
    ax.axvline(w_max, color="tab:red", label=f"Theorem 1 bound W_max = {w_max:.3g}")
    for w, name in zip(THESIS_W_PAIR, ("3.5", "6")):
        ax.axvline(w / THESIS_W_BOUND * w_max, color="tab:red", linestyle=":", linewidth=0.8)
        ax.text(w / THESIS_W_BOUND * w_max, 0.5, f" thesis {name}/4.5", rotation=90, fontsize=7)
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("disturbance bound W = max ||w(t)||_2")
    ax.set_ylabel("rate over seeds")
    ax.set_title(f"Case B: VH-MPC to the first waypoint ({result.settings.target}), per variant")
    ax.legend(loc="lower left", fontsize=8)
    return save_figure(fig, path)


def _figure_traces(runs: list[dict[str, Any]], key: str, result: ExperimentsResult, path: Path) -> Path:
    fig = new_figure(8.0, 4.5)
    ax = fig.subplots()
    first_variant = runs[0].get("variant", "") if runs else ""
    seed0 = [r for r in runs if r["seed"] == 0 and r.get("variant", "") == first_variant]
    cmap = _colormap(len(seed0))
    for i, r in enumerate(sorted(seed0, key=lambda r: r[key])):
        style = "-" if r["success"] else "--"
        ax.plot(
            r["error_times_s"], r["error_to_first_target_m"], style, color=cmap(i), label=f"W = {r[key]:.3g}"
        )
    ax.axhline(_rho(result), color="tab:red", linestyle=":", label="rho")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to the target [m]")
    ax.set_title(f"Case B: position error, {first_variant}, seed 0 (dashed: not completed)")
    ax.legend(fontsize=7, ncol=2)
    return save_figure(fig, path)


def _figure_case_c(rows: list[dict[str, Any]], result: ExperimentsResult, path: Path) -> Path:
    fig = new_figure(10.0, 4.5)
    ax_c, ax_j = fig.subplots(1, 2)
    for w in sorted({r["w"] for r in rows}):
        sub = sorted((r for r in rows if r["w"] == w), key=lambda r: r["gamma"])
        g = [r["gamma"] for r in sub]
        ax_c.plot(g, [r["completion_rate"] for r in sub], "o-", label=f"W = {w:.3g}")
        ax_j.plot(g, [r["j_decrease_fraction_mean"] for r in sub], "o-", label=f"W = {w:.3g}")
    for ax in (ax_c, ax_j):
        ax.axvline(result.bound("gamma_max"), color="tab:red", label="Theorem 2 gamma_max")
        ax.axvline(THESIS_GAMMA, color="0.5", linestyle=":", label="thesis 1e-4")
        ax.set_xscale("log")
        ax.set_xlabel("gamma")
        ax.set_ylim(-0.05, 1.05)
    ax_c.set_ylabel("completion rate")
    ax_j.set_ylabel("fraction of cycles with J* decreasing")
    ax_c.set_title("Case C: completion")
    ax_j.set_title("Case C: J*(t_k+1) < J*(t_k)")
    ax_j.legend(fontsize=7)
    return save_figure(fig, path)


def _figure_cost(runs: list[dict[str, Any]], path: Path) -> Path:
    fig = new_figure(8.0, 4.5)
    ax = fig.subplots()
    top_w = max(r["w"] for r in runs)
    sel = sorted((r for r in runs if r["seed"] == 0 and r["w"] == top_w), key=lambda r: r["gamma"])
    cmap = _colormap(len(sel))
    for i, r in enumerate(sel):
        j = np.array([np.nan if v is None else v for v in r["cost_history"]], float)
        if j.size and np.isfinite(j[0]) and j[0] != 0:
            ax.plot(np.arange(j.size), j / j[0], color=cmap(i), label=f"gamma = {r['gamma']:.3g}")
    ax.set_xlabel("cycle")
    ax.set_ylabel("J* / J*(first cycle)")
    ax.set_title(f"Case C: optimal cost per cycle, W = {top_w:.3g}, seed 0")
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def _colormap(n: int) -> Any:
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return lambda i: cmap(i / max(n - 1, 1))


def _g(v: Any, fmt: str = ".3g") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return format(v, fmt) if isinstance(v, (int, float)) else str(v)


def format_report(doc: dict[str, Any]) -> str:
    """Return report.md: the bounds, one table per case, theory against observation, the figures."""
    b = doc["bounds"]
    ex = doc.get("bounds_extras", {})
    lines = ["# Section 4.3 experiments: theory against observation", ""]
    if doc.get("command"):
        lines += [f"Command: `{doc['command']}`", ""]
    lines += ["## Bounds", "", "| constant | value | status | method |", "|---|---|---|---|"]
    for name in _CONTRACT:
        entry = b.get(name) or {}
        method = str(entry.get("method", "")).replace("|", "\\|")  # pipes of norms would split the cell
        log10 = (entry.get("details") or {}).get("log10_value")
        value = entry.get("value")
        text = f"1e{log10:.1f}" if log10 is not None and (value is None or value == 0) else _g(value, ".4g")
        lines.append(f"| {name} | {text} | {entry.get('status', '-')} | {method} |")
    if ex:
        lines += [
            "",
            f"Less conservative variants: L_f along the plans {_g(ex.get('L_f_along_plans'))} gives W_max "
            f"{_g(ex.get('w_max_with_L_f_along_plans'))}; L_H with re-planning "
            f"{_g((ex.get('L_H_replanned') or {}).get('value'))} gives "
            f"{_g(ex.get('w_max_with_L_H_replanned'))}; "
            f"both give {_g(ex.get('w_max_with_both'))}. Theorem 2 on the cost minimised: J* decreases "
            f"for every gamma when W < {_g((b.get('w_max_decrease') or {}).get('value'))} "
            f"(L_J = {_g((b.get('L_J') or {}).get('value'))}, L_f certified = "
            f"{_g((b.get('L_f_certified') or {}).get('value'))}).",
        ]
    st = doc["settings"]
    lines += [
        "",
        f"Runs: {st['seeds']} seeds per level, disturbance profile `{st['profile']}` on `{st['components']}` "
        f"components, {st['max_time_s']:g} s per Case B/C run, solver profile `{st['solver_profile']}`, "
        f"{st['workers']} workers; "
        f"total wall time {doc['wall_time_s']:.0f} s.",
    ]
    lines += _report_case_a(doc)
    lines += _report_case_b(doc)
    lines += _report_case_c(doc)
    lines += _report_comparison(doc)
    lines += ["", "## Figures", ""] + [f"![{name}]({name})" for name in doc.get("figures", [])]
    return "\n".join(lines) + "\n"


def _report_case_a(doc: dict[str, Any]) -> list[str]:
    summary = doc["case_a"]["summary"]
    if not summary:
        return []
    lines = ["", "## Case A: fixed against variable horizon", ""]
    lines += ["| horizon | first waypoint reached | at [s] | closest approach [m] | mission completed |"]
    lines += ["|---|---|---|---|---|"]
    for mode, s in summary.items():
        lines.append(
            f"| {mode} | {_g(s['first_waypoint_reached'])} | {_g(s['first_waypoint_time_s'])} | "
            f"{_g(s['closest_approach_m'])} | {_g(s['mission_completed'])} |"
        )
    return lines


def _report_case_b(doc: dict[str, Any]) -> list[str]:
    cb = doc["case_b"]
    if not cb["levels"]:
        return []
    lines = ["", "## Case B: disturbance sweep (Theorem 1)", ""]
    lines += [
        f"Target: {cb.get('target', 'rest')}; variants: {', '.join(cb.get('variants', []))} "
        "(`-open-loop`: no tracking feedback; `adversarial`: the whole budget against the motion).",
        "",
    ]
    lines += ["| variant | W | W / W_max | runs | completion | with solver failure | ... beyond 2 rho of the "
              "target | with 'infeasible' | flight [s] |"]  # fmt: skip
    lines += ["|---|---|---|---|---|---|---|---|---|"]
    for r in cb["levels"]:
        cells = [r.get("variant", ""), _g(r["w"], ".4g"), _g(r["w_over_w_max"], ".4g"), r["runs"]]
        cells += [_g(r["completion_rate"])]
        cells += [_g(r["infeasibility_rate"]), _g(r["infeasibility_rate_away_from_target"])]
        cells += [_g(r["infeasible_report_rate"]), _g(r["flight_time_mean_s"])]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return lines


def _report_case_c(doc: dict[str, Any]) -> list[str]:
    cc = doc["case_c"]
    if not cc["levels"]:
        return []
    lines = ["", "## Case C: gamma sweep (Theorem 2)", ""]
    lines += ["| W | gamma | gamma / gamma_max | runs | completion | J* decreasing (mean fraction) | "
              "J* monotone | flight [s] |"]  # fmt: skip
    lines += ["|---|---|---|---|---|---|---|---|"]
    for r in cc["levels"]:
        lines.append(
            f"| {_g(r['w'], '.4g')} | {_g(r['gamma'], '.4g')} | {_g(r['gamma_over_gamma_max'], '.3g')} | "
            f"{r['runs']} | {_g(r['completion_rate'])} | {_g(r['j_decrease_fraction_mean'])} | "
            f"{_g(r['j_monotone_rate'])} | {_g(r['flight_time_mean_s'])} |"
        )
    return lines


def _report_comparison(doc: dict[str, Any]) -> list[str]:
    lines = ["", "## Theory against observation", "", "| claim | theory | observed |", "|---|---|---|"]
    a = doc["case_a"]["summary"]
    if a:
        fixed, variable = a.get("fixed", {}), a.get("variable", {})
        lines.append(
            "| Case A: the fixed horizon cannot reach the first waypoint; the variable one can | "
            f"thesis Fig. 4.2-4.3 | fixed: reached {_g(fixed.get('first_waypoint_reached'))}, closest "
            f"{_g(fixed.get('closest_approach_m'))} m; variable: reached "
            f"{_g(variable.get('first_waypoint_reached'))} at {_g(variable.get('first_waypoint_time_s'))} s |"
        )
    cb = doc["case_b"]
    if cb["levels"]:
        for variant, obs in cb["observed"].items():
            broke = obs["smallest_w_with_a_failed_run"]
            ratio = f" = {broke / cb['w_max']:.3g} W_max" if broke is not None and cb["w_max"] > 0 else ""
            lines.append(
                f"| Case B ({variant}): completion guaranteed for W <= W_max | "
                f"W_max = {_g(cb['w_max'], '.3g')} | all runs completed up to W = "
                f"{_g(obs['largest_w_all_completed_below_first_failure'])}; "
                f"first failed run at W = {_g(broke)}{ratio}; first solver failure at W = "
                f"{_g(obs['smallest_w_with_a_solver_failure'])} (beyond 2 rho of the target: W = "
                f"{_g(obs['smallest_w_with_a_solver_failure_away_from_target'])}) |"
            )
        pair = cb["thesis_pair_scaled"]
        cells = []
        first = cb["levels"][0].get("variant")
        for w, name in zip(pair, ("3.5/4.5", "6/4.5")):
            same = [r for r in cb["levels"] if r.get("variant") == first]
            r = next((r for r in same if math.isclose(r["w"], w, rel_tol=1e-9)), None)
            cells.append(
                f"{name} W_max = {w:.3g}: " + (f"completion {_g(r['completion_rate'])}" if r else "not run")
            )
        lines.append(
            f"| Case B: the thesis' pair scaled: first feasible, second infeasible | - | {'; '.join(cells)} |"
        )
    cc = doc["case_c"]
    if cc["levels"]:
        g_max = cc["gamma_max"]
        below = [r for r in cc["levels"] if r["gamma"] <= g_max]
        above = [r for r in cc["levels"] if r["gamma"] > g_max]

        def rate(rows: list[dict[str, Any]], key: str) -> str:
            vals = [r[key] for r in rows if r[key] is not None]
            return _g(float(np.mean(vals))) if vals else "-"

        lines.append(
            f"| Case C: gamma <= gamma_max completes with J* decreasing | gamma_max = {_g(g_max, '.3g')} | "
            f"gamma <= gamma_max: completion {rate(below, 'completion_rate')}, J* decreasing "
            f"{rate(below, 'j_decrease_fraction_mean')}; above: completion {rate(above, 'completion_rate')}, "
            f"J* decreasing {rate(above, 'j_decrease_fraction_mean')} |"
        )
    return lines
