"""``formation sweep``: one scenario over many seeds, for success rates that mean something.

NOTES.md: distance-only potentials have local minima, so a claim of convergence must come
from many random starts. Each seed is a full ``formation sim`` run (recorded, then
analysed from its recording like any other run); the sweep collects the reports.
"""

from __future__ import annotations

import json
import tempfile
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from ..bus.scenario import read_scenario
from .report import analyse, report_dict
from .sim import run_sim


def run_seed(scenario_path: str, overrides: Sequence[str], seed: int, keep_dir: str | None) -> dict:
    """Run one seed and return its report as plain data (with the seed)."""
    sc, text = read_scenario(scenario_path, [*overrides, f"seed={seed}"])
    with tempfile.TemporaryDirectory(prefix="formation-sweep-") as tmp:
        run_dir = Path(keep_dir) / f"seed-{seed}" if keep_dir else Path(tmp)
        run_dir.mkdir(parents=True, exist_ok=True)
        run_sim(sc, run_dir / "run.mcap", source_text=text)
        return {"seed": seed, **report_dict(analyse(run_dir).report)}


def sweep(scenario_path: str, overrides: Sequence[str], seeds: Sequence[int], *, jobs: int = 2,
          keep_dir: Path | None = None, on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Reports of every seed, in seed order; ``on_done`` is called as each one finishes."""
    read_scenario(scenario_path, overrides)  # fail once, here, on a bad scenario
    keep = str(keep_dir) if keep_dir else None
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_seed, scenario_path, list(overrides), s, keep) for s in seeds]
        for fut in futures:
            row = fut.result()
            rows.append(row)
            if on_done:
                on_done(row)
    return rows


def summary(rows: list[dict]) -> dict:
    """Counts of each outcome and the share of runs that met their goal."""
    counts = Counter(r["outcome"] for r in rows)
    good = counts["formed"] + counts["reached"]
    return {"runs": len(rows), "outcomes": dict(counts), "success_rate": good / len(rows) if rows else None}


def write_sweep(rows: list[dict], path: Path) -> None:
    """Write every seed's report and the summary as JSON."""
    path.write_text(json.dumps({"summary": summary(rows), "runs": rows}, indent=2) + "\n")


def parse_seeds(text: str) -> list[int]:
    """``0-19`` or ``1,4,7`` or ``0-4,10`` to a list of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"--seeds {text!r}: expected ranges like 0-19 or lists like 1,4,7")
        if sep and int(hi) < int(lo):
            raise ValueError(f"--seeds {text!r}: range {part.strip()} runs backwards (give low-high, e.g. 2-5)")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return seeds
