"""Argument parsing, output and progress helpers shared by the ``vhmpc`` sub-commands.

Every sub-command's ``main(argv)`` goes through ``run_command``, so bad input
(a malformed point, a missing config, an option out of range) ends as one line
``vhmpc <cmd>: error: ...`` on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from vhmpc_ros.core.params import Config, Mission, load_config
from vhmpc_ros.core.planning import check_mission

USAGE_ERROR = 2  # exit status of bad input, as argparse uses
RUNS_DIR = Path("runs")


class CliError(ValueError):
    """Bad command-line input."""


# A value that starts with a minus and a digit: a negative number or a list of them ("-3,2,1;4,4,4").
NEGATIVE_VALUE = re.compile(r"^-\.?\d")


def attach_negative_values(argv: Sequence[str]) -> list[str]:
    """Return argv with ``--option -3,...`` written ``--option=-3,...``.

    argparse reads a word starting with ``-`` as an option unless it is a plain
    negative number, so ``--waypoints "-3,2,1;4,4,4"`` would leave ``--waypoints``
    without its value. No option of ours is named like a number, so such a word
    is always the value of the option before it.
    """
    out: list[str] = []
    for arg in argv:
        if NEGATIVE_VALUE.match(arg) and out and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


class CommandParser(argparse.ArgumentParser):
    """An ArgumentParser for our commands: errors raise CliError, values may start with a minus."""

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        """Parse like argparse, after attaching negative values to their options."""
        argv = sys.argv[1:] if args is None else args
        return super().parse_known_args(attach_negative_values(argv), namespace)

    def error(self, message: str) -> None:  # type: ignore[override]
        """Raise the parse error so ``run_command`` reports it on one line."""
        raise CliError(message)


def command_parser(command: str, description: str) -> CommandParser:
    """Return the parser of ``vhmpc <command>``."""
    return CommandParser(prog=f"vhmpc {command}", description=description)


def run_command(command: str, body: Callable[[list[str]], int], argv: list[str] | None = None) -> int:
    """Run a sub-command's body; bad input becomes one error line and exit status 2.

    ValueError (ConfigError and CliError included) and OSError (an unreadable file, an
    unwritable ``--out``) are reported as ``vhmpc <command>: error: <message>``; ``--help``
    returns its status instead of raising SystemExit.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(body(argv) or 0)
    except SystemExit as exc:  # argparse's --help
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else USAGE_ERROR)
    except (ValueError, OSError) as exc:
        print(f"vhmpc {command}: error: {_one_line(exc)}", file=sys.stderr)
        return USAGE_ERROR


# ---- arguments every command shares


