"""Figures of trajectories and their checks, as small composable matplotlib pieces.

Figures are built with ``matplotlib.figure.Figure`` on an Agg canvas (no pyplot,
no display, no global state), so the functions are safe in tests and in worker
threads. Pieces that draw on an axes (``plot_path_3d``, ``plot_points_3d``,
``plot_spheres_3d``, ``plot_series``, ``plot_phase_polynomials``,
``plot_phase_nodes``, ``mark_times``) combine into whole figures
(``trajectory_3d_figure``, ``hamiltonian_figure``, ``phase_series_figure``);
``write_plan_figures`` writes the set of thesis Fig. 3.1-3.6.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vhmpc_ros.core.lgl import barycentric_weights, interpolate
from vhmpc_ros.core.trajectory import Trajectory

DPI = 120
POSITION_LABELS = ("x [m]", "y [m]", "z [m]")
ANGLE_LABELS = ("roll phi [rad]", "pitch theta [rad]", "yaw psi [rad]")
TORQUE_LABELS = ("tau_x [N m]", "tau_y [N m]", "tau_z [N m]")
COSTATE_LABELS = tuple(
    f"lambda_{name}" for name in ("px", "py", "pz", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
)


# ---- figures and files


def new_figure(width_in: float = 8.0, height_in: float = 5.0) -> Figure:
    """Return an empty figure on an Agg canvas."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def new_axes_3d(fig: Figure) -> Any:
    """Add and return one 3D axes filling the figure."""
    return fig.add_subplot(projection="3d")


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write the figure as a PNG and return its path."""
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


# ---- 3D pieces


def plot_path_3d(ax: Any, positions_m: np.ndarray, label: str = "trajectory", **style: Any) -> None:
    """Draw a path through positions (M, 3) [m]."""
    p = np.asarray(positions_m, float)
    ax.plot(p[:, 0], p[:, 1], p[:, 2], label=label, **style)


def plot_points_3d(
    ax: Any,
    points_m: np.ndarray,
    label: str = "waypoints",
    annotate: Sequence[str] | None = None,
    **style: Any,
) -> None:
    """Mark points (n, 3) [m], optionally writing a text beside each."""
    p = np.asarray(points_m, float).reshape(-1, 3)
    style = {"marker": "o", "s": 40, "depthshade": False, **style}
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], label=label, **style)
    for text, q in zip(annotate or (), p):
        ax.text(q[0], q[1], q[2], f"  {text}", fontsize=8)


def plot_spheres_3d(
    ax: Any, centers_m: np.ndarray, radius_m: float, label: str | None = "tolerance", **style: Any
) -> None:
    """Draw wireframe spheres of radius_m [m] around centers (n, 3), e.g. the waypoint tolerance."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    style = {"color": "0.5", "linewidth": 0.4, "alpha": 0.6, **style}
    for i, c in enumerate(np.asarray(centers_m, float).reshape(-1, 3)):
        ax.plot_wireframe(
            c[0] + radius_m * np.cos(u) * np.sin(v),
            c[1] + radius_m * np.sin(u) * np.sin(v),
            c[2] + radius_m * np.cos(v),
            label=label if i == 0 else None,
            **style,
        )


def set_equal_aspect_3d(ax: Any, points_m: np.ndarray) -> None:
    """Give the 3D axes equal scales on x, y, z around the given points."""
    p = np.asarray(points_m, float).reshape(-1, 3)
    lo, hi = p.min(axis=0), p.max(axis=0)
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3 * max(float(np.max(hi - lo)), 1.0)))


# ---- time-series pieces


def plot_series(
    ax: Axes, t_s: np.ndarray, values: np.ndarray, labels: Sequence[str] | None = None, **style: Any
) -> list[Any]:
    """Draw columns of values (M,) or (M, c) against time [s]; return the lines."""
    v = np.asarray(values, float).reshape(len(t_s), -1)
    lines = []
    for j in range(v.shape[1]):
        label = labels[j] if labels is not None else None
        lines.extend(ax.plot(t_s, v[:, j], label=label, **style))
    return lines


