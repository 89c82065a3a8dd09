"""Counting rejected input per kind, and saying so without flooding the log.

Every process that takes input from outside (perceptions, CAN frames, recorded messages)
rejects what is invalid and goes on. The first rejection of each kind is logged at once
with its detail; after that, at most one summary line per ``interval`` says how many of
each kind followed. The counts travel in status messages and recordings.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable


class Rejections:
    """Per-kind counts of rejected input with a rate-limited log (thread-safe)."""

    def __init__(self, logger: logging.Logger, what: str, *, interval: float = 10.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log, self.what, self.interval, self.clock = logger, what, interval, clock
        self.counts: Counter[str] = Counter()
        self._pending: Counter[str] = Counter()
        self._last = clock()
        self._lock = threading.Lock()

    def reject(self, kind: str, detail: str) -> None:
        """Count one rejection of ``kind``; log it if it is the first of its kind, else maybe a summary."""
        with self._lock:
            first = kind not in self.counts
            self.counts[kind] += 1
            if first:
                self.log.warning("%s: rejected (%s): %s", self.what, kind, detail)
                return
            self._pending[kind] += 1
            if self.clock() - self._last >= self.interval:
                self._summary()

    def flush(self) -> None:
        """Log what was counted since the last line (call at shutdown)."""
        with self._lock:
            self._summary()

    def _summary(self) -> None:
        now = self.clock()
        if self._pending:
            kinds = ", ".join(f"{k} {n}" for k, n in sorted(self._pending.items()))
            self.log.warning("%s: %d more rejected in the last %.0f s (%s); totals %s", self.what,
                             sum(self._pending.values()), now - self._last, kinds, dict(sorted(self.counts.items())))
            self._pending.clear()
        self._last = now

    def as_dict(self) -> dict[str, int]:
        """The totals per kind."""
        with self._lock:
            return dict(self.counts)
