"""The figures docs/theory.md quotes come from committed reports, and those reports from the commands.

Two checks keep them from going stale:

- every line of a ``<!-- quote: docs/theory_reports/X.md -->`` ... ``<!-- end quote -->``
  block of docs/theory.md appears verbatim in that committed report (the default-settings
  reports take minutes, so they are quoted, not re-run here);
- the reduced-settings reports (``*_reduced.md``, written by the commands stated at their
  top) and the offline plan's Hamiltonian reports (``plan_hamiltonian.md``, ten seconds at
  its default settings, and ``plan_hamiltonian_knots.md``, knots at the thrust switches,
  about 25 s) are re-run and must match the committed ones: the same text, every number
  within ``REL_TOL`` (printed to 3-4 significant digits; the solves are deterministic,
  IPOPT without a wall-time budget, seeded samples). Only the wall-time line is skipped.

The fresh plans' ``plan.json`` are also checked for what docs/theory.md says of them: which
nodes the spread covers, sum w H = 0, the spread goal, H flat on every thrust arc, and with
knots at the switches the goal of interior |H| <= 0.05 and spread <= 0.2 in every phase.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from vhmpc_ros.tools.commands import bounds as bounds_cmd
from vhmpc_ros.tools.commands import experiments as experiments_cmd
from vhmpc_ros.tools.commands import plan as plan_cmd

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "theory.md"
REPORTS = ROOT / "docs" / "theory_reports"
REL_TOL = 2e-3  # relative, on every number of a report (4 significant digits printed)
ABS_TOL = 1e-7  # below this a report's numbers are solver noise (sum w H 2e-09, polynomial errors 1e-13)
NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
UNSTABLE = ("total wall time",)
QUOTE = re.compile(r"<!-- quote: (\S+) -->\n(.*?)<!-- end quote -->", re.S)


def _command(report: str) -> list[str]:
    """Return the argv after `vhmpc <command>` from a report's Command line."""
    match = re.search(r"^Command: `vhmpc \w+ ?(.*)`", report, re.M)
    assert match, "the report has no Command line"
    return shlex.split(match.group(1))


def _numbers_match(fresh: str, committed: str) -> list[str]:
    """Return the lines where the two reports differ beyond the tolerance."""
    bad = []
    fresh_lines, committed_lines = fresh.splitlines(), committed.splitlines()
    if len(fresh_lines) != len(committed_lines):
        return [f"{len(fresh_lines)} lines against {len(committed_lines)}"]
    for a, b in zip(fresh_lines, committed_lines):
        if any(word in b for word in UNSTABLE):
            continue
        if NUMBER.sub("#", a) != NUMBER.sub("#", b):
            bad.append(f"text: {a!r} != {b!r}")
            continue
        for x, y in zip(NUMBER.findall(a), NUMBER.findall(b)):
            xf, yf = float(x), float(y)
            if abs(xf - yf) > max(ABS_TOL, REL_TOL * max(abs(xf), abs(yf))):
                bad.append(f"{x} != {y} in {b!r}")
    return bad


def test_docs_quote_the_committed_reports_verbatim() -> None:
    text = DOC.read_text()
    blocks = QUOTE.findall(text)
    assert len(blocks) >= 3, "docs/theory.md quotes its figures from the committed reports"
    for path, block in blocks:
        assert block.strip(), f"an empty quote of {path}"
        report = (ROOT / path).read_text().splitlines()
        for line in block.strip().splitlines():
            assert line in report, f"{path} does not contain the quoted line {line!r}"


@pytest.mark.parametrize(
    ("name", "main", "extra"),
    [
        ("bounds_reduced.md", bounds_cmd.main, []),
        ("experiments_reduced.md", experiments_cmd.main, []),
    ],
)
def test_reduced_report_matches_a_fresh_run(
    name: str, main: object, extra: list[str], tmp_path: Path
) -> None:
    committed = (REPORTS / name).read_text()
    argv = _command(committed)
    assert main([*argv, *extra, "--out", str(tmp_path), "--quiet"]) == 0  # type: ignore[operator]
    fresh = (tmp_path / "report.md").read_text()
    bad = _numbers_match(fresh, committed)
    hint = f"docs/theory_reports/{name} is stale: re-run the command at its top and update docs/theory.md"
    assert not bad, hint + "\n" + "\n".join(bad[:20])


