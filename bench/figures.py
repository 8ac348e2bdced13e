"""Figures of one bench.json, written beside it: the solve-time distributions and the ratios.

- ``solve_times.png``: every method's warm solve times on one logarithmic axis, as
  empirical distribution functions (the fraction of solves faster than t) where
  bench.json carries the samples (``solve_ms_samples``), else its percentiles
  (median, p95, p99, max) as markers; the cycle period is marked.
- ``ratios.png``: the speed ratios of bench.json (how many times slower than
  vhmpc each baseline is, at the median) and the flight time over the reference.

Run on a stored result: ``python -m bench.figures bench/results/FILE.json --out DIR``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from vhmpc_ros.tools.plotting import new_figure, save_figure

PERCENTILES = (("median", 0.5), ("p95", 0.95), ("p99", 0.99), ("max", 1.0))
CYCLE_PERIOD_MS = 100.0  # delta t of config/vhmpc.yaml, the deadline of a solve


def _methods(record: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {name: m for name, m in record.get("methods", {}).items() if "error" not in m and "solve_ms" in m}


def solve_time_figure(record: dict[str, Any], path: Path, cycle_ms: float = CYCLE_PERIOD_MS) -> Path:
    """Write the solve-time distribution of every method on one log axis."""
    fig = new_figure(8.0, 4.5)
    ax = fig.add_subplot()
    for k, (name, m) in enumerate(_methods(record).items()):
        color = f"C{k}"
        samples = np.sort(np.asarray(m.get("solve_ms_samples", []), dtype=float))
        samples = samples[np.isfinite(samples) & (samples > 0)]
        if samples.size:
            fraction = np.arange(1, samples.size + 1) / samples.size
            ax.step(samples, fraction, where="post", color=color, label=f"{name} ({samples.size} solves)")
        else:
            s = m["solve_ms"]
            xs = [s[key] for key, _ in PERCENTILES]
            ax.plot(xs, [q for _, q in PERCENTILES], "o--", color=color, label=f"{name} (percentiles)")
    ax.axvline(cycle_ms, color="k", linestyle=":", linewidth=1.0, label=f"cycle period {cycle_ms:g} ms")
    ax.set_xscale("log")
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("warm solve time [ms]")
    ax.set_ylabel("fraction of solves at most this long")
    load = record.get("machine", {}).get("load_average_start")
    ax.set_title("Solve times per method" + (f" (load average at start {load[0]:.1f})" if load else ""))
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)


def ratios_figure(record: dict[str, Any], path: Path) -> Path:
    """Write the ratios of bench.json as bars (log scale), 1 marked."""
    ratios = {k: v for k, v in record.get("ratios", {}).items() if isinstance(v, (int, float)) and v > 0}
    fig = new_figure(8.0, 4.5)
    ax = fig.add_subplot()
    names = list(ratios)
    values = [ratios[n] for n in names]
    bars = ax.barh(range(len(names)), values, color=["C1" if v >= 1 else "C2" for v in values])
    for bar, v in zip(bars, values, strict=True):
        ax.text(bar.get_width(), bar.get_y() + bar.get_height() / 2, f" {v:.3g}", va="center", fontsize=8)
    ax.set_yticks(range(len(names)), [n.replace("_", " ") for n in names], fontsize=8)
    ax.axvline(1.0, color="k", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("ratio (log scale): baseline median solve time over vhmpc's; flight time over reference")
    ax.set_title("bench.json ratios")
    ax.grid(alpha=0.3, axis="x", which="both")
    return save_figure(fig, path)


def write_figures(record: dict[str, Any], out_dir: Path) -> list[Path]:
    """Write the bench figures of a record into out_dir; return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        solve_time_figure(record, out_dir / "solve_times.png"),
        ratios_figure(record, out_dir / "ratios.png"),
    ]


def main(argv: list[str] | None = None) -> int:
    """Draw the figures of a stored bench.json."""
    parser = argparse.ArgumentParser(prog="python -m bench.figures", description=__doc__.split("\n\n")[0])
    parser.add_argument("record", type=Path, help="a bench.json")
    parser.add_argument("--out", type=Path, help="directory for the figures (default: beside the record)")
    args = parser.parse_args(argv)
    record = json.loads(args.record.read_text())
    for path in write_figures(record, args.out or args.record.parent):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
