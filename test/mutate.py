"""Mutation testing of the core and the safety logic (``make mutate``), in bounded time.

Each group below is one mutmut run in its own copy of the sources under
``OUT/work/<group>`` (the repository is never mutated), with a fast test
selection of its own: mutmut runs, for each mutant, only the selected tests that
execute the mutated function. A group with ``sample`` < 1 runs a seeded sample of
its mutants (the same sample every run), so one run finishes in bounded time;
the score is then an estimate over that sample, and says so.

Writes ``OUT/mutate.json`` (per group: mutants, killed, survived, timeouts,
score, wall time, load average) and ``OUT/survivors.md`` (each surviving mutant's
diff, or the reason it is listed as equivalent in ``test/equivalent_mutants.txt``).

Usage::

    python test/mutate.py --out runs/mutate [--groups lgl,adapters] [--max-children 1]
        [--sample runtime=0.1] [--tests failsafe="test/test_failsafe.py -k hold"]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import random
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COPIED = ("vhmpc_ros", "msg_adapters", "sim_plant", "config", "bench", "test", "setup.cfg")
EQUIVALENT_FILE = ROOT / "test" / "equivalent_mutants.txt"
SEED = 17


@dataclasses.dataclass(frozen=True)
class Group:
    """One mutmut run: the files mutated and the tests that judge them."""

    name: str
    files: tuple[str, ...]
    tests: tuple[str, ...]
    sample: float = 1.0  # fraction of the mutants run (seeded)


# Each group's selection is the fast tests that execute its file (a test whose fixture flies
# a whole mission costs that flight for every mutant it judges, so those are left out; the
# slow outcome tests still run in `make test`). `--tests GROUP="ARGS"` replaces a selection.
# Every group but the runtime runs whole by default: about an hour in all on the 2-core machine.
GROUPS = (
    Group("lgl", ("vhmpc_ros/core/lgl.py",), ("test/test_lgl.py",)),
    Group(
        "adapters",
        ("msg_adapters/*.py",),
        (
            "test/test_adapters.py",
            "test/test_rotations.py",
            "test/test_markers.py",
            "test/test_mutation_adapters.py",
        ),
    ),
    Group(
        "failsafe",
        ("sim_plant/failsafe.py",),
        ("test/test_failsafe.py", "test/test_mutation_failsafe.py", "-k", "not killed_mid_mission"),
    ),
    Group(
        "runtime",
        ("vhmpc_ros/core/runtime.py",),
        (
            "test/test_runtime.py",
            "test/test_mutation_runtime.py",
            "test/test_mutation_runtime_start.py",
            "test/test_mutation_runtime_io.py",
        ),
        # All 2100 mutants would take 1-2 h here (1.8-3.0 s each at nice 19, load 3-6): a
        # sample keeps `make mutate` near an hour (docs/testing.md).
        sample=0.1,
    ),
    Group(
        "controller",
        ("vhmpc_ros/core/controller.py",),
        (
            "test/test_closed_loop.py",
            "test/test_warm_start.py",
            "test/test_mutation_controller.py",
            "-k",
            "not thesis_mission and not fixed_horizon and not optimal_cost and not every_plan"
            " and not flown_tilt and not limited_look_ahead",
        ),
    ),
    Group(
        "ocp",
        ("vhmpc_ros/core/ocp.py",),
        (
            "test/test_fast_path.py",
            "test/test_warm_start.py",
            "test/test_backends.py",
            "test/test_costates.py",
            "test/test_mutation_ocp.py",
            "-k",
            "not fast_and_converged and not survey_longer and not each_backend_solves",
        ),
    ),
)


def _equivalent() -> dict[str, str]:
    """Return {mutant name: why it is equivalent} from test/equivalent_mutants.txt."""
    out: dict[str, str] = {}
    if EQUIVALENT_FILE.is_file():
        for line in EQUIVALENT_FILE.read_text().splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                name, _, why = line.partition(" ")
                out[name] = why.strip()
    return out


def _existing(patterns: tuple[str, ...], root: Path = ROOT) -> list[str]:
    return [p for p in patterns if list(root.glob(p))]


def _prepare(group: Group, work: Path, root: Path = ROOT) -> tuple[list[str], list[str]]:
    """Copy the sources of root to work and write its [mutmut] section; return (files, tests)."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for name in COPIED:
        src = root / name
        if src.is_dir():
            shutil.copytree(src, work / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(src, work / name)
    files = _existing(group.files, root)
    tests = [t for t in group.tests if not t.startswith("test/") or (root / t.split("::")[0]).is_file()]
    lines = ["", "[mutmut]", "source_paths =", "    vhmpc_ros", "    msg_adapters", "    sim_plant"]
    lines += ["only_mutate =", *(f"    {f}" for f in files)]
    lines += ["pytest_add_cli_args_test_selection =", *(f"    {t}" for t in tests)]
    lines += ["pytest_add_cli_args =", "    -p", "    no:randomly", "also_copy =", "    config", "    bench"]
    lines += ["timeout_multiplier = 5.0", "timeout_constant = 20.0"]
    with open(work / "setup.cfg", "a") as cfg:
        cfg.write("\n".join(lines) + "\n")
    return files, tests


def _mutmut(work: Path, args: list[str], log: Path) -> int:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    exe = Path(sys.executable).parent / "mutmut"
    with open(log, "a") as out:
        return subprocess.call([str(exe), *args], cwd=work, env=env, stdout=out, stderr=subprocess.STDOUT)


def _meta(work: Path) -> dict[str, int | None]:
    """Return {mutant name: exit code (None: not run)} from mutmut's .meta files."""
    codes: dict[str, int | None] = {}
    for meta in (work / "mutants").rglob("*.meta"):
        codes.update(json.loads(meta.read_text())["exit_code_by_key"])
    return codes


# mutmut's reading of a mutant run's exit code (mutmut.stats.status_by_exit_code, 3.8).
STATUS_BY_EXIT_CODE = {
    1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
    36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout",
    37: "type check", -11: "segfault", -9: "segfault",
}  # fmt: skip
# A timeout (CPU-time limit) or a crash means the mutant broke a test run: it is detected.
DETECTED = ("killed", "timeout", "segfault")


def _rerun_survivors(work: Path, root: Path, max_children: int, log: Path) -> None:
    """Run the survivors of work's last run again with root's current test/ directory.

    mutmut copies test/ into its mutants/ tree on every run and collects the statistics
    of tests it has not seen, so new tests judge the reset mutants; the selection must
    be the same as in the first run (a changed selection makes mutmut reset every verdict).
    """
    shutil.rmtree(work / "test")
    shutil.copytree(root / "test", work / "test", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    names = []
    for meta in (work / "mutants").rglob("*.meta"):
        data = json.loads(meta.read_text())
        codes = data["exit_code_by_key"]
        again = [k for k, v in codes.items() if v is not None and _status(v) in ("survived", "no tests")]
        for name in again:
            codes[name] = None
        if again:
            meta.write_text(json.dumps(data, indent=4))
        names += again
    if names:
        _mutmut(work, ["run", "--max-children", str(max_children), *sorted(names)], log)


def _status(code: int | None) -> str:
    if code is None:
        return "not run"
    return STATUS_BY_EXIT_CODE.get(code, "suspicious")


def run_group(
    group: Group,
    out: Path,
    max_children: int,
    report_only: bool = False,
    root: Path = ROOT,
    rerun: bool = False,
) -> dict:
    """Run one group (or, with report_only, read its last run's results); return its summary.

    With rerun, only the last run's survivors are run again, against root's current tests
    (the mutated sources, the selection and every other verdict are kept).
    """
    work = out / "work" / group.name
    log = out / f"{group.name}.log"
    start = time.monotonic()
    load_start = os.getloadavg()[0]
    if report_only or rerun:
        files, tests = _existing(group.files), list(group.tests)
        if not (work / "mutants").is_dir():
            return {"group": group.name, "skipped": "not run yet", "files": list(group.files)}
    if rerun:
        log.unlink(missing_ok=True)
        _rerun_survivors(work, root, max_children, log)
    elif not report_only:
        log.unlink(missing_ok=True)
        files, tests = _prepare(group, work, root)
        if not files:
            return {"group": group.name, "skipped": "none of its files exist yet", "files": list(group.files)}
        args = ["run", "--max-children", str(max_children)]
        if group.sample < 1.0:
            # Generate the mutants and the test statistics without running any mutant, then
            # run a seeded sample of them by name.
            _mutmut(work, [*args, "none.x_no_such_mutant__mutmut_0"], log)
            names = sorted(_meta(work))
            chosen = sorted(random.Random(SEED).sample(names, round(group.sample * len(names))))
            _mutmut(work, [*args, *chosen], log)
        else:
            _mutmut(work, args, log)
    wall_s = time.monotonic() - start
    codes = _meta(work)
    ran = {k: v for k, v in codes.items() if v is not None}
    statuses = {k: _status(v) for k, v in ran.items()}
    equivalent = _equivalent()
    survivors = sorted(k for k, s in statuses.items() if s in ("survived", "no tests"))
    killed = sum(s in DETECTED for s in statuses.values())
    listed = [k for k in survivors if k in equivalent]
    # A mutant no selected test executes is not detected: it counts against the score.
    judged = len(ran) - sum(s == "skipped" for s in statuses.values())
    diffs = {}
    for name in survivors:
        shown = subprocess.run(
            [str(Path(sys.executable).parent / "mutmut"), "show", name],
            cwd=work,
            capture_output=True,
            text=True,
        ).stdout
        diffs[name] = "\n".join(ln for ln in shown.splitlines() if re.match(r"^[-+@]", ln))
    return {
        "group": group.name,
        "files": files,
        "tests": tests,
        "mutants_total": len(codes),
        "mutants_run": len(ran),
        "sample_fraction": group.sample,
        "killed": killed,  # timeouts and crashes count as killed: the mutant broke the tests
        "timeouts": sum(s == "timeout" for s in statuses.values()),
        "survived": len(survivors),  # including those no selected test executes
        "survived_listed_equivalent": len(listed),
        "no_tests": sum(s == "no tests" for s in statuses.values()),
        "other": sorted({s for s in statuses.values()} - {*DETECTED, "survived", "no tests"}),
        "score": killed / judged if judged else None,
        "score_counting_equivalent_as_killed": (killed + len(listed)) / judged if judged else None,
        "wall_time_s": None if report_only else wall_s,
        "load_average_1min": [load_start, os.getloadavg()[0]],  # at the start and at the end
        "max_children": max_children,
        "survivors": {k: {"diff": diffs[k], "equivalent": equivalent.get(k)} for k in survivors},
    }


def write_survivors(results: list[dict], path: Path) -> None:
    """Write every survivor's diff (or why it is listed as equivalent) as Markdown."""
    lines = ["# Surviving mutants", ""]
    for r in results:
        if "survivors" not in r:
            continue
        lines += [f"## {r['group']}: {r['survived']} survived of {r['mutants_run']} run", ""]
        for name, s in r["survivors"].items():
            lines.append(f"- `{name}`" + (f" (equivalent: {s['equivalent']})" if s["equivalent"] else ""))
            lines += ["", "```diff", s["diff"], "```", ""]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Run the groups; write mutate.json and survivors.md."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "mutate")
    parser.add_argument("--groups", default=",".join(g.name for g in GROUPS))
    parser.add_argument("--max-children", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    parser.add_argument("--source", type=Path, default=ROOT, help="the checkout whose sources are mutated")
    parser.add_argument("--report-only", action="store_true", help="read the groups' last runs, run nothing")
    parser.add_argument("--rerun-survivors", action="store_true",
                        help="run the last run's survivors again with the current tests")  # fmt: skip
    parser.add_argument(
        "--sample",
        action="append",
        default=[],
        metavar="GROUP=FRACTION",
        help="override a group's sampled fraction of mutants",
    )
    parser.add_argument("--tests", action="append", default=[], metavar='GROUP="PYTEST ARGS"',
                        help="replace a group's test selection (files and -k, shell-quoted)")  # fmt: skip
    args = parser.parse_args(argv)
    wanted = args.groups.split(",")
    unknown = set(wanted) - {g.name for g in GROUPS}
    if unknown:
        parser.error(f"unknown groups {sorted(unknown)}")
    overrides = {}
    for item in args.sample:
        name, _, value = item.partition("=")
        try:
            overrides[name] = float(value)
        except ValueError:
            parser.error(f"--sample wants GROUP=FRACTION, got {item!r}")
        if not 0 < overrides[name] <= 1:
            parser.error(f"--sample fraction must be in (0, 1], got {item!r}")
    selections = {}
    for item in args.tests:
        name, _, value = item.partition("=")
        if name not in {g.name for g in GROUPS} or not value.strip():
            parser.error(f'--tests wants GROUP="PYTEST ARGS" with a known group, got {item!r}')
        selections[name] = tuple(shlex.split(value))
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    groups = [
        dataclasses.replace(g, sample=overrides.get(g.name, g.sample), tests=selections.get(g.name, g.tests))
        for g in GROUPS
    ]
    for group in (g for g in groups if g.name in wanted):
        print(f"mutate: {group.name} ...", flush=True)
        result = run_group(
            group, args.out, args.max_children, args.report_only, args.source.resolve(), args.rerun_survivors
        )
        results.append(result)
        if "score" in result:
            print(
                f"mutate: {group.name}: {result['killed']} of {result['mutants_run']} killed "
                f"({result['survived']} survived)",
                flush=True,
            )
    # Runs of some groups update those groups in an existing mutate.json and keep the others.
    path = args.out / "mutate.json"
    previous = json.loads(path.read_text())["groups"] if path.is_file() else []
    ran = {r["group"] for r in results}
    merged = [r for r in previous if r["group"] not in ran] + results
    order = [g.name for g in GROUPS]
    merged.sort(key=lambda r: order.index(r["group"]) if r["group"] in order else len(order))
    path.write_text(json.dumps({"groups": merged}, indent=2) + "\n")
    write_survivors(merged, args.out / "survivors.md")
    print(f"mutate: wrote {args.out / 'mutate.json'} and {args.out / 'survivors.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