def mark_times(ax: Axes, times_s: np.ndarray, label: str | None = "knots", **style: Any) -> None:
    """Draw vertical lines at given times, e.g. the knots between phases."""
    style = {"color": "0.6", "linestyle": ":", "linewidth": 0.8, **style}
    for i, t in enumerate(np.asarray(times_s, float)):
        ax.axvline(t, label=label if i == 0 else None, **style)


def phase_samples(
    traj: Trajectory, table: np.ndarray, per_phase: int = 60
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return, per phase, (times (m,), values (m, c)) of its polynomial, ends included.

    Parameters
    ----------
    traj : Trajectory
    table : (K, N+1, c) array
        Node values, e.g. ``traj.states`` or ``traj.controls``.
    per_phase : int
        Samples per phase.
    """
    tau = traj.tau
    weights = barycentric_weights(tau)
    knots = traj.knot_times_s
    out = []
    for k in range(traj.n_phases):
        sigma = np.linspace(-1.0, 1.0, per_phase)
        t = knots[k] + 0.5 * (sigma + 1.0) * traj.durations_s[k]
        out.append((t, interpolate(tau, table[k], sigma, weights=weights)))
    return out


def plot_phase_polynomials(
    ax: Axes,
    traj: Trajectory,
    table: np.ndarray,
    column: int,
    label: str | None = None,
    per_phase: int = 60,
    **style: Any,
) -> Any:
    """Draw one column of a node table as each phase's polynomial (jumps at knots kept)."""
    line = None
    for t, v in phase_samples(traj, table, per_phase):
        if line is None:
            (line,) = ax.plot(t, v[:, column], label=label, **style)
            style = {**style, "color": line.get_color()}
        else:
            ax.plot(t, v[:, column], **style)
    return line


def plot_phase_nodes(
    ax: Axes, node_times_s: np.ndarray, values: np.ndarray, label: str | None = "LGL nodes", **style: Any
) -> None:
    """Mark node values (K, N+1) at their times (K, N+1)."""
    style = {"marker": "o", "s": 12, "zorder": 3, **style}
    ax.scatter(np.ravel(node_times_s), np.ravel(values), label=label, **style)


# ---- whole figures


def trajectory_3d_figure(
    traj: Trajectory,
    waypoints_m: np.ndarray,
    final_m: np.ndarray,
    tolerance_m: float | None = None,
    title: str = "Optimal trajectory",
) -> Figure:
    """Return the 3D path with its LGL nodes, start, waypoints and final point (thesis Fig. 3.1)."""
    fig = new_figure(7.0, 6.0)
    ax = new_axes_3d(fig)
    _, xs, _ = traj.sample(80)
    plot_path_3d(ax, xs[:, 0:3], label="trajectory")
    nodes = traj.states[:, :, 0:3].reshape(-1, 3)
    plot_points_3d(ax, nodes, label="LGL nodes", s=6, marker=".", color="k")
    wps = np.asarray(waypoints_m, float).reshape(-1, 3)
    plot_points_3d(ax, wps, label="waypoints", annotate=[str(i + 1) for i in range(len(wps))], color="C3")
    plot_points_3d(ax, traj.states[0, 0, 0:3], label="start", marker="s", color="C2")
    plot_points_3d(ax, final_m, label="final", marker="*", s=90, color="C1")
    if tolerance_m is not None:
        plot_spheres_3d(ax, np.vstack([wps, np.reshape(final_m, (1, 3))]), tolerance_m)
    set_equal_aspect_3d(ax, np.vstack([xs[:, 0:3], wps]))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return fig


def hamiltonian_figure(traj: Trajectory, hamiltonian: np.ndarray, title: str = "Hamiltonian") -> Figure:
    """Return H at the nodes of each phase against time, knots marked (thesis Fig. 3.2)."""
    fig = new_figure()
    ax = fig.add_subplot()
    times = traj.node_times_s()
    for k in range(traj.n_phases):
        ax.plot(times[k], hamiltonian[k], marker="o", markersize=3, label=f"phase {k + 1}")
    mark_times(ax, traj.knot_times_s[1:-1])
    ax.axhline(0.0, color="k", linewidth=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("H = L + lambda' f")
    ax.set_title(title)
    ax.legend(fontsize=8, ncols=2)
    return fig


def costates_figure(traj: Trajectory, costates: np.ndarray, title: str = "Costates") -> Figure:
    """Return the 12 costates at the nodes of each phase, one panel per state, knots marked."""
    fig = new_figure(12.0, 9.0)
    axes = fig.subplots(4, 3, sharex=True).ravel()
    times = traj.node_times_s()
    for i, ax in enumerate(axes):
        for k in range(traj.n_phases):
            ax.plot(times[k], costates[k, :, i], marker="o", markersize=2, color=f"C{k % 10}")
        mark_times(ax, traj.knot_times_s[1:-1], label=None)
        ax.set_ylabel(COSTATE_LABELS[i], fontsize=8)
    for ax in axes[-3:]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    return fig


def phase_series_figure(
    traj: Trajectory,
    table: np.ndarray,
    columns: Sequence[int],
    labels: Sequence[str],
    title: str,
    bounds: Sequence[tuple[float, float] | None] | None = None,
    nodes: bool = True,
) -> Figure:
    """Return one panel per column of a node table: each phase's polynomial, nodes and knots.

    Parameters
    ----------
    traj : Trajectory
    table : (K, N+1, c) array
        ``traj.states`` or ``traj.controls`` (or any table on the same nodes).
    columns, labels : which columns to draw and their axis labels.
    title : figure title.
    bounds : per column, (lower, upper) drawn as dashed lines, or None.
    nodes : mark the LGL node values.
    """
    fig = new_figure(8.0, 2.2 * len(columns) + 0.6)
    axes = fig.subplots(len(columns), 1, sharex=True, squeeze=False)[:, 0]
    times = traj.node_times_s()
    for i, (ax, col, label) in enumerate(zip(axes, columns, labels)):
        plot_phase_polynomials(ax, traj, table, col, label="polynomial")
        if nodes:
            plot_phase_nodes(ax, times, table[:, :, col], color="k")
        mark_times(ax, traj.knot_times_s[1:-1])
        bound = bounds[i] if bounds is not None else None
        if bound is not None:
            for b in bound:
                ax.axhline(b, color="C3", linestyle="--", linewidth=0.8)
        ax.set_ylabel(label)
    axes[0].set_title(title)
    axes[0].legend(fontsize=8, loc="best")
    axes[-1].set_xlabel("t [s]")
    return fig


def write_plan_figures(
    traj: Trajectory,
    hamiltonian: np.ndarray | None,
    waypoints_m: np.ndarray,
    final_m: np.ndarray,
    out_dir: str | Path,
    tolerance_m: float | None = None,
    input_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    tilt_max_rad: float | None = None,
    costates: np.ndarray | None = None,
) -> dict[str, Path]:
    """Write the thesis Fig. 3.1-3.6 set for one plan; return {name: path}.

    Files: trajectory_3d, hamiltonian and costates (when given), thrust, torques,
    positions, angles (.png).
    """
    out_dir = Path(out_dir)
    lo, hi = input_bounds if input_bounds is not None else (None, None)
    tilt = (-tilt_max_rad, tilt_max_rad) if tilt_max_rad is not None else None

    def bound(j: int) -> tuple[float, float] | None:
        return (float(lo[j]), float(hi[j])) if lo is not None else None

    figures: dict[str, Figure] = {
        "trajectory_3d": trajectory_3d_figure(traj, waypoints_m, final_m, tolerance_m),
        "thrust": phase_series_figure(traj, traj.controls, [0], ["Fz [N]"], "Thrust", [bound(0)]),
        "torques": phase_series_figure(
            traj, traj.controls, [1, 2, 3], TORQUE_LABELS, "Torques", [bound(1), bound(2), bound(3)]
        ),
        "positions": phase_series_figure(traj, traj.states, [0, 1, 2], POSITION_LABELS, "Positions"),
        "angles": phase_series_figure(
            traj, traj.states, [6, 7, 8], ANGLE_LABELS, "Euler angles", [tilt, tilt, None]
        ),
    }
    if hamiltonian is not None and np.size(hamiltonian):
        figures["hamiltonian"] = hamiltonian_figure(traj, hamiltonian)
    if costates is not None and np.size(costates):
        figures["costates"] = costates_figure(traj, costates)
    return {name: save_figure(fig, out_dir / f"{name}.png") for name, fig in figures.items()}
