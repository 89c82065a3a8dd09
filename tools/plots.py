"""The paper's figures of a run as PNG files (Fig. 5-9), drawn from its recorded series alone."""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from ..bus.scenario import Scenario  # noqa: E402
from .metrics import formation_errors, linked_pairs  # noqa: E402
from .timeseries import RunSeries  # noqa: E402

DPI = 120
SNAPSHOTS = 6          # formation drawn at this many evenly spaced instants, first and last included
MAX_POINTS = 2000      # samples per line at most (lines are subsampled to this)
LOG_FLOOR = 1e-12      # relative floor of log-scale curves (fraction of their peak)


def robot_colors(n: int) -> list:
    """One colour per robot, the same in every figure (tab10, tab20 or a continuous map)."""
    if n <= 10:
        return [plt.get_cmap("tab10")(i) for i in range(n)]
    if n <= 20:
        return [plt.get_cmap("tab20")(i) for i in range(n)]
    return [plt.get_cmap("turbo")(i / (n - 1)) for i in range(n)]


def robot_labels(sc: Scenario) -> list[str]:
    """Legend labels "robot 1".."robot N", the leader marked."""
    return [f"robot {i + 1}" + (" (leader)" if i == sc.leader_index else "") for i in range(sc.n)]


def _stride(t: np.ndarray) -> np.ndarray:
    """Indices that thin a series to about MAX_POINTS samples, keeping the last one."""
    idx = np.arange(0, len(t), max(1, len(t) // MAX_POINTS))
    return idx if idx[-1] == len(t) - 1 else np.append(idx, len(t) - 1)


def _positive(values: np.ndarray) -> np.ndarray:
    """Values clipped to a tiny positive floor relative to their peak, for a log axis."""
    peak = np.nanmax(values) if np.any(np.isfinite(values)) else 1.0
    return np.clip(values, max(peak * LOG_FLOOR, np.finfo(float).tiny), None)


def _figure(title: str, xlabel: str, ylabel: str, size: tuple[float, float] = (8.0, 4.5)) -> tuple[Figure, Axes]:
    """A figure with one labelled, gridded axes."""
    fig, ax = plt.subplots(figsize=size, dpi=DPI)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _save(fig: Figure, path: Path) -> Path:
    """Write the figure as PNG and close it."""
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _per_robot_plot(series: RunSeries, values: np.ndarray, ylabel: str, title: str, path: Path) -> Path:
    """One line per robot of a (T, N) quantity over time."""
    sc = series.scenario
    fig, ax = _figure(f"{sc.name}: {title}", "t [s]", ylabel)
    idx = _stride(series.t)
    for k, (color, label) in enumerate(zip(robot_colors(sc.n), robot_labels(sc))):
        ax.plot(series.t[idx], values[idx, k], color=color, lw=1.2, label=label)
    ax.set_xlim(series.t[0], series.t[-1])
    if sc.n <= 20:
        ax.legend(loc="best", fontsize="small", ncol=max(1, sc.n // 5))
    return _save(fig, path)


def _snapshots(series: RunSeries, tol: float) -> list[list[int]]:
    """Evenly spaced sample indices, grouped where the formation has not moved by more than tol."""
    groups: list[list[int]] = []
    p = series.positions
    for k in np.unique(np.linspace(0, len(series.t) - 1, SNAPSHOTS).round().astype(int)):
        if groups and np.abs(p[k] - p[groups[-1][0]]).max() <= tol:
            groups[-1].append(int(k))
        else:
            groups.append([int(k)])
    return groups


def _draw_snapshot(ax: Axes, series: RunSeries, k: int, links: tuple[np.ndarray, np.ndarray],
                   colors: list, alpha: float) -> None:
    """The formation at sample k: grey links, robot discs of their radius with a heading tick."""
    x, y, th = series.x[k], series.y[k], series.theta[k]
    i, j = links
    ax.add_collection(LineCollection(np.stack([np.c_[x[i], y[i]], np.c_[x[j], y[j]]], axis=1),
                                     colors="0.45", linewidths=0.7, alpha=alpha, zorder=2))
    radius = np.maximum(series.scenario.robot_param("radius"), 0.02)
    tick = 2.0 * radius
    ax.add_collection(LineCollection(np.stack([np.c_[x, y], np.c_[x + tick * np.cos(th), y + tick * np.sin(th)]], axis=1),
                                     colors="k", linewidths=1.0, alpha=alpha, zorder=4))
    for xi, yi, ri, ci in zip(x, y, radius, colors):
        ax.add_patch(Circle((xi, yi), ri, facecolor=ci, edgecolor="k", lw=0.6, alpha=alpha, zorder=3))


def _unstack(ax: Axes, labels: list) -> None:
    """Move annotations up (in display space, limits and aspect final) until none overlaps an earlier one."""
    ax.autoscale_view()
    ax.apply_aspect()
    renderer = ax.figure.canvas.get_renderer()
    placed = []
    for label in labels:
        box = label.get_window_extent(renderer)
        while any(box.overlaps(other) for other in placed):
            dx, dy = label.xyann
            label.xyann = (dx, dy + 2.0 + box.height * 72.0 / ax.figure.dpi)
            box = label.get_window_extent(renderer)
        placed.append(box)


def _draw_world(ax: Axes, sc: Scenario) -> None:
    """Obstacles (filled, with a dashed d_safe margin) and the target (star and tolerance circle)."""
    for n, ob in enumerate(sc.obstacles):
        ax.add_patch(Circle(ob.center, ob.radius, facecolor="0.55", edgecolor="0.3", zorder=1,
                            label="obstacle" if n == 0 else None))
        if sc.gains.d_safe > 0:
            ax.add_patch(Circle(ob.center, ob.radius + sc.gains.d_safe, fill=False, ls="--", ec="0.4", lw=0.8,
                                zorder=1, label="obstacle + d_safe" if n == 0 else None))
    if sc.target is not None:
        ax.plot(*sc.target.position, marker="*", ms=16, color="gold", mec="k", ls="none", zorder=6, label="target")
        ax.add_patch(Circle(sc.target.position, sc.target.tolerance, fill=False, ec="k", lw=0.8, zorder=6))


def _trajectories(series: RunSeries, path: Path) -> Path:
    """Fig. 5/6/9: trajectories, formation snapshots, obstacles and target."""
    sc = series.scenario
    colors = robot_colors(sc.n)
    title = f"{sc.name}: trajectories" + (f"\n{textwrap.fill(sc.description, 70)}" if sc.description else "")
    fig, ax = _figure(title, "x [m]", "y [m]", size=(8.5, 7.5))
    idx = _stride(series.t)
    for k, (color, label) in enumerate(zip(colors, robot_labels(sc))):
        ax.plot(series.x[idx, k], series.y[idx, k], color=color, lw=1.3, label=label, zorder=2.5)
    ax.plot(series.x[0], series.y[0], ls="none", marker="s", ms=11, mfc="none", mec="k", mew=1.0,
            zorder=5, label="start")
    links = linked_pairs(sc)
    span = max(np.ptp(series.x), np.ptp(series.y), 1e-9)
    groups = _snapshots(series, tol=0.01 * span)
    labels = []
    for n, group in enumerate(groups):
        k = group[0]
        _draw_snapshot(ax, series, k, links, colors, alpha=0.4 + 0.6 * n / max(len(groups) - 1, 1))
        labels.append(ax.annotate("t = " + ", ".join(f"{series.t[m]:g}" for m in group) + " s",
                                  (series.x[k].mean(), series.y[k].max()), xytext=(0, 8), textcoords="offset points",
                                  ha="center", va="bottom", fontsize="x-small", color="0.2", zorder=7))
    _draw_world(ax, sc)
    ax.set_aspect("equal", adjustable="box")
    ax.margins(0.06)
    _unstack(ax, labels)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", borderaxespad=0.0,
              ncol=1 + (sc.n + 4) // 16)
    return _save(fig, path)


def _log_plot(t: np.ndarray, curves: dict[str, np.ndarray], ylabel: str, title: str, path: Path,
              threshold: float | None = None) -> Path:
    """Scalar curves over time on a log y axis, with an optional dashed threshold line."""
    fig, ax = _figure(title, "t [s]", ylabel)
    idx = _stride(t)
    for label, values in curves.items():
        ax.plot(t[idx], _positive(values)[idx], lw=1.3, label=label)
    if threshold is not None:
        ax.axhline(threshold, color="k", ls="--", lw=1.0, label=f"threshold {threshold:g} m")
    ax.set_yscale("log")
    ax.set_xlim(t[0], t[-1])
    ax.grid(True, which="minor", alpha=0.1)
    if len(curves) > 1 or threshold is not None:
        ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def make_plots(series: RunSeries, out_dir: Path, *, formation_error: np.ndarray | None = None,
               lyapunov: np.ndarray | None = None) -> list[Path]:
    """Write the run's figures as PNG into out_dir (created) and return their paths."""
    sc = series.scenario
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = len(series.t)
    if formation_error is None:
        formation_error = formation_errors(series)
    formation_error = np.asarray(formation_error, dtype=float)
    if formation_error.shape != (steps, 2):
        raise ValueError(f"formation_error must have shape ({steps}, 2), got {formation_error.shape}")
    paths = [
        _trajectories(series, out_dir / "trajectories.png"),
        _per_robot_plot(series, series.v, "v [m/s]", "forward velocities", out_dir / "velocities.png"),
        _per_robot_plot(series, np.unwrap(series.theta, axis=0), "theta [rad]", "orientations",
                        out_dir / "orientations.png"),
        _log_plot(series.t, {"max |q_ij|": formation_error[:, 0], "mean |q_ij|": formation_error[:, 1]},
                  "|q_ij| [m]", f"{sc.name}: formation error over linked pairs", out_dir / "formation_error.png",
                  threshold=sc.metrics.formation_threshold),
    ]
    if lyapunov is not None:
        lyapunov = np.asarray(lyapunov, dtype=float)
        if lyapunov.shape != (steps,):
            raise ValueError(f"lyapunov must have shape ({steps},), got {lyapunov.shape}")
        paths.append(_log_plot(series.t, {"W_trans": lyapunov}, "W_trans [J]",
                               f"{sc.name}: translational Lyapunov function", out_dir / "lyapunov.png"))
    return paths
