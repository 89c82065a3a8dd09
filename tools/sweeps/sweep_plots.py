"""A sweep's figures as PNG: where the starts were and how each ended, how long forming took, a grid's success rates."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import msgspec  # noqa: E402
import numpy as np  # noqa: E402

from ...bus.scenario import Scenario  # noqa: E402
from .outcomes import RESULTS  # noqa: E402

DPI = 120
COLORS = {"formed": "tab:green", "reached": "tab:blue", "local_minimum": "tab:orange", "contact": "tab:red",
          "not_settled": "tab:gray"}
MAX_PANELS = 10  # robots whose starts get a panel of their own


def starts_map(sc: Scenario, rows: list[dict], path: Path) -> Path:
    """Each robot's start of every seed, coloured by how that seed's run ended (one panel per robot)."""
    starts = {r["seed"]: msgspec.structs.replace(sc, seed=r["seed"]).initial_poses()[:, :2] for r in rows}
    panels = min(sc.n, MAX_PANELS)
    cols = min(panels, 5)
    rows_n = -(-panels // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(3.2 * cols, 3.2 * rows_n + 0.6), squeeze=False, sharex=True,
                             sharey=True)
    for k in range(rows_n * cols):
        ax = axes.flat[k]
        if k >= panels:
            ax.set_visible(False)
            continue
        for result in RESULTS:
            mine = [starts[r["seed"]][k] for r in rows if r["result"] == result]
            if mine:
                xy = np.array(mine)
                ax.scatter(xy[:, 0], xy[:, 1], s=9, color=COLORS[result], label=f"{result} ({len(mine)})")
        ax.set_title(f"robot {k + 1}" + (" (leader)" if k == sc.leader_index else ""), fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8)
    fig.suptitle(f"{sc.name}: starts of {len(rows)} seeds by result", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def time_to_form(rows: list[dict], path: Path, title: str) -> Path:
    """Histograms of time_to_form (formed runs) and time_to_reach (runs that reached the target)."""
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for key, label in (("time_to_form", "time to form"), ("time_to_reach", "time to reach")):
        values = [r[key] for r in rows if r["result"] in ("formed", "reached") and r.get(key) is not None]
        if values:
            ax.hist(values, bins=30, alpha=0.6, label=f"{label} ({len(values)} runs)")
    ax.set_xlabel("s")
    ax.set_ylabel("runs")
    ax.set_title(title, fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no run succeeded", ha="center", va="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def grid_heatmap(axes: list[tuple[str, list]], points: list[dict], path: Path, title: str) -> Path | None:
    """Success rate over a grid of one or two parameters (None for more: the table says it)."""
    if len(axes) > 2:
        return None
    (ykey, yvals), (xkey, xvals) = (("", [""]), axes[0]) if len(axes) == 1 else (axes[0], axes[1])
    rate = np.array([p["summary"]["success_rate"] for p in points], dtype=float).reshape(len(yvals), len(xvals))
    fig, ax = plt.subplots(figsize=(1.1 * len(xvals) + 2.5, 0.8 * len(yvals) + 1.8))
    im = ax.imshow(rate, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    for (a, b), v in np.ndenumerate(rate):
        ax.text(b, a, f"{v:.0%}", ha="center", va="center", color="white" if v < 0.6 else "black", fontsize=9)
    ax.set_xticks(range(len(xvals)), [str(v) for v in xvals])
    ax.set_yticks(range(len(yvals)), [str(v) for v in yvals])
    ax.set_xlabel(xkey)
    ax.set_ylabel(ykey)
    ax.set_title(title, fontsize=10)
    fig.colorbar(im, ax=ax, label="success rate")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