def add_config_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE`` (default: the package's config/vhmpc.yaml)."""
    parser.add_argument(
        "--config", metavar="FILE", help="parameter file (ROS params YAML); default config/vhmpc.yaml"
    )


def add_mission_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--waypoints "x,y,z;..."`` and ``--final "x,y,z"`` (default: the config's mission)."""
    parser.add_argument(
        "--waypoints",
        metavar="X,Y,Z;...",
        help="interior waypoints [m], in order, separated by ';' (default: the config's mission)",
    )
    parser.add_argument(
        "--final", metavar="X,Y,Z", help="final rest point [m] (default: the config's mission)"
    )


def add_out_argument(parser: argparse.ArgumentParser, command: str) -> None:
    """Add ``--out DIR`` (default runs/<command>-<timestamp>/)."""
    parser.add_argument(
        "--out", metavar="DIR", help=f"output directory (default {RUNS_DIR}/{command}-<timestamp>/)"
    )


def load_config_arg(path: str | None) -> Config:
    """Load ``--config`` (None: the default file); raises ConfigError with the reason."""
    return load_config(path)


def int_in_range(lo: int, hi: int) -> Callable[[str], int]:
    """Return an argparse type accepting integers in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {value}")
        return value

    return parse


def nonnegative_float(text: str) -> float:
    """Parse a finite number >= 0 (an argparse type)."""
    value = _finite(text, "a number")
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """Parse a finite number (an argparse type)."""
    return _finite(text, "a number")


def positive_float(text: str) -> float:
    """Parse a finite number > 0 (an argparse type)."""
    value = _finite(text, "a number")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def parse_values(text: str, count: int, what: str) -> np.ndarray:
    """Parse ``count`` comma-separated finite numbers; raise CliError saying what is wrong."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != count:
        raise CliError(f"{what} needs {count} comma-separated numbers, got {len(parts)}")
    try:
        return np.array([_finite(p, "a number") for p in parts])
    except argparse.ArgumentTypeError as exc:
        raise CliError(f"{what}: {exc}") from None


# ---- points and missions


def parse_point(text: str, what: str = "point") -> np.ndarray:
    """Parse "x,y,z" into a finite (3,) array [m]; raise CliError saying what is wrong."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) == 1 and not parts[0]:
        raise CliError(f"{what} is empty; expected x,y,z")
    if len(parts) != 3:
        raise CliError(f"{what} {text.strip()!r} needs 3 coordinates x,y,z, got {len(parts)}")
    values = []
    for part in parts:
        try:
            values.append(_finite(part, "a number"))
        except argparse.ArgumentTypeError as exc:
            raise CliError(f"{what} {text.strip()!r}: {exc}") from None
    return np.array(values)


def parse_points(text: str, what: str = "waypoint") -> np.ndarray:
    """Parse "x,y,z;x,y,z;..." into a (n, 3) array [m], n >= 1."""
    if not text.strip():
        raise CliError(f"no {what} given; expected x,y,z;x,y,z;...")
    items = text.split(";")
    return np.vstack([parse_point(item, f"{what} {i + 1}") for i, item in enumerate(items)])


def mission_from_args(
    default: Mission, waypoints: str | None, final: str | None, start_m: np.ndarray | None = None
) -> Mission:
    """Return the mission of ``--waypoints``/``--final``, each defaulting to ``default``'s.

    Raises CliError on an empty, malformed or non-finite point, or when two consecutive
    points of start, waypoints, final point coincide.
    """
    wps = default.waypoints_m if waypoints is None else parse_points(waypoints, "waypoint")
    end = default.final_position_m if final is None else parse_point(final, "final point")
    mission = Mission(np.asarray(wps, float).reshape(-1, 3), np.asarray(end, float), default.final_yaw_rad)
    try:
        check_mission(mission, start_m)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return mission


# ---- output


def output_dir(out: str | None, command: str, now: datetime.datetime | None = None) -> Path:
    """Create and return ``--out``, or a fresh runs/<command>-<YYYYmmdd-HHMMSS>[-n]/."""
    if out is not None:
        path = Path(out)
        path.mkdir(parents=True, exist_ok=True)
        return path
    stamp = (now or datetime.datetime.now()).strftime("%Y%m%d-%H%M%S")
    base = RUNS_DIR / f"{command}-{stamp}"
    path, n = base, 1
    while True:
        try:
            path.mkdir(parents=True, exist_ok=False)
            return path
        except FileExistsError:
            n += 1
            path = base.with_name(f"{base.name}-{n}")


def solve_text(summary: dict[str, Any]) -> str:
    """Return the solve-time part of a run's summary line (warm statistics, cold solves apart)."""
    ms = summary["warm_solve_ms"]
    text = (
        f"solves: {summary['cycles']}, warm median {ms['median']:.1f} ms, p95 {ms['p95']:.1f}, "
        f"p99 {ms['p99']:.1f}, max {ms['max']:.1f}"
    )
    cold = summary["cold_solve_ms"]
    if cold:
        text += f"; cold {len(cold)}: " + ", ".join(f"{v:.0f}" for v in cold) + " ms"
    return text


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write a JSON summary (strict: NaN and infinity are refused) and return its path."""
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    return path


# ---- progress


class ProgressDisplay:
    """Show stages and solver iterations on stderr: a tqdm bar on a terminal, else plain lines.

    Implements the ``stage(name)`` / ``step(count, **info)`` protocol that long-running
    core functions report to (e.g. ``planning.PlanProgress``). A step that passes
    ``total=N`` counts ``count`` of ``N`` items done and shows the elapsed time and
    the ETA (from the mean time per item so far).
    """

    def __init__(
        self, prefix: str, stream: IO[str] | None = None, every: int = 50, enabled: bool = True
    ) -> None:
        self.prefix = prefix
        self.stream = sys.stderr if stream is None else stream
        self.every = max(1, int(every))
        self.enabled = enabled
        self._bar: Any = None
        self._stage = ""
        self._stage_start = time.monotonic()
        self._use_tqdm = enabled and _isatty(self.stream) and _tqdm() is not None

    def stage(self, name: str) -> None:
        """Start a stage (ends the previous one)."""
        self._finish_stage()
        self._stage = name
        self._stage_start = time.monotonic()
        if not self.enabled:
            return
        if self._use_tqdm:
            tqdm = _tqdm()
            self._bar = tqdm(
                desc=f"{self.prefix}: {name}",
                file=self.stream,
                leave=True,
                bar_format="{desc} {elapsed}{postfix}",
            )
        else:
            print(f"{self.prefix}: {name} ...", file=self.stream, flush=True)

    def step(self, count: int, **info: float) -> None:
        """Report iteration ``count`` of the current stage with named values (``total``: of how many)."""
        if not self.enabled:
            return
        total = info.pop("total", None)
        text = " ".join(f"{k}={v:.3g}" for k, v in info.items())
        if total is not None:
            self._count(count, int(total), text)
        elif self._bar is not None:
            self._bar.update(count + 1 - self._bar.n)
            self._bar.set_postfix_str(f"iteration {count} {text}", refresh=False)
        elif count % self.every == 0:
            print(f"{self.prefix}: {self._stage} iteration {count} {text}", file=self.stream, flush=True)

    def _count(self, done: int, total: int, text: str) -> None:
        if self._bar is not None:
            if self._bar.total != total:
                self._bar.total = total
                self._bar.bar_format = "{desc} {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}"
            self._bar.update(done - self._bar.n)
            if text:
                self._bar.set_postfix_str(text, refresh=False)
            self._bar.refresh()
        elif done % self.every == 0 or done == total:
            line = eta_text(done, total, time.monotonic() - self._stage_start)
            print(f"{self.prefix}: {self._stage} {line} {text}".rstrip(), file=self.stream, flush=True)

    def close(self) -> None:
        """End the display."""
        self._finish_stage()

    def _finish_stage(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> ProgressDisplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def eta_text(done: int, total: int, elapsed_s: float) -> str:
    """Return ``done/total, elapsed E s, ETA R s``, the ETA from the mean time per item so far."""
    if done <= 0:
        return f"{done}/{total}, elapsed {elapsed_s:.0f} s, ETA -"
    remaining_s = elapsed_s / done * max(total - done, 0)
    return f"{done}/{total}, elapsed {elapsed_s:.0f} s, ETA {remaining_s:.0f} s"


def _tqdm() -> Any:
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional: plain lines instead
        return None
    return tqdm


def _isatty(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _finite(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not {what}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text.strip()!r} is not finite")
    return value


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