@pytest.fixture(scope="module")
def plan_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plan")
    argv = _command((REPORTS / "plan_hamiltonian.md").read_text())
    assert plan_cmd.main([*argv, "--no-figures", "--out", str(out), "--quiet"]) == 0
    return out


def test_plan_report_matches_a_fresh_run(plan_dir: Path) -> None:
    bad = _numbers_match((plan_dir / "report.md").read_text(), (REPORTS / "plan_hamiltonian.md").read_text())
    assert not bad, "docs/theory_reports/plan_hamiltonian.md is stale\n" + "\n".join(bad[:20])


def test_plan_json_says_which_nodes_and_passes_the_primary_check(plan_dir: Path) -> None:
    plan = json.loads((plan_dir / "plan.json").read_text())
    assert plan["hamiltonian_spread_nodes"].startswith("interior nodes 1..N-1")
    assert all(abs(v) < 1e-8 for v in plan["hamiltonian_weighted_mean"])  # sum w H = 0: the KKT condition
    assert max(plan["hamiltonian_rel_spread"]) <= 0.2  # the goal on the spread
    arcs = plan["hamiltonian_thrust_arcs"]
    assert len(arcs) == len(plan["phase_durations_s"]) and all(arcs)
    # docs/theory.md: H is flat on every thrust arc; what is left steps at the switches.
    assert max(a["max_deviation"] for phase in arcs for a in phase) < 0.02


@pytest.fixture(scope="module")
def knots_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plan_knots")
    argv = _command((REPORTS / "plan_hamiltonian_knots.md").read_text())
    code = plan_cmd.main([*argv, "--no-figures", "--out", str(out), "--quiet"])
    assert code == (0 if json.loads((out / "plan.json").read_text())["status"] == "optimal" else 1)
    return out


def test_knots_report_matches_a_fresh_run(knots_dir: Path) -> None:
    committed = (REPORTS / "plan_hamiltonian_knots.md").read_text()
    bad = _numbers_match((knots_dir / "report.md").read_text(), committed)
    assert not bad, "docs/theory_reports/plan_hamiltonian_knots.md is stale\n" + "\n".join(bad[:20])


def test_the_knotted_thesis_plan_meets_the_hamiltonian_goal(knots_dir: Path) -> None:
    plan = json.loads((knots_dir / "plan.json").read_text())
    assert plan["status"] in ("optimal", "acceptable") and plan["switch_knots"]
    assert plan["hamiltonian_spread_nodes"].startswith("interior nodes 1..N-1 of every interval")
    assert len(plan["hamiltonian_interior_max_abs"]) == len(plan["phase_durations_s"]) == 5
    assert max(plan["hamiltonian_interior_max_abs"]) <= 0.05  # the goal, in every phase
    assert max(plan["hamiltonian_rel_spread"]) <= 0.2
    # The primary check: sum w H = 0 where a duration is free; on its lower bound, >= 0.
    means, at_bound = plan["hamiltonian_weighted_mean_intervals"], plan["interval_duration_at_bound"]
    assert max(abs(v) for v, b in zip(means, at_bound) if b == 0) < 1e-7
    assert all(v * -b >= 0 for v, b in zip(means, at_bound))
    # docs/theory.md: with the KKT's tilt-bound multipliers kept the goal is missed in phase 3.
    kept = plan["hamiltonian_estimator_comparison"]["fitted_kkt_bounds"]["interior_max_abs"]
    assert kept[2] > 0.05
    assert plan["tilt_bound_multiplier"]["entries"] > 0


def test_the_comparison_catches_a_changed_figure() -> None:
    tail = "\nRuns: 3 seeds; total wall time 12 s"
    committed = "| L_t | 0.646 | estimate |" + tail
    assert _numbers_match("| L_t | 0.6465 | estimate |\nRuns: 3 seeds; total wall time 99 s", committed) == []
    assert _numbers_match("| L_t | 0.125 | estimate |" + tail, committed)  # a stale figure
    assert _numbers_match("| L_t | 0.646 | certified |" + tail, committed)  # changed text
    assert _numbers_match("| L_t | 0.646 | estimate |", committed)  # a line lost
