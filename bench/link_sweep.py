"""The thesis mission over a slow, lossy link in simulated time: delay x loss, with and without stamps.

Runs :func:`vhmpc_ros.tools.link_sim.fly_over_link` (deterministic: simulated time, no
solve budget) over a grid and writes a JSON with every flight and the table of
completion, flight time and fallbacks, e.g.::

    .venv/bin/python -m bench.link_sweep --out bench/results/link-sweep.json
    .venv/bin/python -m bench.link_sweep --delays-ms 50 --losses 0 --no-compensation
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path
from typing import Any


def _fly(args: tuple[float, float, int, bool, float]) -> dict[str, Any]:
    from vhmpc_ros.core.params import load_config
    from vhmpc_ros.tools.link_sim import fly_over_link
    from vhmpc_ros.tools.netlink import LinkSpec

    delay_ms, loss, seed, compensate, max_time_s = args
    cfg = load_config()
    start = time.perf_counter()
    result = fly_over_link(cfg, cfg.mission, LinkSpec(delay_ms * 1e-3, loss, seed), compensate, max_time_s)
    result["wall_time_s"] = time.perf_counter() - start
    return result


def table(flights: list[dict[str, Any]]) -> str:
    """Return the Markdown table: delay x loss -> completion, flight time, fallbacks."""
    lines = [
        "| one-way delay | loss each way | stamps | completed | flight time [s] | fallbacks "
        "| waypoints passed |",
        "|---|---|---|---|---|---|---|",
    ]
    for f in flights:
        t = "-" if f["flight_time_s"] is None else f"{f['flight_time_s']:.2f}"
        lines.append(
            f"| {f['delay_ms']:g} ms | {100 * f['loss']:g} % | {'yes' if f['compensate'] else 'no'} | "
            f"{'yes' if f['success'] else 'NO'} | {t} | {f['fallbacks']} | {f['waypoints_passed']}/4 |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; return 0."""
    p = argparse.ArgumentParser(prog="python -m bench.link_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--delays-ms", default="0,20,50,100")
    p.add_argument("--losses", default="0,0.05,0.1")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-compensation", action="store_true", help="also fly each case without the stamps")
    p.add_argument("--max-time-s", type=float, default=40.0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("bench/results/link-sweep.json"))
    args = p.parse_args(argv)
    delays = [float(v) for v in args.delays_ms.split(",")]
    losses = [float(v) for v in args.losses.split(",")]
    modes = (True, False) if args.no_compensation else (True,)
    tasks = [(d, loss, args.seed, c, args.max_time_s) for d in delays for loss in losses for c in modes]
    load_start = list(os.getloadavg())
    context = multiprocessing.get_context("spawn")
    from vhmpc_ros.tools.cli_common import eta_text

    start = time.monotonic()
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool:
        futures = [pool.submit(_fly, task) for task in tasks]
        for done, _ in enumerate(concurrent.futures.as_completed(futures), start=1):
            print(f"link sweep: {eta_text(done, len(tasks), time.monotonic() - start)}", flush=True)
        flights = [f.result() for f in futures]
    summary = {
        "command": "python -m bench.link_sweep " + " ".join(argv if argv is not None else sys.argv[1:]),
        "load_average_start": load_start,
        "load_average_end": list(os.getloadavg()),
        "flights": flights,
        "table": table(flights),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    print(summary["table"])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
