"""Stopping a process on SIGTERM/SIGINT through a ``threading.Event``, safely when signals come in bursts."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterable
from types import FrameType
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def stop_on_signals(stop: threading.Event, signals: Iterable[int] = STOP_SIGNALS) -> dict[int, Any]:
    """From now on the first of ``signals`` sets ``stop`` and later ones do nothing; returns the previous handlers.

    Only the first one may call ``stop.set()``: Python runs a handler again inside a running one,
    and ``Event.set`` holding its (non-reentrant) lock when that happens deadlocks the main thread.
    Bursts are real: the kernel sends PR_SET_PDEATHSIG once for every thread of a dying parent.
    """
    fired: list[int] = []

    def handler(signum: int, _frame: FrameType | None) -> None:
        if fired:
            return
        fired.append(signum)
        stop.set()

    return {sig: signal.signal(sig, handler) for sig in signals}
