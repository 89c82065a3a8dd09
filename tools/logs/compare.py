"""``formation compare A B``: two recordings' trajectories step by step, and their reports side by side.

Both runs are read and analysed from their recordings alone (``report.analyse``) and
aligned on the plant steps they have in common. Per robot: position difference (max,
mean, final, and when the max occurs) and the largest wrapped heading difference. The
numeric report fields are listed as A, B and B - A.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ...agent.controller import wrap_angle
from .report import Analysis, analyse, fmt, report_dict
from ..tables import Table


class CompareError(ValueError):
    """Two recordings that cannot be compared step by step; the message says why."""


@dataclass(frozen=True)
class RobotDiff:
    """How far robot ``robot`` of B is from robot ``robot`` of A over the common steps."""

    robot: int
    max_position: float       # m
    mean_position: float
    final_position: float
    time_of_max: float        # s (A's clock)
    max_heading: float        # rad, wrapped to [0, pi]


@dataclass(frozen=True)
class Comparison:
    """Everything ``formation compare`` shows, with both analyses for the figure."""

    a: Analysis
    b: Analysis
    path_a: str
    path_b: str
    steps: np.ndarray         # common plant steps
    t: np.ndarray             # their times in A
    distance: np.ndarray      # (T, N) position difference, m
    robots: list[RobotDiff]
    notes: list[str]

    @property
    def max_position(self) -> float:
        """Largest position difference of any robot at any common step, m."""
        return max(r.max_position for r in self.robots)

    def metrics(self) -> dict[str, dict]:
        """Every report key (runtime aside) as A, B and, for numbers, B - A."""
        ra, rb = report_dict(self.a.report), report_dict(self.b.report)
        out = {}
        for key, va in ra.items():
            if key == "runtime":
                continue
            vb = rb[key]
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (va, vb))
            out[key] = {"a": va, "b": vb, "delta": vb - va if numeric else None}
        return out

    def as_dict(self, tolerance: float | None = None) -> dict:
        """Plain data for ``--json``."""
        out = {
            "a": self.path_a, "b": self.path_b, "common_steps": len(self.steps),
            "first_step": int(self.steps[0]), "last_step": int(self.steps[-1]), "notes": self.notes,
            "max_position_difference": self.max_position,
            "robots": [asdict(r) for r in self.robots], "metrics": self.metrics(),
        }
        if tolerance is not None:
            out["tolerance"] = tolerance
            out["within_tolerance"] = self.max_position <= tolerance
        return out


def compare_runs(a: str | Path, b: str | Path) -> Comparison:
    """Analyse two recordings and difference them on their common steps."""
    an, bn = analyse(a), analyse(b)
    sa, sb = an.series, bn.series
    if sa.scenario.n != sb.scenario.n:
        raise CompareError(f"cannot compare: {a} has {sa.scenario.n} robots, {b} has {sb.scenario.n}")
    notes = []
    if sa.scenario.dt != sb.scenario.dt:
        notes.append(f"dt differs (A {sa.scenario.dt:g} s, B {sb.scenario.dt:g} s): steps are aligned by number, "
                     "so the same step is a different time")
    steps, ia, ib = np.intersect1d(sa.step, sb.step, assume_unique=True, return_indices=True)
    if len(steps) == 0:
        raise CompareError(f"cannot compare: no common steps (A {sa.step[0]}..{sa.step[-1]}, "
                           f"B {sb.step[0]}..{sb.step[-1]})")
    if len(steps) != len(sa.step) or len(steps) != len(sb.step):
        notes.append(f"steps differ (A {len(sa.step)} steps {sa.step[0]}..{sa.step[-1]}, B {len(sb.step)} steps "
                     f"{sb.step[0]}..{sb.step[-1]}): compared on the {len(steps)} common steps")
    distance = np.hypot(sa.x[ia] - sb.x[ib], sa.y[ia] - sb.y[ib])
    heading = np.abs(wrap_angle(sb.theta[ib] - sa.theta[ia]))
    t = sa.t[ia]
    robots = []
    for k in range(sa.scenario.n):
        d = distance[:, k]
        worst = int(np.argmax(d))
        robots.append(RobotDiff(robot=k + 1, max_position=float(d[worst]), mean_position=float(d.mean()),
                                final_position=float(d[-1]), time_of_max=float(t[worst]),
                                max_heading=float(heading[:, k].max())))
    return Comparison(an, bn, str(a), str(b), steps, t, distance, robots, notes)


def robot_table(c: Comparison) -> Table:
    """Per-robot trajectory differences as a rich table."""
    table = Table(title=f"compare: {c.path_a} (A) vs {c.path_b} (B), {len(c.steps)} common steps")
    for col in ["robot", "max |dr| m", "mean |dr| m", "final |dr| m", "t of max s", "max |dtheta| rad"]:
        table.add_column(col, justify="right")
    for r in c.robots:
        table.add_row(str(r.robot), fmt(r.max_position), fmt(r.mean_position), fmt(r.final_position),
                      fmt(r.time_of_max), fmt(r.max_heading))
    return table


def metrics_table(c: Comparison) -> Table:
    """The two reports side by side with B - A as a rich table."""
    table = Table(title="report: A, B, B - A")
    for col, justify in [("key", "left"), ("A", "right"), ("B", "right"), ("B - A", "right")]:
        table.add_column(col, justify=justify)
    for key, row in c.metrics().items():
        style = "yellow" if row["a"] != row["b"] else None
        table.add_row(key, fmt(row["a"]), fmt(row["b"]), fmt(row["delta"]), style=style)
    return table


def compare_figure(c: Comparison, path: Path) -> Path:
    """Trajectories of A (solid) and B (dashed) per robot, and each robot's position difference over time."""
    from .plots import DPI, _draw_world, _save, _stride, robot_colors, robot_labels, plt

    sa, sb = c.a.series, c.b.series
    sc = sa.scenario
    fig, (ax, ad) = plt.subplots(1, 2, figsize=(14.0, 6.0), dpi=DPI)
    colors, labels = robot_colors(sc.n), robot_labels(sc)
    ia, ib = _stride(sa.t), _stride(sb.t)
    for k, (color, label) in enumerate(zip(colors, labels)):
        ax.plot(sa.x[ia, k], sa.y[ia, k], color=color, lw=1.3, label=label)
        ax.plot(sb.x[ib, k], sb.y[ib, k], color=color, lw=1.3, ls="--")
    ax.plot([], [], color="k", lw=1.3, label="A")
    ax.plot([], [], color="k", lw=1.3, ls="--", label="B")
    _draw_world(ax, sc)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("trajectories: A solid, B dashed")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if sc.n <= 20:
        ax.legend(loc="best", fontsize="x-small", ncol=1 + sc.n // 10)
    idx = _stride(c.t)
    for k, (color, label) in enumerate(zip(colors, labels)):
        ad.plot(c.t[idx], c.distance[idx, k], color=color, lw=1.2, label=label)
    ad.set_title("position difference |r_B - r_A|")
    ad.set_xlabel("t [s]")
    ad.set_ylabel("|dr| [m]")
    ad.grid(True, alpha=0.3)
    ad.set_xlim(c.t[0], c.t[-1])
    if sc.n <= 20:
        ad.legend(loc="best", fontsize="small", ncol=1 + sc.n // 10)
    fig.suptitle(f"{Path(c.path_a).name} (A) vs {Path(c.path_b).name} (B)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(fig, path)
