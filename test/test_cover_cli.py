"""The `vhmpc` dispatcher and `vhmpc bench` as commands a user types (paths `make coverage` found unrun).

`vhmpc bench` is run for real once, capped to the naive baseline's 3 cycles, and judged
by the bench.json it writes where the user asked; its refusals are checked by their
messages. No timing is asserted.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from vhmpc_ros.tools import cli
from vhmpc_ros.tools.commands import bench


def test_no_command_prints_every_command_and_succeeds(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert name in out


def test_an_unknown_command_is_refused_with_the_list_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["fly"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "plan" in captured.err and "montecarlo" in captured.err


def test_a_command_whose_module_is_missing_says_so(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib

    real = importlib.import_module

    def missing(name: str, *args):
        if name == "vhmpc_ros.tools.commands.record":
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        if name == "vhmpc_ros.tools.commands.plot":
            raise ModuleNotFoundError("No module named 'mcap'", name="mcap")
        return real(name, *args)

    monkeypatch.setattr(importlib, "import_module", missing)
    assert cli.main(["record"]) == 2
    assert capsys.readouterr().err == "vhmpc record: not built yet\n"
    with pytest.raises(ModuleNotFoundError, match="mcap"):  # a missing dependency is not hidden
        cli.main(["plot"])


def test_the_module_runs_as_a_script() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "vhmpc_ros.tools.cli"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and "bench" in done.stdout


def test_bench_writes_bench_json_where_the_user_asked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    code = bench.main(["--methods", "naive", "--cycles", "3", "--out", "results"])
    assert code == 0
    record = json.loads((tmp_path / "results" / "bench.json").read_text())
    assert set(record["methods"]) == {"naive"} and record["methods"]["naive"]["solves"] == 3


def test_out_is_made_absolute_in_both_spellings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert bench.absolute_out(["--out", "a", "--methods", "naive"]) == [
        "--out", str(tmp_path / "a"), "--methods", "naive",
    ]  # fmt: skip
    assert bench.absolute_out(["--out=b"]) == ["--out=" + str(tmp_path / "b")]
    assert bench.absolute_out(["--out"]) == ["--out"]  # argparse reports the missing value


def test_bench_outside_a_source_checkout_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(bench, "SOURCE_ROOT", tmp_path)
    assert bench.main(["--out", str(tmp_path)]) == 2
    assert f"bench/ not found under {tmp_path}" in capsys.readouterr().err


def test_bench_names_the_missing_rockit_extra_only_when_rockit_is_wanted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(bench.importlib.util, "find_spec", lambda name: None)
    calls = []
    monkeypatch.setattr(bench.subprocess, "call", lambda command, cwd: calls.append(command) or 0)
    assert bench.main(["--out", str(tmp_path)]) == 2
    assert "pip install -r bench/requirements.txt" in capsys.readouterr().err
    assert bench.main(["--methods=vhmpc,rockit", "--out", str(tmp_path)]) == 2
    assert calls == []
    assert bench.main(["--methods=naive", "--out", str(tmp_path)]) == 0
    assert calls == [[sys.executable, "-m", "bench.run_bench", "--methods=naive", "--out", str(tmp_path)]]


def test_an_interrupted_bench_exits_130(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupted(command, cwd):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench.subprocess, "call", interrupted)
    assert bench.main(["--methods=naive", "--out", str(tmp_path)]) == 130
