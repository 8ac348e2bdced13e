"""Figures of a closed-loop run (thesis Fig. 4.2-4.7 style), written as PNG files.

Each figure is a ``matplotlib.figure.Figure`` on its own Agg canvas
(``plotting.new_figure``): no pyplot, so no global backend is chosen at import.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vhmpc_ros.tools.plotting import new_figure, save_figure
from vhmpc_ros.tools.simulation import SimResult, active_waypoint_error


def _sphere(ax, centre: np.ndarray, radius: float) -> None:
    u, v = np.mgrid[0 : 2 * np.pi : 16j, 0 : np.pi : 8j]
    ax.plot_wireframe(
        centre[0] + radius * np.cos(u) * np.sin(v),
        centre[1] + radius * np.sin(u) * np.sin(v),
        centre[2] + radius * np.cos(v),
        color="tab:red",
        linewidth=0.4,
        alpha=0.5,
    )


def path_3d(result: SimResult, rho_m: float, path: Path) -> Path:
    """Write the 3D path with the waypoints and their tolerance spheres."""
    fig = new_figure(7, 6)
    ax = fig.add_subplot(projection="3d")
    p = result.states[:, 0:3]
    ax.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:blue", label="flown path")
    targets = result.mission.targets()
    for k, c in enumerate(targets):
        _sphere(ax, c, rho_m)
        ax.text(c[0], c[1], c[2], f" {k + 1}" if k < len(targets) - 1 else " final")
    ax.scatter(*targets.T, color="tab:red", s=12, label=f"waypoints (rho = {rho_m} m)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend(loc="upper left")
    ax.set_title(f"Closed loop ({result.horizon_mode} horizon)")
    return save_figure(fig, path)


def waypoint_error(result: SimResult, rho_m: float, path: Path) -> Path:
    """Write the distance to the active waypoint against time (Fig. 4.2-4.7)."""
    t, dist, idx = active_waypoint_error(result)
    fig = new_figure(8, 4)
    ax = fig.subplots()
    for k in np.unique(idx):
        sel = idx == k
        ax.plot(t[sel], dist[sel], label=f"to target {k + 1}")
    ax.axhline(rho_m, color="k", linestyle="--", linewidth=0.8, label="rho")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error to the active target [m]")
    ax.legend()
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def cost_and_horizon(result: SimResult, path: Path) -> Path:
    """Write J* and T* per cycle."""
    rep = [r for r in result.reports if r.status is not None]
    t = np.array([r.time_s for r in rep])
    fig = new_figure(8, 5)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    a1.plot(t, [r.cost for r in rep], ".-", markersize=3)
    a1.set_ylabel("J* [s]")
    a2.plot(t, [r.horizon_s for r in rep], ".-", markersize=3, color="tab:green")
    a2.set_ylabel("T* [s]")
    a2.set_xlabel("t [s]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
    fb = [r.time_s for r in rep if r.fallback]
    if fb:
        a1.plot(fb, np.interp(fb, t, np.nan_to_num([r.cost for r in rep])), "rx", label="fallback")
        a1.legend()
    return save_figure(fig, path)


def inputs(result: SimResult, path: Path) -> Path:
    """Write the commanded thrust and torques."""
    t, u = result.command_times_s, result.commands
    fig = new_figure(8, 5)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    a1.plot(t, u[:, 0])
    a1.set_ylabel("Fz [N]")
    for i, name in enumerate(("tau_x", "tau_y", "tau_z"), start=1):
        a2.plot(t, u[:, i], label=name)
    a2.set_ylabel("torque [N m]")
    a2.set_xlabel("t [s]")
    a2.legend()
    for a in (a1, a2):
        a.grid(alpha=0.3)
    return save_figure(fig, path)


def solve_times(result: SimResult, path: Path) -> Path:
    """Write the wall time of each solve against the cycle period."""
    rep = [r for r in result.reports if r.status is not None]
    fig = new_figure(8, 3.5)
    ax = fig.subplots()
    ax.plot([r.time_s for r in rep], [r.solve_time_s * 1e3 for r in rep], ".", markersize=4)
    ax.axhline(result.cycle_period_s * 1e3, color="r", linestyle="--", linewidth=0.8, label="cycle period")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("solve time [ms]")
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return save_figure(fig, path)


def write_all(result: SimResult, rho_m: float, out_dir: Path) -> list[Path]:
    """Write every closed-loop figure into out_dir; return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        path_3d(result, rho_m, out_dir / "path_3d.png"),
        waypoint_error(result, rho_m, out_dir / "waypoint_error.png"),
        cost_and_horizon(result, out_dir / "cost_horizon.png"),
        inputs(result, out_dir / "inputs.png"),
        solve_times(result, out_dir / "solve_times.png"),
    ]
