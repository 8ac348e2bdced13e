"""Progress displays with a known total: count, elapsed time and ETA, on a terminal and in plain lines."""

from __future__ import annotations

import io

import pytest

from vhmpc_ros.tools import cli_common
from vhmpc_ros.tools.cli_common import ProgressDisplay, eta_text


class Clock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_eta_is_the_mean_time_per_item_times_the_items_left() -> None:
    assert eta_text(3, 12, 30.0) == "3/12, elapsed 30 s, ETA 90 s"
    assert eta_text(12, 12, 50.0) == "12/12, elapsed 50 s, ETA 0 s"
    assert eta_text(0, 5, 2.0) == "0/5, elapsed 2 s, ETA -"


def test_plain_lines_count_to_the_total_with_an_eta(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = Clock()
    monkeypatch.setattr(cli_common.time, "monotonic", clock)
    stream = io.StringIO()
    with ProgressDisplay("vhmpc x", stream=stream, every=2) as progress:
        progress.stage("runs")
        for done in range(1, 6):
            clock.now_s += 10.0
            progress.step(done, total=5, failures=0)
    lines = stream.getvalue().splitlines()
    assert lines == [
        "vhmpc x: runs ...",
        "vhmpc x: runs 2/5, elapsed 20 s, ETA 30 s failures=0",
        "vhmpc x: runs 4/5, elapsed 40 s, ETA 10 s failures=0",
        "vhmpc x: runs 5/5, elapsed 50 s, ETA 0 s failures=0",
    ]


def test_terminal_bar_shows_count_of_total_and_remaining_time() -> None:
    stream = Terminal()
    with ProgressDisplay("vhmpc x", stream=stream) as progress:
        progress.stage("runs")
        for done in range(1, 4):
            progress.step(done, total=8)
    text = stream.getvalue()
    assert "vhmpc x: runs" in text and "3/8" in text and "<" in text  # tqdm's [elapsed<remaining]
