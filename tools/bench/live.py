"""Bench item ``live``: realtime runs with ``--live`` and a subscribed client against runs without."""

from __future__ import annotations


import numpy as np


from .common import Figure, cpu_per_step, _median_by_key
from .lockstep import LockstepBench


class LiveBench(LockstepBench):
    """The suite with item live."""

    def item_live(self) -> None:
        """Realtime 5 agents with and without ``--live`` (a client subscribed to every channel), alternating."""
        n, duration = 5, self._steps(60.0, 5.0)
        pairs = self._steps(2, 1)
        plain, live = [], []
        for k in range(pairs):
            of = f" ({k + 1} of {pairs})" if pairs > 1 else ""
            self.progress("live", f"formation run --mode realtime, {n} agents, {duration:g} s{of}")
            plain.append(self._launch(n, "realtime", duration, f"live-without{k}"))
            self.progress("live", f"formation run --mode realtime --live + a client, {n} agents, {duration:g} s{of}")
            live.append(self._launch(n, "realtime", duration, f"live-with{k}", live=True))

        def share(run: dict) -> float:
            st = run["stats"]
            return sum(r.missed for r in st.robots) / max(1, n * st.steps)

        with_live = float(np.mean([share(r) for r in live]))
        without = float(np.mean([share(r) for r in plain]))
        over = "over 60 s" if duration >= 60 else f"over 60 s (measured over {duration:g} s)"
        self.figures.append(Figure(
            "live", f"missed 5 ms deadlines with --live, {n} agents", with_live * 100, "%",
            "the same runs without --live", without * 100, ratio=with_live / without if without else None,
            goal=f"no more than without (or < 0.1 % {over})", met=with_live <= max(without, 0.001),
            detail={"pairs": pairs, "with_all": [share(r) * 100 for r in live],
                    "without_all": [share(r) * 100 for r in plain],
                    "messages_received": [sum(r["live"].values()) for r in live],
                    "topics_received": [len(r["live"]) for r in live]}))
        live_cpu = [cpu_per_step(r["cpu_s"], r["stats"].steps) for r in live]
        plain_cpu = [cpu_per_step(r["cpu_s"], r["stats"].steps) for r in plain]
        viewer = float(np.median([c.get("live", float("nan")) for c in live_cpu]))
        total = float(np.median([c["total"] for c in plain_cpu]))
        self.figures.append(Figure(
            "live", f"live view CPU per step, {n} agents", viewer, "ms",
            "the whole run's CPU per step without --live", total,
            detail={"with_live_by_process": _median_by_key(live_cpu),
                    "without_by_process": _median_by_key(plain_cpu)}))
