"""The paper's figures of a run as PNG files (Fig. 5-9), drawn from its recorded series alone."""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.cm import ScalarMappable  # noqa: E402
from matplotlib.collections import EllipseCollection, LineCollection  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from ...agent.controller import wrap_angle  # noqa: E402
from ...bus.scenario import Scenario  # noqa: E402
from .metrics import formation_errors, linked_pairs, lyapunov_rises, rise_summary  # noqa: E402
from .timeseries import RunSeries  # noqa: E402

DPI = 120
SNAPSHOTS = 6          # formation drawn at this many evenly spaced instants, first and last included
MAX_POINTS = 2000      # samples per line at most (lines are subsampled to this)
LEGEND_ROBOTS = 20     # robots named in a legend at most; a larger fleet's colours get a colour bar of robot numbers
MAX_ROBOT_LINES = 100  # robots drawn as lines at most; a larger fleet shows all its robots as a band behind them
DETAIL_ROBOTS = 5000   # a larger fleet's snapshots are its discs alone: links, ticks and edges would fill the picture
LOG_FLOOR = 1e-12      # relative floor of log-scale curves (fraction of their peak)


def robot_colors(n: int) -> list:
    """One colour per robot, the same in every figure (tab10, tab20 or a continuous map)."""
    if n <= 10:
        return [plt.get_cmap("tab10")(i) for i in range(n)]
    if n <= 20:
        return [plt.get_cmap("tab20")(i) for i in range(n)]
    return list(plt.get_cmap("turbo")(np.arange(n) / (n - 1)))


def robots_drawn(sc: Scenario) -> np.ndarray:
    """Indices of the robots drawn as lines: all of a small fleet, else MAX_ROBOT_LINES spread evenly over the
    robot numbers, the leader among them (a thousand lines, or a hundred thousand, show nothing one line does not)."""
    if sc.n <= MAX_ROBOT_LINES:
        return np.arange(sc.n)
    picked = np.linspace(0, sc.n - 1, MAX_ROBOT_LINES).round().astype(int)
    if sc.leader_index is not None:
        picked[np.abs(picked - sc.leader_index).argmin()] = sc.leader_index
    return np.unique(picked)


def _lines_note(sc: Scenario) -> str:
    """What the title says when not every robot has its line."""
    return "" if sc.n <= MAX_ROBOT_LINES else f" (lines: {MAX_ROBOT_LINES} of {sc.n:,} robots)"


def _robot_key(fig: Figure, ax: Axes, sc: Scenario) -> None:
    """For a fleet too large to name in a legend: a colour bar from robot number to colour (robot_colors)."""
    if sc.n > LEGEND_ROBOTS:
        fig.colorbar(ScalarMappable(Normalize(1, sc.n), cmap="turbo"), ax=ax, label="robot", fraction=0.04, pad=0.02)


