"""Time two small pieces of the controller: building a mission's NLPs, and the decayed deviation.

    .venv/bin/python -m bench.micro --out runs/micro.json

- ``prepare_s``: ``VhMpc.prepare()`` for the thesis mission from nothing, and
  again for a second mission that reuses the first one's NLPs (``reuse_solvers``);
- ``decay_ms``: ``TrackingFeedback.decay`` over the 9 nodes of a first phase,
  against the ``scipy.linalg.expm`` per node it replaced (same result).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def time_prepare() -> dict[str, float]:
    """Return the build time of the thesis mission's NLPs, fresh and reused [s]."""
    from vhmpc_ros.core.controller import VhMpc
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    first = VhMpc(cfg, cfg.mission)
    start = time.perf_counter()
    first.prepare()
    fresh = time.perf_counter() - start
    second = VhMpc(cfg, cfg.mission)
    start = time.perf_counter()
    second.reuse_solvers(first)
    second.prepare()
    reused = time.perf_counter() - start
    return {"fresh": fresh, "reused": reused, "nlps": float(len(first.problems))}


def time_decay(repeats: int) -> dict[str, float]:
    """Return the mean time of one decay over 9 nodes, by eigen-decomposition and by expm [ms]."""
    from scipy.linalg import expm

    from vhmpc_ros.core.feedback import TrackingFeedback, yaw_frame_error
    from vhmpc_ros.core.params import load_config

    cfg = load_config()
    fb = TrackingFeedback(cfg.vehicle, cfg.limits)
    rng = np.random.default_rng(0)
    x_ref = np.zeros(12)
    x = rng.normal(size=12) * 0.1
    x[8] = 0.0
    times = np.linspace(0.0, 1.5, 9)

    def by_expm() -> np.ndarray:
        err = -yaw_frame_error(x_ref, x)
        return np.array([expm(fb.closed_loop * t) @ err for t in times])

    out: dict[str, float] = {}
    for name, fn in (("eigen", lambda: fb.decay(x_ref, x, times)), ("expm", by_expm)):
        fn()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        out[name] = (time.perf_counter() - start) / repeats * 1e3
    out["max_difference"] = float(np.max(np.abs(fb.decay(x_ref, x, times)[0] - by_expm())))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run both timings, print them and write the JSON."""
    parser = argparse.ArgumentParser(prog="bench.micro", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--repeats", type=int, default=1000)
    args = parser.parse_args(argv)
    record: dict[str, Any] = {"prepare_s": time_prepare(), "decay_ms": time_decay(args.repeats)}
    print(json.dumps(record, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
