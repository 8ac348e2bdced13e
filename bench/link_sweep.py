"""The thesis mission over a slow, lossy link: delay x loss, in simulated time or over the real link.

Simulated time (the default) runs :func:`vhmpc_ros.tools.link_sim.fly_over_link`
(deterministic: no solve budget, the machine's load does not matter) over the grid.
``--real`` flies ``vhmpc demo --two-hosts`` in real time for each cell: two network
namespaces joined by the userspace link of :mod:`vhmpc_ros.tools.netlink` (root), real
DDS, the default solve budget; between the cells it flies the single-host ``vhmpc demo``
as the reference under the same load. ``--beyond-ms`` adds delays past what the stamps
cover, to show how the planner stops. Writes a JSON with every flight (and the load
average around each), the Markdown table and a figure beside the JSON, e.g.::

    .venv/bin/python -m bench.link_sweep --out bench/results/link-sweep.json
    .venv/bin/python -m bench.link_sweep --delays-ms 50 --losses 0 --no-compensation
    sudo nice -n 10 .venv/bin/python -m bench.link_sweep --real --beyond-ms 200,400 \\
        --out bench/results/link-sweep-real.json
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REAL_STOP_MARGIN_S = 120.0  # beyond a demo's flight timeout: start-up, teardown, figures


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


# ---- over the real link


def _demo_argv(delay_ms: float | None, loss: float, seed: int, timeout_s: float, out: Path) -> list[str]:
    """Return the ``vhmpc demo`` command of one flight (None delay: the single-host loopback)."""
    vhmpc = str(Path(sys.executable).with_name("vhmpc"))
    argv = [vhmpc, "demo", "--timeout-s", f"{timeout_s:g}", "--out", str(out)]
    if delay_ms is not None:
        argv += ["--two-hosts", "--link-delay-ms", f"{delay_ms:g}", "--link-loss", f"{loss:g}"]
        argv += ["--link-seed", str(seed)]
    return argv


def stop_reason(summary: dict[str, Any]) -> str | None:
    """Return why a flight did not complete, from what the planner and plant said (None if it did)."""
    if summary.get("success"):
        return None
    # The plant's failsafe holds every vehicle before its first setpoint: that says nothing.
    said = [w for w in summary.get("warnings", []) if "no setpoint yet" not in w["message"]]
    stopped = [w for w in said if w["node"] == "planner" and "not commanding" in w["message"]]
    passed = sum(1 for w in summary["waypoints"] if w["passed"])
    where = f"{passed}/{len(summary['waypoints'])} waypoints passed"
    if not summary.get("mission_started", True):
        why = stopped[0]["message"] if stopped else "no plan"
        return f"mission never started: planner: {why}"
    last = stopped[-1] if stopped else (said[-1] if said else None)
    said_last = f"; last said: {last['node']}: {last['message']}" if last else ""
    return f"{'timed out' if summary.get('timed_out') else 'not completed'}, {where}{said_last}"


def fly_real(delay_ms: float | None, loss: float, seed: int, timeout_s: float, out: Path) -> dict[str, Any]:
    """Fly one realtime demo (over the link, or on one host when delay_ms is None); return its record."""
    argv = _demo_argv(delay_ms, loss, seed, timeout_s, out)
    load_start = list(os.getloadavg())
    start = time.monotonic()
    env = dict(os.environ)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    try:
        done = subprocess.run(
            argv, capture_output=True, text=True, timeout=timeout_s + REAL_STOP_MARGIN_S, env=env
        )
        code, tail = done.returncode, (done.stdout + done.stderr)[-2000:]
    except subprocess.TimeoutExpired as exc:
        code, tail = None, f"killed after {exc.timeout:g} s"
    record: dict[str, Any] = {
        "delay_ms": delay_ms,
        "loss": loss if delay_ms is not None else None,
        "seed": seed,
        "loopback": delay_ms is None,
        "command": " ".join(argv),
        "exit_code": code,
        "wall_time_s": time.monotonic() - start,
        "load_average_start": load_start,
        "load_average_end": list(os.getloadavg()),
    }
    path = out / "sim.json"
    if not path.exists():
        return {**record, "success": False, "flight_time_s": None, "stop_reason": f"no sim.json: {tail}"}
    s = json.loads(path.read_text())
    link = s.get("link") or {}
    record.update({
        "success": bool(s["success"]),
        "flight_time_s": s["flight_time_s"] if s["success"] else None,
        "timed_out": s.get("timed_out"),
        "waypoints_passed": sum(1 for w in s["waypoints"] if w["passed"]),
        "final_passed": s["final"]["passed"],
        "final_error_m": s["final_error_m"],
        "final_speed_mps": s["final_speed_mps"],
        "max_tilt_rad": s.get("max_tilt_rad"),
        "final_tilt_rad": s.get("final_tilt_rad"),
        "cycles": s["cycles"],
        "fallbacks": s["fallbacks"],
        "deadline_misses": s["deadline_misses"],
        "warm_solve_ms_median": (s.get("warm_solve_ms") or {}).get("median"),
        "plant_failsafe_engagements": s.get("plant_failsafe_engagements"),
        "plant_setpoint_losses": s.get("plant_setpoint_losses"),
        "frames_forwarded": link.get("forwarded"),
        "frames_dropped": link.get("dropped"),
        "link": link or None,
        "warnings": s.get("warnings", [])[:8],
        "stop_reason": stop_reason(s),
    })  # fmt: skip
    return record


def real_table(flights: list[dict[str, Any]], reference_s: float | None) -> str:
    """Return the Markdown table of realtime flights (flight time also over the loopback reference)."""
    lines = [
        "| one-way delay | loss each way | completed | flight time [s] | / loopback | fallbacks / cycles "
        "| plant failsafe | max tilt [rad] | end: distance [m], speed [m/s] | frames forwarded / dropped "
        "| load (1 min) | why not completed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in flights:
        where = "loopback (one host)" if f["loopback"] else f"{f['delay_ms']:g} ms"
        loss = "-" if f["loopback"] else f"{100 * f['loss']:g} %"
        t = f.get("flight_time_s")
        ratio = "-" if t is None or not reference_s else f"{t / reference_s:.3f}"
        frames = (
            "-" if f.get("frames_forwarded") is None else f"{f['frames_forwarded']} / {f['frames_dropped']}"
        )
        lines.append(
            f"| {where} | {loss} | {'yes' if f['success'] else 'NO'} | {'-' if t is None else f'{t:.2f}'} "
            f"| {ratio} | {f.get('fallbacks', '-')} / {f.get('cycles', '-')} "
            f"| {f.get('plant_failsafe_engagements', '-')} | {_num(f.get('max_tilt_rad'))} "
            f"| {_num(f.get('final_error_m'), 1)}, {_num(f.get('final_speed_mps'))} "
            f"| {frames} | {f['load_average_start'][0]:.1f} "
            f"| {f.get('stop_reason') or ''} |"
        )
    return "\n".join(lines)


def _num(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def reference_time_s(flights: list[dict[str, Any]]) -> float | None:
    """Return the median flight time of the completed loopback flights (None if none completed)."""
    times = [f["flight_time_s"] for f in flights if f["loopback"] and f["success"]]
    return statistics.median(times) if times else None


def figure(
    flights: list[dict[str, Any]],
    reference_s: float | None,
    path: Path,
    title: str,
    reference: str = "loopback",
) -> Path:
    """Draw flight time over one-way delay, one line per loss; failures marked at the top; save path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    linked = [f for f in flights if not f.get("loopback")]
    done = [f["flight_time_s"] for f in linked if f["success"]]
    top = max(done + ([reference_s] if reference_s else []), default=10.0) * 1.15
    for k, loss in enumerate(sorted({f["loss"] for f in linked})):
        row = sorted((f for f in linked if f["loss"] == loss), key=lambda f: f["delay_ms"])
        ok = [f for f in row if f["success"]]
        (line,) = ax.plot([f["delay_ms"] for f in ok], [f["flight_time_s"] for f in ok], "o-",
                          label=f"loss {100 * loss:g} % each way")  # fmt: skip
        failed = [f["delay_ms"] for f in row if not f["success"]]
        if failed:
            top_k = top * (1.0 - 0.03 * k)  # one row per loss, so coinciding failures stay visible
            ax.plot(failed, [top_k] * len(failed), "x", color=line.get_color(), markersize=10, mew=2)
    if reference_s:
        ax.axhline(reference_s, color="k", lw=1, ls="--", label=f"{reference} {reference_s:.2f} s")
        ax.axhspan(reference_s, 1.1 * reference_s, color="0.85", label=f"within 10 % of {reference}")
    ax.set_xlabel("one-way delay [ms]")
    ax.set_ylabel("flight time [s] (x: not completed)")
    ax.set_ylim(0, top * 1.05)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_real(args: argparse.Namespace, delays: list[float], losses: list[float]) -> dict[str, Any]:
    """Fly the realtime grid over the link, with loopback references between the cells."""
    from vhmpc_ros.tools.cli_common import eta_text
    from vhmpc_ros.tools.netlink import can_create_namespaces

    reason = can_create_namespaces()
    if reason is not None:
        raise SystemExit(f"link sweep --real: {reason}")
    grid = [(d, p) for d in delays for p in losses]
    cells: list[tuple[float | None, float]] = list(grid)
    cells += [(float(d), 0.0) for d in args.beyond_ms.split(",") if d.strip()]
    plan: list[tuple[float | None, float]] = [(None, 0.0)]
    for k, cell in enumerate(cells, start=1):
        plan.append(cell)
        if k % args.loopback_every == 0 or k == len(cells):
            plan.append((None, 0.0))
    flights_dir = args.flights_dir or Path("runs") / args.out.stem  # figures and logs: not for the repo
    start = time.monotonic()
    flights = []
    for k, (delay, loss) in enumerate(plan):
        name = "loopback" if delay is None else f"{delay:g}ms-{loss:g}"
        beyond = delay is not None and (delay, loss) not in grid
        timeout_s = args.beyond_timeout_s if beyond else args.timeout_s
        flights.append(fly_real(delay, loss, args.seed, timeout_s, flights_dir / f"{k:02d}-{name}"))
        f = flights[-1]
        outcome = "completed" if f["success"] else f"NOT completed ({f['stop_reason']})"
        print(f"link sweep: {name}: {outcome}; {eta_text(k + 1, len(plan), time.monotonic() - start)}",
              flush=True)  # fmt: skip
    return {"flights": flights, "flights_dir": str(flights_dir)}


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; return 0."""
    p = argparse.ArgumentParser(prog="python -m bench.link_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--delays-ms", default="0,20,50,100")
    p.add_argument("--losses", default="0,0.05,0.1")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-compensation", action="store_true", help="also fly each case without the stamps")
    p.add_argument("--max-time-s", type=float, default=40.0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--real", action="store_true", help="realtime demos over the emulated link (root)")
    p.add_argument("--beyond-ms", default="", help="--real: further delays at 0 loss (e.g. 200,400)")
    p.add_argument("--loopback-every", type=int, default=4, help="--real: a loopback flight after N cells")
    p.add_argument("--timeout-s", type=float, default=60.0, help="--real: wall time allowed per flight")
    p.add_argument("--beyond-timeout-s", type=float, default=30.0, help="--real: the same for --beyond-ms")
    p.add_argument("--flights-dir", type=Path, help="--real: each demo's output (default runs/<out stem>)")
    p.add_argument("--out", type=Path, default=Path("bench/results/link-sweep.json"))
    args = p.parse_args(argv)
    delays = [float(v) for v in args.delays_ms.split(",")]
    losses = [float(v) for v in args.losses.split(",")]
    load_start = list(os.getloadavg())
    command = "python -m bench.link_sweep " + " ".join(argv if argv is not None else sys.argv[1:])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.real:
        result = run_real(args, delays, losses)
        flights = result["flights"]
        reference = reference_time_s(flights)
        text = real_table(flights, reference)
        summary: dict[str, Any] = {
            "command": command,
            "mode": "realtime over the emulated link (real DDS), nodes at the demo's default settings",
            "cpu_count": os.cpu_count(),
            "load_average_start": load_start,
            "load_average_end": list(os.getloadavg()),
            "loopback_reference_s": reference,
            **result,
            "table": text,
        }
        loads = [f["load_average_start"][0] for f in flights]
        title = f"realtime over the emulated link, load average {min(loads):.1f}-{max(loads):.1f}"
        title += f" on {os.cpu_count()} cores"
    else:
        modes = (True, False) if args.no_compensation else (True,)
        tasks = [(d, loss, args.seed, c, args.max_time_s) for d in delays for loss in losses for c in modes]
        context = multiprocessing.get_context("spawn")
        from vhmpc_ros.tools.cli_common import eta_text

        start = time.monotonic()
        with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool:
            futures = [pool.submit(_fly, task) for task in tasks]
            for done, _ in enumerate(concurrent.futures.as_completed(futures), start=1):
                print(f"link sweep: {eta_text(done, len(tasks), time.monotonic() - start)}", flush=True)
            flights = [f.result() for f in futures]
        text = table(flights)
        summary = {
            "command": command,
            "load_average_start": load_start,
            "load_average_end": list(os.getloadavg()),
            "flights": flights,
            "table": text,
        }
        reference = next((f["flight_time_s"] for f in flights if f["delay_ms"] == 0 and f["loss"] == 0), None)
        flights = [{**f, "loopback": False} for f in flights if f["compensate"]]
        title = "simulated time (deterministic), with the stamps"
    png = figure(
        flights, reference, args.out.with_suffix(".png"), title, "loopback" if args.real else "0 ms, 0 %"
    )
    summary["figure"] = png.name
    args.out.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    print(text)
    print(f"wrote {args.out} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