def _robot_lines(fig: Figure, ax: Axes, t: np.ndarray, values: np.ndarray, sc: Scenario) -> None:
    """A (T, N) quantity over time t: a line per robot drawn (robots_drawn), behind them a band where all robots
    are (min..max) when not all have a line, and the legend or the colour bar that says which robot is which."""
    band = None
    if sc.n > MAX_ROBOT_LINES:
        band = ax.fill_between(t, np.nanmin(values, axis=1), np.nanmax(values, axis=1), color="0.85", lw=0,
                               zorder=1, label=f"all {sc.n:,} robots: min..max")
    colors, labels = robot_colors(sc.n), robot_labels(sc)
    for k in robots_drawn(sc):
        ax.plot(t, values[:, k], color=colors[k], lw=1.2, label=labels[k], zorder=2)
    if sc.n <= LEGEND_ROBOTS:
        ax.legend(loc="best", fontsize="small", ncol=max(1, sc.n // 5))
    elif band is not None:
        ax.legend(handles=[band], loc="best", fontsize="small")
    _robot_key(fig, ax, sc)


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
    fig, ax = _figure(f"{sc.name}: {title}{_lines_note(sc)}", "t [s]", ylabel)
    idx = _stride(series.t)
    _robot_lines(fig, ax, series.t[idx], values[idx], sc)
    ax.set_xlim(series.t[0], series.t[-1])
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


def _footprint(series: RunSeries, k: int) -> np.ndarray:
    """[xmin, ymin, xmax, ymax] of the formation at sample k: robot discs with their heading ticks."""
    reach = 2.0 * np.maximum(series.scenario.robot_param("radius"), 0.02)
    x, y = series.x[k], series.y[k]
    return np.array([(x - reach).min(), (y - reach).min(), (x + reach).max(), (y + reach).max()])


def snapshot_places(series: RunSeries) -> list[list[list[int]]]:
    """The formation snapshots (SNAPSHOTS instants, merged where it has not moved) grouped by the place they
    cover: per place, in time order, its groups of sample indices; one label and one set of links per place."""
    span = max(np.ptp(series.x), np.ptp(series.y), 1e-9)
    groups = _snapshots(series, tol=0.01 * span)
    return [[groups[n] for n in place] for place in _places([_footprint(series, g[-1]) for g in groups])]


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two [xmin, ymin, xmax, ymax] boxes overlap."""
    return bool(a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3])


def _places(boxes: list[np.ndarray]) -> list[list[int]]:
    """Box indices grouped into places: boxes that overlap, directly or through others, share a place."""
    places: list[list[int]] = []
    for n, box in enumerate(boxes):
        hit = [p for p in places if any(_overlap(box, boxes[m]) for m in p)]
        places = [p for p in places if p not in hit] + [sorted([n, *(m for p in hit for m in p)])]
    return sorted(places)


def _draw_snapshot(ax: Axes, series: RunSeries, k: int, links: tuple[np.ndarray, np.ndarray] | None,
                   colors: list, alpha: float) -> None:
    """The formation at sample k: grey links (if given), robot discs of their radius with a heading tick (a fleet of
    more than DETAIL_ROBOTS: a coloured dot for each robot)."""
    x, y, th = series.x[k], series.y[k], series.theta[k]
    if links is not None:
        i, j = links
        ax.add_collection(LineCollection(np.stack([np.c_[x[i], y[i]], np.c_[x[j], y[j]]], axis=1),
                                         colors="0.45", linewidths=0.7, alpha=alpha, zorder=2))
    if len(x) > DETAIL_ROBOTS:  # discs far below a pixel would not show: a dot of two pixels each
        ax.scatter(x, y, s=(2.0 * 72.0 / DPI) ** 2, c=colors, marker="s", linewidths=0, alpha=alpha, zorder=3)
        return
    radius = np.maximum(series.scenario.robot_param("radius"), 0.02)
    tick = 2.0 * radius
    heading = np.stack([np.c_[x, y], np.c_[x + tick * np.cos(th), y + tick * np.sin(th)]], axis=1)
    ax.add_collection(LineCollection(heading, colors="k", linewidths=1.0, alpha=alpha, zorder=4))
    diameter = 2.0 * np.broadcast_to(radius, x.shape)  # one collection: a patch per robot took minutes at 100,000
    ax.add_collection(EllipseCollection(diameter, diameter, np.zeros_like(x), units="xy", offsets=np.c_[x, y],
                                        offset_transform=ax.transData, facecolors=colors, edgecolors="k",
                                        linewidths=0.6, alpha=alpha, zorder=3))


def _unstack(ax: Axes, labels: list) -> None:
    """Move annotations up (in display space, limits and aspect final) until none touches an earlier one."""
    ax.autoscale_view()
    ax.apply_aspect()
    renderer = ax.figure.canvas.get_renderer()
    placed = []
    for label in labels:
        box = label.get_window_extent(renderer).padded(2.0)
        while any(box.overlaps(other) for other in placed):
            dx, dy = label.xyann
            label.xyann = (dx, dy + box.height * 72.0 / ax.figure.dpi)
            box = label.get_window_extent(renderer).padded(2.0)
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
    title = (f"{sc.name}: trajectories{_lines_note(sc)}"
             + (f"\n{textwrap.fill(sc.description, 70)}" if sc.description else ""))
    fig, ax = _figure(title, "x [m]", "y [m]", size=(8.5, 7.5))
    idx = _stride(series.t)
    drawn, named = robots_drawn(sc), sc.n <= LEGEND_ROBOTS
    labels = robot_labels(sc)
    for k in drawn:
        ax.plot(series.x[idx, k], series.y[idx, k], color=colors[k], lw=1.3, label=labels[k] if named else None,
                zorder=2.5)
    ax.plot(series.x[0, drawn], series.y[0, drawn], ls="none", marker="s", ms=11 if sc.n <= MAX_ROBOT_LINES else 4,
            mfc="none", mec="k", mew=1.0, zorder=5, label="start")
    links = linked_pairs(sc) if sc.n <= DETAIL_ROBOTS else (np.zeros(0, dtype=int), np.zeros(0, dtype=int))
    places = snapshot_places(series)
    t0, span = series.t[0], max(series.t[-1] - series.t[0], 1e-9)
    labels = []
    # Links only at the latest snapshot of a place: where formations overlap, one set of links reads.
    linked = [place[-1][-1] for place in places]
    for place in places:
        for group in place:
            k = group[-1]
            _draw_snapshot(ax, series, k, links if k in linked else None, colors,
                           alpha=0.4 + 0.6 * (series.t[k] - t0) / span)
        box = np.array([_footprint(series, group[-1]) for group in place])
        times = ", ".join(f"{series.t[m]:g}" for group in place for m in group)
        labels.append(ax.annotate(f"t = {times} s", ((box[:, 0].min() + box[:, 2].max()) / 2, box[:, 3].max()),
                                  xytext=(0, 3), textcoords="offset points", ha="center", va="bottom",
                                  fontsize="x-small", color="0.2", zorder=7,
                                  bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75}))
    if len(links[0]):
        ax.add_line(Line2D([], [], color="0.45", lw=0.7, label="links at t = "
                           + ", ".join(f"{series.t[k]:g}" for k in sorted(linked)) + " s"))
    _draw_world(ax, sc)
    ax.set_aspect("equal", adjustable="box")
    ax.margins(0.06)
    _unstack(ax, labels)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01 if named else 1.2, 1.0), fontsize="small", borderaxespad=0.0,
              ncol=1 + (sc.n + 4) // 16 if named else 1)
    _robot_key(fig, ax, sc)
    return _save(fig, path)


def relative_headings(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, N) headings relative to the group's circular mean, in (-pi, pi], and the (T,) mean itself.

    Headings that agree modulo 2 pi agree here (unwrapped, they differ by turns), and the
    lines do not jump at +-pi while the headings lie within pi of their mean.
    """
    mean = np.arctan2(np.sin(theta).mean(axis=1), np.cos(theta).mean(axis=1))
    return wrap_angle(theta - mean[:, None]), mean


def heading_spread(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T,) smallest arc that holds all headings (the largest pairwise difference while below pi), and the
    circular standard deviation sqrt(-2 ln R), R the mean resultant length: how far the headings are from agreeing."""
    ordered = np.sort(np.mod(theta, 2.0 * np.pi), axis=1)
    gaps = np.diff(ordered, axis=1, append=ordered[:, :1] + 2.0 * np.pi)
    resultant = np.hypot(np.sin(theta).mean(axis=1), np.cos(theta).mean(axis=1))
    return 2.0 * np.pi - gaps.max(axis=1), np.sqrt(-2.0 * np.log(np.clip(resultant, 1e-300, 1.0)))


def _orientations(series: RunSeries, path: Path) -> Path:
    """Fig. 8: each robot's heading relative to the group's circular mean, and the spread of the headings."""
    sc = series.scenario
    idx = _stride(series.t)
    t, theta = series.t[idx], series.theta[idx]
    rel, mean = relative_headings(theta)
    rel[1:][np.abs(np.diff(rel, axis=0)) > np.pi] = np.nan  # no vertical line where a heading wraps at +-pi
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(8.0, 6.5), dpi=DPI, height_ratios=[3, 2])
    top.set_title(f"{sc.name}: orientations (group's circular mean heading at the end: {mean[-1]:.3f} rad)"
                  f"{_lines_note(sc)}")
    _robot_lines(fig, top, t, rel, sc)
    top.set_ylabel("theta - mean [rad]")
    top.set_ylim(-np.pi * 1.05, np.pi * 1.05)
    top.set_yticks(np.pi * np.array([-1, -0.5, 0, 0.5, 1]), ["-pi", "-pi/2", "0", "pi/2", "pi"])
    arc, std = heading_spread(theta)
    for values, label in ((arc, "smallest arc holding all headings"), (std, "circular standard deviation")):
        bottom.plot(t, _positive(values), lw=1.3, label=f"{label} (end: {values[-1]:.2g} rad)")
    bottom.set_yscale("log")
    bottom.set_ylabel("spread [rad]")
    bottom.set_xlabel("t [s]")
    bottom.legend(loc="best", fontsize="small")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.set_xlim(t[0], t[-1])
    return _save(fig, path)


def _log_plot(t: np.ndarray, curves: dict[str, np.ndarray], ylabel: str, title: str, path: Path,
              threshold: float | None = None, dashed: tuple[str, ...] = ()) -> Path:
    """Scalar curves over time on a log y axis (those named in ``dashed`` as thin dashed lines on top),
    with an optional dashed threshold line."""
    fig, ax = _figure(title, "t [s]", ylabel)
    idx = _stride(t)
    for label, values in curves.items():
        style = {"ls": "--", "lw": 1.0, "color": "k", "zorder": 3} if label in dashed else {"lw": 1.3}
        ax.plot(t[idx], _positive(values)[idx], label=label, **style)
    if threshold is not None:
        ax.axhline(threshold, color="k", ls="--", lw=1.0, label=f"threshold {threshold:g} m")
    ax.set_yscale("log")
    ax.set_xlim(t[0], t[-1])
    ax.grid(True, which="minor", alpha=0.1)
    if len(curves) > 1 or threshold is not None:
        ax.legend(loc="best", fontsize="small")
    return _save(fig, path)


def make_plots(series: RunSeries, out_dir: Path, *, formation_error: np.ndarray | None = None,
               lyapunov: np.ndarray | None = None, progress: Callable[[str], None] | None = None) -> list[Path]:
    """Write the run's figures as PNG into out_dir (created) and return their paths.

    ``progress`` is told the name of each figure before it is drawn (about half a second each).
    """
    say = progress or (lambda name: None)
    sc = series.scenario
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    steps = len(series.t)
    if formation_error is None:
        formation_error = formation_errors(series)
    formation_error = np.asarray(formation_error, dtype=float)
    if formation_error.shape != (steps, 2):
        raise ValueError(f"formation_error must have shape ({steps}, 2), got {formation_error.shape}")
    say("trajectories.png")
    paths = [_trajectories(series, out_dir / "trajectories.png")]
    say("velocities.png")
    paths.append(_per_robot_plot(series, series.v, "v [m/s]", "forward velocities", out_dir / "velocities.png"))
    say("orientations.png")
    paths.append(_orientations(series, out_dir / "orientations.png"))
    say("formation_error.png")
    paths.append(_log_plot(series.t, {"max |q_ij|": formation_error[:, 0], "mean |q_ij|": formation_error[:, 1]},
                           "|q_ij| [m]", f"{sc.name}: formation error over linked pairs",
                           out_dir / "formation_error.png", threshold=sc.metrics.formation_threshold))
    if lyapunov is not None:
        lyapunov = np.asarray(lyapunov, dtype=float)
        if lyapunov.shape != (steps,):
            raise ValueError(f"lyapunov must have shape ({steps},), got {lyapunov.shape}")
        rises, max_rise = lyapunov_rises(lyapunov)
        note = f"\n{rise_summary(rises, max_rise)}" if rises else ""
        low = "lowest value so far"
        say("lyapunov.png")
        paths.append(_log_plot(series.t, {"W_trans": lyapunov, low: np.minimum.accumulate(lyapunov)},
                               "W_trans [J]", f"{sc.name}: translational Lyapunov function{note}",
                               out_dir / "lyapunov.png", dashed=(low,)))
    return paths
