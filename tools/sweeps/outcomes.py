"""What a sweep says of each start and of all of them: the result class, the kind of minimum, rates with intervals.

A run's report (tools.logs.metrics) says how it ended; a sweep classifies it so that failures of
one kind can be counted and re-run: ``contact`` whenever robots overlapped (whatever else
happened: a formation reached through a collision is not a success), else ``formed`` /
``reached``, ``local_minimum`` (at rest with the goal not met; its kind: ``swap a-b`` when
robots a and b stand in each other's places, else ``other``) or ``not_settled``.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from ...bus.scenario import Scenario
from ...plant.energy import link_errors, linked_pairs
from ..logs.metrics import Report

RESULTS = ("formed", "reached", "local_minimum", "contact", "not_settled")
SUCCESS = ("formed", "reached")
SWAP_GAIN = 0.6  # a swap: with the two robots exchanged, the largest link error is at most this share of the real one
Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def result_of(report: Report) -> str:
    """The sweep's class of one run: contact first, then the report's outcome (reached_not_formed is a minimum)."""
    if report.contacts:
        return "contact"
    if report.outcome in ("formed", "reached", "not_settled"):
        return report.outcome
    return "local_minimum"


def minimum_kind(sc: Scenario, final_positions: np.ndarray) -> str:
    """``swap a-b`` (1-based) if exchanging robots a and b cuts the largest link error to SWAP_GAIN of it, else ``other``.

    Where the formation's symmetry makes several exchanges equally good (the star's
    reflection: 2-3 is 4-5 mirrored), all are named: ``swap 2-3 / 4-5``.
    """
    i, j = linked_pairs(sc)
    if not len(i):
        return "other"
    d = sc.pair_terms(i, j)[0]
    pos = np.asarray(final_positions, dtype=float)[None]
    now = float(link_errors(pos, i, j, d).max())
    errors = {}
    for a in range(sc.n):
        for b in range(a + 1, sc.n):
            order = np.arange(sc.n)
            order[[a, b]] = b, a
            errors[(a, b)] = float(link_errors(pos[:, order], i, j, d).max())
    best = min(errors.values(), default=now)
    if best > SWAP_GAIN * now:
        return "other"
    ties = [pair for pair, err in errors.items() if err <= best + 1e-9 * max(now, 1.0)]
    return "swap " + " / ".join(f"{a + 1}-{b + 1}" for a, b in ties)


def classify(report: Report, sc: Scenario, final_positions: np.ndarray) -> dict:
    """``result`` and, for a local minimum, its ``minimum`` kind (None otherwise)."""
    result = result_of(report)
    return {"result": result, "minimum": minimum_kind(sc, final_positions) if result == "local_minimum" else None}


def wilson(successes: int, runs: int, z: float = Z95) -> tuple[float, float] | None:
    """Wilson score interval of a success rate (95 % by default): right at 0 % and 100 %, unlike the normal one."""
    if runs <= 0:
        return None
    p = successes / runs
    centre = (p + z * z / (2 * runs)) / (1 + z * z / runs)
    half = z * math.sqrt(p * (1 - p) / runs + z * z / (4 * runs * runs)) / (1 + z * z / runs)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exactly 0 and 1 at the ends, not a rounding off them
    return lo, 1.0 if successes == runs else min(1.0, centre + half)


def summary(rows: list[dict]) -> dict:
    """Counts per result and per kind of minimum, the success rate with its 95 % interval, and the seeds of each failure."""
    results = Counter(r["result"] for r in rows)
    good = sum(results[k] for k in SUCCESS)
    seeds: dict[str, list[int]] = {}
    for r in rows:
        if r["result"] not in SUCCESS:
            key = r["result"] if r["minimum"] is None else f"local_minimum: {r['minimum']}"
            seeds.setdefault(key, []).append(r["seed"])
    interval = wilson(good, len(rows))
    return {
        "runs": len(rows),
        "results": {k: results[k] for k in RESULTS if results[k]},
        "outcomes": dict(Counter(r["outcome"] for r in rows)),
        "minima": dict(Counter(r["minimum"] for r in rows if r["minimum"] is not None)),
        "contacts": sum(1 for r in rows if r["contacts"]),
        "success_rate": good / len(rows) if rows else None,
        "success_interval_95": list(interval) if interval else None,
        "failed_seeds": {k: sorted(v) for k, v in sorted(seeds.items())},
    }
